//! The clusterer service (`clusterer --connect ENDPOINT`): keeps the latest transitions of all
//! actors (the on-policy window is their newest `on_policy_degree`, the off-policy part a draw
//! over all it holds), rebuilds the cluster model every `cluster_every` global env steps with
//! η = reward, publishes it, and serves the newest to late joiners.
//!
//! η is the reward here because Q would need the critic, which only the learner holds.
//! Picture runs are clustered by the image encoder's features of each state, joined with the
//! action: the service follows the learner's weights for the encoder, embeds the buffer with
//! the newest it holds at each rebuild, and names that policy version in the model, so that
//! actors classify their candidates with the same encoder.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use proto::bus::{self, Latest, Link, Sender};
use proto::keys;
use proto::telemetry as tm;
use proto::wire::{self, Body, Role, RunId};
use rand::SeedableRng;

use crate::build::{ClusterConfig, Pool, Rows};
use crate::rebuild::{Rebuilder, Rebuilt, Schedule};
use proto::rows::ObsRows;

#[derive(Clone, Debug)]
pub struct ClustererOptions {
    pub link: Link,
    pub zenoh_config: Option<PathBuf>,
    pub run: Option<RunId>,
    /// The buffer, its rebuilds' cadence (`cluster.every`) included.
    pub cluster: ClusterConfig,
    /// Transitions kept for drawing the buffer (the newest).
    pub capacity: usize,
    pub expert_dataset: Option<PathBuf>,
    pub seed: u64,
    pub metrics: Option<SocketAddr>,
}

/// The newest `capacity` transitions' observations, actions and rewards.
struct Recent {
    obs_dim: usize,
    act_dim: usize,
    capacity: usize,
    /// Pictures as bytes (a 64×64 RGB state is 12 KB, not 48).
    obs: ObsRows,
    actions: Vec<f32>,
    rewards: Vec<f32>,
    /// Index of the oldest item once full.
    head: usize,
}

/// A picture value that is not a whole number in 0..=255.
#[derive(Debug, thiserror::Error)]
#[error("observation value {0} is not a picture's (a whole number in 0..=255)")]
struct NotPicture(f32);

impl Recent {
    fn new(obs_dim: usize, act_dim: usize, capacity: usize, pictures: bool) -> Self {
        let obs = if pictures { ObsRows::U8(Vec::new()) } else { ObsRows::F32(Vec::new()) };
        Self { obs_dim, act_dim, capacity, obs, actions: Vec::new(), rewards: Vec::new(), head: 0 }
    }

    /// Checks a batch's observations before any of it goes in.
    fn accepts(&self, batch: &wire::TransitionBatch) -> Result<(), NotPicture> {
        match batch.transitions.iter().find(|t| !self.obs.fits(&t.obs)) {
            Some(t) => Err(NotPicture(t.obs.iter().copied().find(|&v| !proto::nets::is_pixel(v)).unwrap_or(f32::NAN))),
            None => Ok(()),
        }
    }

    fn push(&mut self, obs: &[f32], action: &[f32], reward: f32) {
        let full = self.rewards.len() == self.capacity;
        let (o, at) = (self.obs_dim, self.head);
        // Pictures are whole numbers in 0..=255 (checked by `accepts`), so a byte holds each.
        match full {
            false => self.obs.push(obs),
            true => self.obs.write(at * o, obs),
        }
        if full {
            let a = self.act_dim;
            self.actions[at * a..(at + 1) * a].copy_from_slice(action);
            self.rewards[at] = reward;
            self.head = (self.head + 1) % self.capacity;
        } else {
            self.actions.extend_from_slice(action);
            self.rewards.push(reward);
        }
    }
}

impl Pool for Recent {
    fn len(&self) -> usize {
        self.rewards.len()
    }

    fn item(&self, i: usize, out: &mut Vec<f32>) -> f32 {
        let j = (self.head + i) % self.rewards.len();
        let (o, a) = (self.obs_dim, self.act_dim);
        self.obs.extend_into(j * o, o, out);
        out.extend_from_slice(&self.actions[j * a..(j + 1) * a]);
        self.rewards[j]
    }
}

/// The newest policy version's image encoder, as the learner publishes it.
type LatestEncoder = Arc<Mutex<Option<(u64, proto::nets::Encoder)>>>;

/// Follows the learner's weights for a picture run's encoder.
fn follow_encoder(session: &bus::Session, run: RunId, hello: &wire::Hello) -> anyhow::Result<(LatestEncoder, bus::Subscription)> {
    let latest: LatestEncoder = Arc::default();
    let (keep, env, spec) = (Arc::clone(&latest), hello.env.clone(), hello.spec.clone());
    let encoder_spec = spec.encoder.clone().context("follow_encoder is for picture runs")?;
    let install = move |body: Body| {
        let Body::Weights(w) = body else { return };
        if w.env != env || w.spec != spec {
            tm::rejected(
                "weights",
                "mismatch",
                &format!("weights for {} ({:?}), the run's learner announced {env}", w.env, w.spec.encoder),
            );
            return;
        }
        // Only the encoder is needed: the policy and critics' tensors are not read.
        let loaded = proto::nets::io::from_bytes(&w.safetensors)
            .map_err(|e| e.to_string())
            .and_then(|t| proto::nets::Encoder::from_weights(&encoder_spec, &t, true).map_err(|e| e.to_string()));
        match loaded {
            Ok(enc) => {
                if let Ok(mut l) = keep.lock() {
                    *l = Some((w.version, enc));
                }
            }
            Err(e) => tm::rejected("weights", "invalid", &e),
        }
    };
    // A clusterer that joins late starts from the weights already published.
    let late = bus::fetch(session, &keys::weights(run), Some(run), Duration::from_secs(1)).map(|(_, b)| b);
    let sub = bus::subscribe(session, &keys::weights(run), "weights", run, install.clone())?;
    if let Some(body) = late {
        install(body);
    }
    Ok((latest, sub))
}

fn load_expert(path: &std::path::Path) -> anyhow::Result<(usize, usize, Rows)> {
    let data = dataset::Dataset::load(path)?;
    let transitions = data.transitions();
    let first = transitions.first().with_context(|| format!("{}: the dataset holds no transitions", path.display()))?;
    let (o, a) = (first.obs.len(), first.action.len());
    data.check_dims(path, o, a)?;
    Ok((o, a, Rows::from_transitions(&transitions)))
}

pub fn run(opts: &ClustererOptions) -> anyhow::Result<()> {
    tm::serve(opts.metrics)?;
    anyhow::ensure!(opts.capacity > 0, "--capacity must be at least 1");
    let every = opts.cluster.every;
    let expert = opts.expert_dataset.as_deref().map(load_expert).transpose()?;
    if let Some((_, _, e)) = &expert {
        tracing::info!(transitions = e.len(), "expert dataset loaded");
    }
    let session = bus::open(&opts.link, opts.zenoh_config.as_deref())?;
    let run = bus::discover_run(&session, opts.run, Duration::from_secs(24 * 3600))?;
    let _span = tracing::info_span!("clusterer", run = %run).entered();
    // The run's shapes come from its learner, so an actor of another env that happens to speak
    // first cannot fix them for everyone.
    let hello = bus::announced(&session, run, Duration::from_secs(24 * 3600))?;
    hello.spec.validate().with_context(|| format!("the learner of run {run} announced an unusable spec"))?;
    let (o, a) = (hello.spec.obs_dim, hello.spec.act_dim);
    let pictures = hello.spec.encoder.is_some();
    anyhow::ensure!(
        !(pictures && expert.is_some()),
        "run {run} ({}) observes pictures, and the expert dataset holds vectors: picture runs cluster the \
         encoder's features, which a vector dataset has none of; leave out --expert-dataset (e.g. --ratio 110)",
        hello.env
    );
    let encoder = if pictures { Some(follow_encoder(&session, run, &hello)?) } else { None };
    if let Some((eo, ea, _)) = &expert {
        if (*eo, *ea) != (o, a) {
            anyhow::bail!("the expert dataset has obs/action dims {eo}/{ea} but the run's env {} has {o}/{a}", hello.env);
        }
    }
    tracing::info!(env = %hello.env, ratio = %opts.cluster.ratio, every = opts.cluster.every, "clusterer joined");
    let transitions = bus::queue(&session, &keys::all_transitions(run), 4096)?;
    let publisher = Sender::new(&session, run, keys::cluster_model(run));
    let latest = Latest::serve(&session, keys::cluster_model(run))?;
    let _beat = bus::heartbeat(&session, run, Role::Clusterer, 0);
    let mut recent = Recent::new(o, a, opts.capacity, pictures);
    // The on-policy window must be full before the first model, or it would be the warm-up.
    let min_items = opts.cluster.on_policy_degree.min(opts.capacity);
    let mut rebuilder = Rebuilder::new(
        opts.cluster.clone(),
        // The first model when the learner starts updating, as in a one-process run.
        Schedule { first: hello.learning_starts, every },
        min_items,
        0,
        0,
        rand_pcg::Pcg64::seed_from_u64(opts.seed),
    );
    let mut received = 0u64;
    loop {
        let sample = match transitions.recv_timeout(Duration::from_millis(500)) {
            Ok(Some(s)) => s,
            Ok(None) => continue,
            Err(e) => anyhow::bail!("transition subscriber closed: {e}"),
        };
        let Some(Body::Transitions(batch)) = bus::accept("transitions", &bus::payload(&sample), run) else { continue };
        if let Err(e) = batch.validate(o, &hello.spec.action_low, &hello.spec.action_high) {
            tm::rejected("transitions", e.reason(), &format!("batch {} of actor {}: {e}", batch.seq, batch.actor_id));
            continue;
        }
        if let Err(e) = recent.accepts(&batch) {
            tm::rejected("transitions", "not_picture", &format!("batch {} of actor {}: {e}", batch.seq, batch.actor_id));
            continue;
        }
        let buf = &mut recent;
        for t in &batch.transitions {
            buf.push(&t.obs, &t.action, t.reward);
        }
        received += batch.transitions.len() as u64;
        metrics::counter!(tm::CLUSTERER_INGESTED).increment(batch.transitions.len() as u64);
        metrics::gauge!(tm::CLUSTERER_BUFFER).set(buf.len() as f64);
        if !rebuilder.due(received, buf.len()) {
            continue;
        }
        // A picture run waits for the learner's first weights: the encoder embeds the buffer.
        let embed = match &encoder {
            None => None,
            Some((latest, _)) => match latest.lock().ok().and_then(|l| l.clone()) {
                Some(e) => Some(e),
                None => continue,
            },
        };
        let _rebuild = tracing::debug_span!("rebuild", version = rebuilder.version() + 1, env_steps = received).entered();
        let clock = Instant::now();
        let expert = expert.as_ref().map(|(_, _, e)| e as &dyn Pool);
        // η is the reward here: the service has no critic.
        let Rebuilt { mut model, stats } = rebuilder.rebuild(received, (o, a), buf, expert, |m, _| {
            if let Some((_, enc)) = &embed {
                crate::build::embed_members(enc, m, a);
            }
            Ok(m.rewards.clone())
        })?;
        model.encoder_version = embed.as_ref().map(|(v, _)| *v);
        let version = model.version;
        let took = clock.elapsed().as_secs_f64();
        metrics::histogram!(tm::CLUSTERER_REBUILD).record(took);
        metrics::gauge!(tm::CLUSTERER_CLUSTERS).set(stats.n_clusters as f64);
        metrics::gauge!(tm::CLUSTERER_EXPERT_TOP5).set(stats.expert_fraction_top5 as f64);
        tracing::info!(
            version,
            env_steps = received,
            n_clusters = stats.n_clusters,
            rebuild_s = format!("{took:.3}"),
            expert_top5 = stats.expert_fraction_top5,
            "cluster model published"
        );
        let frame = wire::encode(run, &Body::ClusterModel(model))?;
        latest.set(frame.clone());
        publisher.put_raw(frame)?;
    }
}

#[cfg(test)]
mod tests;
