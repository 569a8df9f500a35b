//! The distributed learner (`learner --listen ENDPOINT`): the training loop of [`crate::train`]
//! fed by actors over Zenoh instead of a local env.
//!
//! Rate limiting is samples-per-insert, enforced on both sides: the learner runs the configured
//! updates for every transition it inserts (so the update-to-data ratio is exactly the
//! synchronous run's), waits when no transitions are there, and acknowledges each batch only
//! after training on it; an actor keeps at most a small window of batches unacknowledged, so a
//! learner that falls behind slows the actors down instead of letting the replay run away.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use actor::collect::EpisodeEnd;
use anyhow::{Context, bail};
use proto::bus::{self, Latest, Link, Sender};
use proto::keys;
use proto::nets::NetSpec;
use proto::telemetry as tm;
use proto::wire::{self, Ack, Body, Hello, PolicyWeights, Role, RunId, TransitionBatch};
use serde::{Deserialize, Serialize};
use zenoh::Wait;

use crate::config::TrainConfig;
use crate::sac::Sac;
use crate::train::{Core, Driver, Incoming, Summary, Trainer};

/// How the learner joins the network.
#[derive(Clone, Debug)]
pub struct ServeOptions {
    pub link: Link,
    pub zenoh_config: Option<PathBuf>,
    /// Publish the policy every this many critic updates; `None`: the run's own on a resume,
    /// else [`PUBLISH_EVERY`].
    pub publish_every: Option<u64>,
    pub metrics: Option<SocketAddr>,
}

/// `--publish-every`'s default.
pub const PUBLISH_EVERY: u64 = 128;

/// The serving settings a run keeps beside its config.toml (which holds only `TrainConfig`):
/// they number the policy versions, so a resume must go on with the same ones.
#[derive(Debug, Serialize, Deserialize)]
struct ServeSettings {
    publish_every: u64,
}

/// `--publish-every` for `out`: the flag (or the default) on a new run, the run's own on a
/// resume, where a flag that differs is refused rather than renumbering the versions.
fn publish_every(out: &Path, resume: bool, flag: Option<u64>) -> anyhow::Result<u64> {
    let path = out.join("serve.toml");
    let saved = match resume && path.exists() {
        true => {
            let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
            let s: ServeSettings = toml::from_str(&text).with_context(|| format!("{} is malformed", path.display()))?;
            Some(s.publish_every)
        }
        false => None,
    };
    let value = match (saved, flag) {
        (Some(saved), Some(f)) if f != saved => {
            bail!("--publish-every {f}: the run publishes every {saved} updates ({}); drop the flag", path.display())
        }
        (Some(saved), _) => saved,
        (None, f) => f.unwrap_or(PUBLISH_EVERY),
    };
    anyhow::ensure!(value > 0, "--publish-every must be at least 1");
    crate::durable::write(&path, toml::to_string(&ServeSettings { publish_every: value })?)?;
    Ok(value)
}

/// The run id of `out`: read back when resuming, so actors of the run keep being accepted.
fn run_id(out: &Path, resume: bool) -> anyhow::Result<RunId> {
    let path = out.join("run_id");
    if resume {
        if let Ok(text) = std::fs::read_to_string(&path) {
            return text.parse().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()));
        }
    }
    let id = RunId(rand::random::<u128>());
    std::fs::create_dir_all(out)?;
    crate::durable::write(&path, format!("{id}\n"))?;
    Ok(id)
}

/// The message that carries `sac`'s policy to the actors.
pub fn policy_weights(sac: &Sac, env: &str, version: u64, updates: u64) -> anyhow::Result<PolicyWeights> {
    let safetensors = proto::nets::io::to_bytes(&sac.policy().weights(sac.spec())).context("serialising the policy")?;
    Ok(PolicyWeights {
        version,
        updates,
        env: env.to_string(),
        spec: sac.spec().clone(),
        sent_unix_ns: wire::unix_ns(),
        safetensors,
    })
}

/// Trains from the actors until `cfg.steps` env steps have been inserted or `stop` is raised.
pub fn serve(cfg: TrainConfig, out: &Path, resume: bool, opts: &ServeOptions, stop: &AtomicBool) -> anyhow::Result<Summary> {
    tm::serve(opts.metrics)?;
    anyhow::ensure!(cfg.envs == 1, "envs = {}: a distributed run's envs are its actors' (actor --envs N)", cfg.envs);
    anyhow::ensure!(
        !cfg.bootstrap_proposals,
        "bootstrap_proposals needs the cluster model in the learner, and a distributed run's is the clusterer's"
    );
    // The run's lock first: a second learner on `out` must be refused before it writes a run id.
    let core = Core::for_actors(cfg.clone(), out, resume)?;
    let publish_every = publish_every(out, resume, opts.publish_every)?;
    let run = run_id(out, resume)?;
    let session = bus::open(&opts.link, opts.zenoh_config.as_deref())?;
    let _span = tracing::info_span!("learner", run = %run).entered();
    tracing::info!(link = ?opts.link, "learner session open");
    let mut zenoh = Zenoh::new(&session, run, &cfg, core.sac().spec().clone(), publish_every)?;
    if resume {
        tracing::info!(
            step = core.step(),
            critic_updates = core.critic_updates(),
            replay = core.replay_len(),
            "resumed from the checkpoint"
        );
        // A resumed learner serves its checkpointed policy at once, so actors need not wait
        // for the next publication.
        if core.critic_updates() > 0 {
            zenoh.publish(core.sac(), core.critic_updates())?;
        }
    }
    let summary = Trainer::with_driver(core, zenoh).run(stop)?;
    let _ = session.close().wait();
    Ok(summary)
}

/// The policy version published after `critic_updates` updates: one per `publish_every`.
fn version_for(critic_updates: u64, publish_every: u64) -> u64 {
    critic_updates / publish_every + 1
}

/// Whether weights are due after a round that brought the count to `critic_updates`, with
/// `version` the last published (0: none yet). Due once the count reaches the next multiple of
/// `publish_every`, also when a round of several critic updates (the paper preset does 2)
/// stepped over it.
fn publication_due(version: u64, critic_updates: u64, publish_every: u64) -> bool {
    version == 0 || version_for(critic_updates, publish_every) > version
}

struct Zenoh {
    run: RunId,
    env: String,
    spec: NetSpec,
    publish_every: u64,
    transitions: bus::Queue,
    weights: Sender,
    latest: Latest,
    _hello: Latest,
    session: bus::Session,
    acks: HashMap<u32, Sender>,
    version: u64,
    live: Arc<Mutex<HashMap<u32, Instant>>>,
    _heartbeats: zenoh::pubsub::Subscriber<()>,
    _beat: bus::HeartbeatGuard,
    waiting_since: Option<Instant>,
}

impl Zenoh {
    fn new(session: &bus::Session, run: RunId, cfg: &TrainConfig, spec: NetSpec, publish_every: u64) -> anyhow::Result<Self> {
        let hello = Latest::serve(session, keys::hello(run))?;
        hello.set(wire::encode(
            run,
            &Body::Hello(Hello {
                env: cfg.env.clone(),
                spec: spec.clone(),
                learning_starts: cfg.learning_starts,
                gamma: cfg.gamma,
            }),
        )?);
        // Sized for many actors' windows; actors never have more than a few batches in flight.
        let transitions = bus::queue(session, &keys::all_transitions(run), 4096)?;
        let live: Arc<Mutex<HashMap<u32, Instant>>> = Arc::default();
        let seen = Arc::clone(&live);
        let hb_key = keys::heartbeats(run, Role::Actor);
        let heartbeats = session
            .declare_subscriber(&hb_key)
            .callback(move |sample| {
                if let Some(Body::Heartbeat(h)) = bus::accept("heartbeat", &bus::payload(&sample), run) {
                    if let Ok(mut m) = seen.lock() {
                        m.insert(h.id, Instant::now());
                    }
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot subscribe to {hb_key}: {e}"))?;
        Ok(Self {
            run,
            env: cfg.env.clone(),
            spec,
            publish_every,
            transitions,
            weights: Sender::new(session, run, keys::weights(run)),
            latest: Latest::serve(session, keys::weights(run))?,
            _hello: hello,
            session: session.clone(),
            acks: HashMap::new(),
            version: 0,
            live,
            _heartbeats: heartbeats,
            _beat: bus::heartbeat(session, run, Role::Learner, 0),
            waiting_since: None,
        })
    }

    fn version_for(&self, critic_updates: u64) -> u64 {
        version_for(critic_updates, self.publish_every)
    }

    fn publish(&mut self, sac: &Sac, critic_updates: u64) -> anyhow::Result<()> {
        self.version = self.version_for(critic_updates);
        let body = Body::Weights(policy_weights(sac, &self.env, self.version, critic_updates)?);
        let frame = wire::encode(self.run, &body)?;
        self.latest.set(frame.clone());
        self.weights.put_raw(frame)?;
        ::metrics::counter!(tm::LEARNER_PUBLISHED).increment(1);
        ::metrics::gauge!(tm::LEARNER_VERSION).set(self.version as f64);
        Ok(())
    }

    /// Notes that `actor` was heard from and updates the live-actor gauge (heard within 5 s).
    fn count_live(&self, actor: Option<u32>) {
        if let Ok(mut live) = self.live.lock() {
            if let Some(id) = actor {
                live.insert(id, Instant::now());
            }
            live.retain(|_, t| t.elapsed() < Duration::from_secs(5));
            ::metrics::gauge!(tm::LEARNER_ACTORS).set(live.len() as f64);
        }
    }
}

/// Checks a peer's batch against the run: its spaces, and pictures where the networks read
/// pictures (the replay would refuse a non-byte frame with an error that ends the run).
fn check(spec: &NetSpec, b: &TransitionBatch) -> Result<(), wire::BatchError> {
    b.validate(spec.obs_dim, &spec.action_low, &spec.action_high)?;
    match spec.encoder {
        Some(_) => b.validate_pictures(),
        None => Ok(()),
    }
}

/// Experience from the actors, weights and acknowledgements back to them.
impl Driver for Zenoh {
    fn next(&mut self, _core: &mut Core) -> anyhow::Result<Option<Incoming>> {
        let since = *self.waiting_since.get_or_insert_with(Instant::now);
        let sample = match self.transitions.recv_timeout(Duration::from_millis(100)) {
            Ok(Some(s)) => s,
            Ok(None) => {
                self.count_live(None);
                return Ok(None);
            }
            Err(e) => anyhow::bail!("transition subscriber closed: {e}"),
        };
        ::metrics::histogram!(tm::LEARNER_WAIT).record(since.elapsed().as_secs_f64());
        self.waiting_since = None;
        let Some(Body::Transitions(batch)) = bus::accept("transitions", &bus::payload(&sample), self.run) else {
            return Ok(None);
        };
        if let Err(e) = check(&self.spec, &batch) {
            tm::rejected("transitions", e.reason(), &format!("batch {} of actor {}: {e}", batch.seq, batch.actor_id));
            return Ok(None);
        }
        ::metrics::counter!(tm::LEARNER_INGESTED).increment(batch.transitions.len() as u64);
        if batch.policy_version > 0 {
            ::metrics::histogram!(tm::LEARNER_POLICY_LAG).record(self.version.saturating_sub(batch.policy_version) as f64);
        }
        self.count_live(Some(batch.actor_id));
        // A peer's u64 length past u32 saturates: it is only logged, and no episode is that long.
        let episodes = batch
            .episodes
            .iter()
            .map(|e| EpisodeEnd { episode_return: e.episode_return, length: u32::try_from(e.length).unwrap_or(u32::MAX) })
            .collect();
        Ok(Some(Incoming {
            actor_id: batch.actor_id,
            seq: batch.seq,
            transitions: batch.transitions,
            episodes,
            selection: batch.selection,
        }))
    }

    fn consumed(&mut self, batch: &Incoming, step: u64) -> anyhow::Result<()> {
        ::metrics::counter!(tm::LEARNER_ENV_STEPS).absolute(step);
        let (run, session) = (self.run, &self.session);
        let sender = self.acks.entry(batch.actor_id).or_insert_with(|| Sender::new(session, run, keys::ack(run, batch.actor_id)));
        let ack = Body::Ack(Ack { actor_id: batch.actor_id, seq: batch.seq, learner_steps: step, policy_version: self.version });
        if let Err(e) = sender.send(&ack) {
            tracing::warn!(actor = batch.actor_id, "cannot acknowledge: {e}");
        }
        Ok(())
    }

    fn updated(&mut self, sac: &Sac, critic_updates: u64) -> anyhow::Result<()> {
        ::metrics::counter!(tm::LEARNER_UPDATES).absolute(critic_updates);
        if publication_due(self.version, critic_updates, self.publish_every) {
            self.publish(sac, critic_updates)?;
        }
        Ok(())
    }

    fn evaluated(&mut self, mean: f64) {
        ::metrics::gauge!(tm::LEARNER_EVAL).set(mean);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::nets::{EncoderSpec, LogStdMode};
    use proto::transition::Transition;

    /// A batch of 2×2×1 frames with one value that is finite but no byte: a vector run takes
    /// it, a picture run refuses it by name instead of failing in the replay.
    #[test]
    fn a_picture_run_refuses_observations_that_are_not_pictures() {
        let enc = EncoderSpec { channels: 1, height: 2, width: 2, filters: 4, layers: 1, strided: 1, features: 3 };
        let vector = NetSpec {
            obs_dim: 4,
            act_dim: 1,
            hidden: vec![8],
            log_std: LogStdMode::TanhRescale,
            action_low: vec![-1.0],
            action_high: vec![1.0],
            encoder: None,
            critic: Default::default(),
        };
        let picture = NetSpec { encoder: Some(enc), ..vector.clone() };
        let t = |obs: Vec<f32>| Transition {
            obs: obs.clone(),
            action: vec![0.0],
            reward: 0.0,
            next_obs: obs,
            terminated: false,
            truncated: false,
        };
        let batch = |obs: Vec<f32>| TransitionBatch {
            actor_id: 1,
            seq: 1,
            policy_version: 0,
            env_steps: 1,
            transitions: vec![t(vec![0.0, 1.0, 2.0, 255.0]), t(obs)],
            episodes: vec![],
            selection: None,
        };
        assert_eq!(check(&picture, &batch(vec![3.0; 4])), Ok(()));
        let odd = batch(vec![3.0, 0.5, 3.0, 3.0]);
        assert_eq!(check(&vector, &odd), Ok(()));
        assert_eq!(check(&picture, &odd), Err(wire::BatchError::NotPicture { index: 1, field: "obs", value: 0.5 }));
    }

    /// A run keeps its publication interval: a resume without the flag goes on with it, one
    /// with another value is refused by name, and a run from before serve.toml takes the flag.
    #[test]
    fn a_resumed_run_keeps_its_publication_interval() {
        let out = std::env::temp_dir().join(format!("ss-publish-every-{}", std::process::id()));
        std::fs::create_dir_all(&out).unwrap();
        assert_eq!(publish_every(&out, false, None).unwrap(), PUBLISH_EVERY);
        assert_eq!(publish_every(&out, false, Some(64)).unwrap(), 64);
        assert_eq!(publish_every(&out, true, None).unwrap(), 64);
        assert_eq!(publish_every(&out, true, Some(64)).unwrap(), 64);
        let err = publish_every(&out, true, Some(32)).unwrap_err().to_string();
        assert!(err.contains("--publish-every 32") && err.contains("every 64") && err.contains("serve.toml"), "{err}");
        assert!(publish_every(&out, false, Some(0)).is_err());
        std::fs::remove_file(out.join("serve.toml")).unwrap();
        assert_eq!(publish_every(&out, true, Some(16)).unwrap(), 16);
        std::fs::remove_dir_all(&out).unwrap();
    }

    /// Rounds of 1, 2 and 3 critic updates: one publication per `publish_every` updates either
    /// way, the first at once.
    #[test]
    fn weights_are_published_every_publish_every_updates_whatever_the_round_size() {
        for round in [1u64, 2, 3] {
            let (mut version, mut published, mut count) = (0, Vec::new(), 0);
            while count < 1000 {
                count += round;
                if publication_due(version, count, 128) {
                    version = version_for(count, 128);
                    published.push(count);
                }
            }
            // The first round, then the first round at or past each multiple of 128.
            let want: Vec<u64> = std::iter::once(round)
                .chain((1..=1000u64 / 128).map(|k| (k * 128).div_ceil(round) * round))
                .filter(|&c| c <= count)
                .collect();
            assert_eq!(published, want, "rounds of {round}");
        }
    }
}
