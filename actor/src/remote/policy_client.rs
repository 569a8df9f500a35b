//! The actor's side of the learner's and the clusterer's publications: the newest policy and
//! cluster model, checked before use, kept where the stepping loop reads them.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use proto::bus::{self, Session};
use proto::cluster::ClusterModel;
use proto::keys;
use proto::nets::{Encoder, NetSpec, TanhGaussian};
use proto::telemetry as tm;
use proto::wire::{self, Body, PolicyWeights, RunId};

/// Policy versions whose encoders a picture actor keeps: a model is built on the encoder the
/// clusterer last received, and a few more publications may reach the actor before the model.
const ENCODERS_KEPT: usize = 8;

/// What the subscriber callbacks hand to the stepping loop.
#[derive(Default)]
pub(super) struct Shared {
    pub(super) policy: Option<(u64, Arc<TanhGaussian>)>,
    pub(super) model: Option<Arc<ClusterModel>>,
    /// Picture runs: the encoders of the latest policy versions, newest last, so that a model
    /// built on an encoder this actor has since replaced can still be read with that one.
    pub(super) encoders: VecDeque<(u64, Arc<Encoder>)>,
    /// The last time the clusterer was heard from (a model or a heartbeat).
    pub(super) clusterer_seen: Option<Instant>,
    pub(super) latencies_s: Vec<f64>,
    pub(super) rejected_weights: u64,
    /// When the first usable weights arrived.
    pub(super) first_weights: Option<Instant>,
}

#[derive(Debug, thiserror::Error)]
pub enum Refused {
    #[error("weights for {got}, this actor runs {want}")]
    Env { got: String, want: String },
    #[error("weights for obs {obs} / action {act} dims, the env has {want_obs} / {want_act}")]
    Dims { obs: usize, act: usize, want_obs: usize, want_act: usize },
    #[error("weights for actions in [{low:?}, {high:?}], the env's are in [{want_low:?}, {want_high:?}]")]
    Bounds { low: Vec<f64>, high: Vec<f64>, want_low: Vec<f64>, want_high: Vec<f64> },
    #[error("weights do not load: {0}")]
    Load(String),
}

/// The policy in `w`, if it is for this actor's env and dims and loads whole and finite.
pub fn load_policy(w: &PolicyWeights, env: &str, want: &NetSpec) -> Result<TanhGaussian, Refused> {
    if w.env != env {
        return Err(Refused::Env { got: w.env.clone(), want: env.into() });
    }
    let s = &w.spec;
    if s.obs_dim != want.obs_dim || s.act_dim != want.act_dim {
        return Err(Refused::Dims { obs: s.obs_dim, act: s.act_dim, want_obs: want.obs_dim, want_act: want.act_dim });
    }
    if s.action_low != want.action_low || s.action_high != want.action_high {
        return Err(Refused::Bounds {
            low: s.action_low.clone(),
            high: s.action_high.clone(),
            want_low: want.action_low.clone(),
            want_high: want.action_high.clone(),
        });
    }
    let weights = proto::nets::io::from_bytes(&w.safetensors).map_err(|e| Refused::Load(e.to_string()))?;
    TanhGaussian::from_weights(s, &weights, true).map_err(|e| Refused::Load(e.to_string()))
}

/// `pushed`: the weights came with the learner's publication (so their age is the broadcast
/// latency), not from a late joiner's query (where it is the time since the last publication).
fn install_weights(shared: &Mutex<Shared>, w: PolicyWeights, env: &str, want: &NetSpec, pushed: bool) {
    let latency = wire::unix_ns().saturating_sub(w.sent_unix_ns) as f64 * 1e-9;
    match load_policy(&w, env, want) {
        Ok(policy) => {
            metrics::gauge!(tm::ACTOR_VERSION).set(w.version as f64);
            if let Ok(mut s) = shared.lock() {
                // Not `<`: a learner resumed from an older checkpoint publishes lower versions.
                if s.policy.as_ref().is_some_and(|(v, _)| *v == w.version) {
                    return;
                }
                if pushed {
                    metrics::histogram!(tm::ACTOR_WEIGHTS_LATENCY).record(latency);
                    s.latencies_s.push(latency);
                }
                s.first_weights.get_or_insert_with(Instant::now);
                if let Some(enc) = policy.encoder() {
                    s.encoders.push_back((w.version, Arc::new(enc.clone())));
                    if s.encoders.len() > ENCODERS_KEPT {
                        s.encoders.pop_front();
                    }
                }
                s.policy = Some((w.version, Arc::new(policy)));
            }
        }
        Err(e) => {
            tm::rejected("weights", "mismatch", &e.to_string());
            if let Ok(mut s) = shared.lock() {
                s.rejected_weights += 1;
            }
        }
    }
}

/// `pictures`: this actor's env observes pictures, so a model must be over an encoder's
/// features (whose size only the encoder it names can confirm, at [`PolicyClient::current`]).
fn install_model(shared: &Mutex<Shared>, model: ClusterModel, want: &NetSpec, pictures: bool) {
    if let Err(e) = model.validate() {
        tm::rejected("cluster_model", "invalid", &e.to_string());
        return;
    }
    if (!pictures && model.obs_dim != want.obs_dim) || model.act_dim != want.act_dim {
        let detail = format!("model for {}+{} dims, env has {}+{}", model.obs_dim, model.act_dim, want.obs_dim, want.act_dim);
        tm::rejected("cluster_model", "mismatch", &detail);
        return;
    }
    if model.encoder_version.is_some() != pictures {
        let detail = match model.encoder_version {
            Some(v) => format!("model built on encoder version {v}, but this env's observation is a vector"),
            None => "model built on raw observations, but this env's observation is a picture".to_string(),
        };
        tm::rejected("cluster_model", "mismatch", &detail);
        return;
    }
    metrics::gauge!(tm::ACTOR_MODEL_VERSION).set(model.version as f64);
    if let Ok(mut s) = shared.lock() {
        s.model = Some(Arc::new(model));
        s.clusterer_seen = Some(Instant::now());
    }
}

/// The subscriptions that keep [`Shared`] current; dropping it unsubscribes.
pub struct PolicyClient {
    pub(super) shared: Arc<Mutex<Shared>>,
    _subscribers: Vec<bus::Subscription>,
}

/// What the loop acts with at one step.
pub struct Current {
    pub policy: Option<(u64, Arc<TanhGaussian>)>,
    /// `None` when the clusterer was not heard from within the model timeout, or (pictures)
    /// when this actor no longer holds the encoder the model was built with.
    pub model: Option<Arc<ClusterModel>>,
    /// Pictures: the encoder the model's clusters were built with, to classify candidates.
    pub embed: Option<Arc<Encoder>>,
}

impl PolicyClient {
    /// Subscribes to run `run`'s weights, cluster models and clusterer heartbeats, then asks for
    /// what was published before (a late joiner). `want` is this actor's env's spec; `pictures`:
    /// the env observes pictures.
    pub fn connect(
        session: &Session,
        run: RunId,
        env: &str,
        want: &NetSpec,
        uses_clusters: bool,
        pictures: bool,
    ) -> anyhow::Result<Self> {
        let shared: Arc<Mutex<Shared>> = Arc::default();
        let subscribe = |key: String, kind: &'static str, f: Box<dyn Fn(Body) + Send + Sync>| {
            bus::subscribe(session, &key, kind, run, f).map_err(|e| anyhow::anyhow!("cannot subscribe to {key}: {e}"))
        };
        let (s1, env1, spec1) = (Arc::clone(&shared), env.to_string(), want.clone());
        let weights = subscribe(
            keys::weights(run),
            "weights",
            Box::new(move |b| {
                if let Body::Weights(w) = b {
                    install_weights(&s1, w, &env1, &spec1, true);
                }
            }),
        )?;
        let (s2, spec2) = (Arc::clone(&shared), want.clone());
        let models = subscribe(
            keys::cluster_model(run),
            "cluster_model",
            Box::new(move |b| {
                if let Body::ClusterModel(m) = b {
                    install_model(&s2, m, &spec2, pictures);
                }
            }),
        )?;
        let s3 = Arc::clone(&shared);
        let heartbeats = subscribe(
            keys::heartbeats(run, proto::wire::Role::Clusterer),
            "heartbeat",
            Box::new(move |_| {
                if let Ok(mut s) = s3.lock() {
                    s.clusterer_seen = Some(Instant::now());
                }
            }),
        )?;
        if let Some((_, Body::Weights(w))) = bus::fetch(session, &keys::weights(run), Some(run), Duration::from_secs(1)) {
            install_weights(&shared, w, env, want, false);
        }
        if uses_clusters
            && let Some((_, Body::ClusterModel(m))) =
                bus::fetch(session, &keys::cluster_model(run), Some(run), Duration::from_millis(500))
        {
            install_model(&shared, m, want, pictures);
        }
        Ok(Self { shared, _subscribers: vec![weights, models, heartbeats] })
    }

    /// The newest policy, and the newest model while the clusterer is alive.
    pub fn current(&self, model_timeout: Duration) -> anyhow::Result<Current> {
        let s = self.shared.lock().map_err(|_| anyhow::anyhow!("actor state poisoned"))?;
        let fresh = s.clusterer_seen.is_some_and(|t| t.elapsed() < model_timeout);
        let model = if fresh { s.model.clone() } else { None };
        let Some(version) = model.as_ref().and_then(|m| m.encoder_version) else {
            return Ok(Current { policy: s.policy.clone(), model, embed: None });
        };
        match s.encoders.iter().rev().find(|(v, e)| *v == version && e.spec().features == model.as_ref().map_or(0, |m| m.obs_dim))
        {
            Some((_, enc)) => Ok(Current { policy: s.policy.clone(), model, embed: Some(Arc::clone(enc)) }),
            None => {
                metrics::counter!(tm::ACTOR_ENCODER_MISSING).increment(1);
                Ok(Current { policy: s.policy.clone(), model: None, embed: None })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::nets::EncoderSpec;
    use rand::SeedableRng;

    fn picture_model(encoder_version: Option<u64>, features: usize) -> ClusterModel {
        ClusterModel {
            version: 1,
            env_steps: 0,
            obs_dim: features,
            act_dim: 1,
            scaler: None,
            centroids: vec![0.0; features + 1],
            values: vec![0.0],
            expert_fraction_top5: 0.0,
            eta_std: 0.0,
            build_s: 0.25,
            neighbours: None,
            proposals: None,
            encoder_version,
        }
    }

    /// A small vector policy's spec: `obs` values, one action in [−`bound`, `bound`].
    fn vector_spec(obs: usize, bound: f64) -> NetSpec {
        NetSpec {
            obs_dim: obs,
            act_dim: 1,
            hidden: vec![8],
            log_std: Default::default(),
            action_low: vec![-bound],
            action_high: vec![bound],
            encoder: None,
            critic: Default::default(),
        }
    }

    /// Weights of other shapes or other action bounds are refused, each naming what differs.
    #[test]
    fn weights_for_other_dims_or_bounds_are_refused_by_what_differs() {
        let want = vector_spec(3, 2.0);
        let weights = |spec: &NetSpec| {
            let policy = TanhGaussian::init(spec, &mut rand_pcg::Pcg64::seed_from_u64(1)).unwrap();
            PolicyWeights {
                version: 1,
                updates: 0,
                env: "pendulum-v1".into(),
                spec: spec.clone(),
                sent_unix_ns: 0,
                safetensors: proto::nets::io::to_bytes(&policy.weights(spec)).unwrap(),
            }
        };
        assert!(load_policy(&weights(&want), "pendulum-v1", &want).is_ok());
        let wider = NetSpec { action_low: vec![-1.0], action_high: vec![1.0], ..want.clone() };
        let err = load_policy(&weights(&wider), "pendulum-v1", &want).err().expect("other bounds are refused");
        assert!(matches!(err, Refused::Bounds { .. }), "{err}");
        assert!(err.to_string().contains("[[-1.0], [1.0]]") && err.to_string().contains("[[-2.0], [2.0]]"), "{err}");
        let bigger = NetSpec { obs_dim: 4, ..want.clone() };
        let err = load_policy(&weights(&bigger), "pendulum-v1", &want).err().expect("other dims are refused");
        assert!(matches!(err, Refused::Dims { obs: 4, want_obs: 3, .. }), "{err}");
        let err = load_policy(&weights(&want), "hopper-v3", &want).err().expect("another env is refused");
        assert!(matches!(err, Refused::Env { .. }), "{err}");
    }

    /// A picture model is read with the encoder it names, found among the actor's recent ones;
    /// without it the actor acts without the model rather than misclassify.
    #[test]
    fn a_picture_model_is_used_only_with_the_encoder_it_was_built_on() {
        let spec = EncoderSpec { channels: 3, height: 9, width: 9, filters: 2, layers: 2, strided: 1, features: 4 };
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let shared: Arc<Mutex<Shared>> = Arc::default();
        {
            let mut s = shared.lock().unwrap();
            for v in [3, 4] {
                s.encoders.push_back((v, Arc::new(Encoder::init(&spec, &mut rng).unwrap())));
            }
            s.clusterer_seen = Some(Instant::now());
        }
        let client = PolicyClient { shared: Arc::clone(&shared), _subscribers: Vec::new() };
        let with = |m: ClusterModel| {
            shared.lock().unwrap().model = Some(Arc::new(m));
            client.current(Duration::from_secs(10)).unwrap()
        };
        let now = with(picture_model(Some(3), 4));
        let (model, embed) = (now.model.expect("version 3 is held"), now.embed.expect("and its encoder"));
        assert!(Arc::ptr_eq(&embed, &shared.lock().unwrap().encoders[0].1) && model.encoder_version == Some(3));
        let gone = with(picture_model(Some(2), 4));
        assert!(gone.model.is_none() && gone.embed.is_none(), "an encoder this actor no longer holds");
        let other = with(picture_model(Some(4), 5));
        assert!(other.model.is_none(), "features of another size are another encoder's");
        let vector = with(picture_model(None, 4));
        assert!(vector.model.is_some() && vector.embed.is_none());
        // A vector actor refuses a picture model, and a picture actor a vector one.
        let want = vector_spec(243, 1.0);
        let fresh: Mutex<Shared> = Mutex::default();
        install_model(&fresh, picture_model(Some(3), 4), &want, false);
        install_model(&fresh, picture_model(None, 4), &want, true);
        assert!(fresh.lock().unwrap().model.is_none());
        install_model(&fresh, picture_model(Some(3), 4), &want, true);
        assert!(fresh.lock().unwrap().model.is_some());
    }
}
