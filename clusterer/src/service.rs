//! The clusterer service (`clusterer --connect ENDPOINT`): keeps the latest transitions of all
//! actors (the on-policy window is their newest `on_policy_degree`, the off-policy part a draw
//! over all it holds), rebuilds the cluster model every `cluster_every` global env steps with
//! η = reward, publishes it, and serves the newest to late joiners.
//!
//! η is the reward here because Q would need the critic, which only the learner holds.

use std::net::SocketAddr;
use std::num::NonZeroU64;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use proto::bus::{self, Latest, Link, Sender};
use proto::keys;
use proto::telemetry as tm;
use proto::wire::{self, Body, Role, RunId};
use rand::SeedableRng;

use crate::build::{ClusterConfig, Pool, Rows};
use crate::rebuild::{Rebuilder, Rebuilt, Schedule};

#[derive(Clone, Debug)]
pub struct ClustererOptions {
    pub link: Link,
    pub zenoh_config: Option<PathBuf>,
    pub run: Option<RunId>,
    pub cluster: ClusterConfig,
    pub cluster_every: NonZeroU64,
    /// Transitions kept for drawing the buffer (the newest).
    pub capacity: usize,
    pub expert_dataset: Option<PathBuf>,
    pub seed: u64,
    pub metrics: Option<SocketAddr>,
}

/// The newest `capacity` transitions as `concat(obs, action)` rows with their rewards.
struct Recent {
    dim: usize,
    capacity: usize,
    rows: Vec<f32>,
    rewards: Vec<f32>,
    /// Index of the oldest item once full.
    head: usize,
}

impl Recent {
    fn new(dim: usize, capacity: usize) -> Self {
        Self { dim, capacity, rows: Vec::new(), rewards: Vec::new(), head: 0 }
    }

    fn push(&mut self, obs: &[f32], action: &[f32], reward: f32) {
        if self.rewards.len() < self.capacity {
            self.rows.extend_from_slice(obs);
            self.rows.extend_from_slice(action);
            self.rewards.push(reward);
        } else {
            let at = self.head * self.dim;
            self.rows[at..at + obs.len()].copy_from_slice(obs);
            self.rows[at + obs.len()..at + self.dim].copy_from_slice(action);
            self.rewards[self.head] = reward;
            self.head = (self.head + 1) % self.capacity;
        }
    }
}

impl Pool for Recent {
    fn len(&self) -> usize {
        self.rewards.len()
    }

    fn item(&self, i: usize, out: &mut Vec<f32>) -> f32 {
        let j = (self.head + i) % self.rewards.len();
        out.extend_from_slice(&self.rows[j * self.dim..(j + 1) * self.dim]);
        self.rewards[j]
    }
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
    let every = opts.cluster_every;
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
    // Picture runs are clustered by the encoder's embedding, which only the learner holds.
    anyhow::ensure!(
        hello.spec.encoder.is_none(),
        "run {run} ({}) has picture observations: the clusterer holds no image encoder to embed them; \
         run selective sampling on pictures in `learner train`",
        hello.env
    );
    let (o, a) = (hello.spec.obs_dim, hello.spec.act_dim);
    if let Some((eo, ea, _)) = &expert {
        if (*eo, *ea) != (o, a) {
            anyhow::bail!("the expert dataset has obs/action dims {eo}/{ea} but the run's env {} has {o}/{a}", hello.env);
        }
    }
    tracing::info!(env = %hello.env, ratio = %opts.cluster.ratio, every = opts.cluster_every, "clusterer joined");
    let transitions = bus::queue(&session, &keys::all_transitions(run), 4096)?;
    let publisher = Sender::new(&session, run, keys::cluster_model(run));
    let latest = Latest::serve(&session, keys::cluster_model(run))?;
    let _beat = bus::heartbeat(&session, run, Role::Clusterer, 0);
    let mut recent = Recent::new(o + a, opts.capacity);
    // The on-policy window must be full before the first model, or it would be the warm-up.
    let min_items = opts.cluster.on_policy_degree.min(opts.capacity);
    let mut rebuilder = Rebuilder::new(
        opts.cluster.clone(),
        Schedule { first: every.get(), every },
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
        if let Err(e) = batch.validate(o, a) {
            tm::rejected("transitions", e.reason(), &format!("batch {} of actor {}: {e}", batch.seq, batch.actor_id));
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
        let _rebuild = tracing::debug_span!("rebuild", version = rebuilder.version() + 1, env_steps = received).entered();
        let clock = Instant::now();
        let expert = expert.as_ref().map(|(_, _, e)| e as &dyn Pool);
        // η is the reward here: the service has no critic.
        let Rebuilt { model, stats } = rebuilder.rebuild(received, (o, a), buf, expert, |m, _| Ok(m.rewards.clone()))?;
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
