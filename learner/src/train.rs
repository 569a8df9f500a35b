//! The training loop: insert experience, update SAC, evaluate, write metrics and checkpoints.
//! Experience comes from a local env (the synchronous run: env stepping from the `actor` crate,
//! in this process) or from a [`Remote`] (the distributed learner, [`crate::serve`]); the
//! schedule of updates, evaluations, logs and checkpoints is the same code for both.

use std::num::NonZeroU64;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::Context;
use proto::nets::NetSpec;

use actor::collect::{Collector, EpisodeEnd};
use actor::env;
use actor::explore::{Decision, Explorer, STREAM_EXPLORE, STREAM_SELECT};
use actor::informed::ReturnCorrelation;
use actor::rollout::Rollout;
use actor::select::Exploration;
use clusterer::rebuild::{Rebuilder, Schedule};
use proto::cluster::{ClusterModel, Source};

use crate::checkpoint::{self, FORMAT_VERSION, LoopState};
use crate::config::{Eta, TrainConfig};
use crate::metrics::csv;
use crate::metrics::plot::{self, Curve};
use crate::metrics::run_log::{Cell, RunLog, Table};
use crate::progress::Progress;
use crate::replay::ReplayBuffer;
use crate::rng::{Rng64, stream};
use crate::sac::{ActorStats, CriticStats, Sac, UpdateError};

/// Transitions from elsewhere, as one batch.
pub struct Incoming {
    pub actor_id: u32,
    pub seq: u64,
    pub transitions: Vec<proto::Transition>,
    pub episodes: Vec<EpisodeEnd>,
}

/// Experience from elsewhere (the actors, over Zenoh in [`crate::serve`]).
pub trait ExperienceSource {
    /// The next batch, or `None` after a short wait without one (the loop then checks for a
    /// stop signal and asks again).
    fn receive(&mut self) -> anyhow::Result<Option<Incoming>>;
    /// The batch has been inserted and trained on: its sender may send more.
    fn consumed(&mut self, batch: &Incoming, step: u64, critic_updates: u64) -> anyhow::Result<()>;
}

/// Where the trained policy goes when experience comes from elsewhere.
pub trait WeightPublisher {
    /// Called after every update round: publishes the weights when they are due.
    fn updated(&mut self, sac: &Sac, critic_updates: u64, step: u64) -> anyhow::Result<()>;
    /// After each evaluation.
    fn evaluated(&mut self, _mean: f64) {}
}

/// A remote source is also its publisher: over Zenoh an acknowledgement carries the policy
/// version it was trained against, so the two share state.
pub trait Remote: ExperienceSource + WeightPublisher {}
impl<T: ExperienceSource + WeightPublisher> Remote for T {}

type Connect<'a> = Box<dyn FnOnce(&Sac, u64) -> anyhow::Result<Box<dyn Remote>> + 'a>;

/// A run's source while the trainer is being built (the remote one needs the networks first).
enum Pending<'a> {
    Local(Vec<Collector>),
    Remote(Connect<'a>),
}

/// Where a run's experience comes from.
enum Experience {
    /// The trainer's own env, stepped with the live networks (so nothing is published), and
    /// how its actions are chosen: the distributed actor's code, with one env, the run's seed
    /// and actor 0's streams.
    Local(Rollout),
    /// Actors elsewhere. The trainer then holds no training env of its own.
    Remote(Box<dyn Remote>),
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Finished,
    /// A signal asked the run to stop; a checkpoint was written at `step`.
    Interrupted {
        step: u64,
    },
}

pub struct Summary {
    pub outcome: Outcome,
    pub step: u64,
    pub final_eval: Option<(f64, f64)>,
}

/// Tensor-name prefix of the encoder a picture run's cluster model was built with.
const CLUSTER_ENCODER: &str = "cluster_encoder";

/// Independent RNG streams of a run (2 and 6, exploring and selecting, are the actors' too:
/// `actor::explore`).
const STREAM_INIT: u64 = 1;
const STREAM_SAMPLE: u64 = 3;
const STREAM_UPDATE: u64 = 4;
const STREAM_CLUSTER: u64 = 5;
/// Evaluation episodes start from `reset(seed + EVAL_SEED_OFFSET + i)`: fixed, and disjoint from
/// the training env's seed.
const EVAL_SEED_OFFSET: u64 = 1_000_000;

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

pub struct Trainer {
    cfg: TrainConfig,
    out: PathBuf,
    sac: Sac,
    replay: ReplayBuffer,
    experience: Experience,
    /// None where the env is exclusive and local: evaluation then borrows the collector's.
    eval_env: Option<Box<dyn env::Env>>,
    sample_rng: Rng64,
    update_rng: Rng64,
    step: u64,
    critic_updates: u64,
    policy_updates: u64,
    rejected_updates: u64,
    wall_offset: f64,
    last_return: Option<f64>,
    last_critic: CriticStats,
    last_actor: ActorStats,
    log: RunLog,
    selective: Option<Selective>,
    /// The expert data as a buffer of its own, for `expert_mix` minibatches.
    expert_replay: Option<ReplayBuffer>,
    _lock: crate::lock::RunLock,
}

/// η from the critics: min(Q1, Q2) of each member, or its advantage over the policy's own
/// actions at the member's state (`ADVANTAGE_SAMPLES` of them).
fn critic_values(sac: &Sac, members: &clusterer::build::Members, (o, a): (usize, usize), eta: Eta, rng: &mut Rng64) -> Vec<f32> {
    let n = members.rewards.len();
    let (mut obs, mut act) = (Vec::with_capacity(n * o), Vec::with_capacity(n * a));
    for row in members.rows.chunks_exact(o + a) {
        obs.extend_from_slice(&row[..o]);
        act.extend_from_slice(&row[o..]);
    }
    let mut q = sac.q_min(&obs, &act, n, eta == Eta::TargetQ);
    if eta == Eta::Advantage {
        let k = ADVANTAGE_SAMPLES;
        let rows: Vec<f32> = obs.chunks_exact(o).flat_map(|r| (0..k).flat_map(move |_| r.iter().copied())).collect();
        let sampled = sac.sample_actions(rows.clone(), n * k, rng);
        let baseline = sac.q_min(&rows, &sampled, n * k, false);
        for (qi, b) in q.iter_mut().zip(baseline.chunks_exact(k)) {
            *qi -= (b.iter().map(|&v| v as f64).sum::<f64>() / k as f64) as f32;
        }
    }
    q
}

/// The state selective sampling adds to a run.
struct Selective {
    expert: Option<clusterer::build::Rows>,
    model: Option<ClusterModel>,
    /// With pictures: the encoder the model's clusters were built with, which candidates are
    /// classified through.
    embed: Option<proto::nets::Encoder>,
    rebuilder: Rebuilder<Rng64>,
    last_build: Option<clusterer::build::BuildStats>,
    // Since the last `selection.csv` row:
    selections: u64,
    select_s: f64,
    entropy_sum: f64,
    fallbacks: u64,
    one_cluster: u64,
    /// Choices that took an expert proposal over the policy's samples.
    proposed: u64,
    spread_sum: f64,
    spread_count: u64,
    /// Over a rolling window of choices, not reset between rows: the chosen value, and its
    /// margin over the candidates' mean, against the return that followed.
    returns: ReturnCorrelation,
    margins: ReturnCorrelation,
}

/// Choices are scored against the discounted return of this many following steps, over the
/// latest `RETURN_WINDOW` of them.
const RETURN_HORIZON: u32 = 100;
const RETURN_WINDOW: usize = 5000;
/// Policy samples per buffer member that the advantage's baseline averages over.
const ADVANTAGE_SAMPLES: usize = 8;

impl Trainer {
    /// A new run in `out` that steps its own env, or — with `resume` — the run saved there.
    pub fn new(cfg: TrainConfig, out: &Path, resume: bool) -> anyhow::Result<Self> {
        Self::build(cfg, out, resume, None)
    }

    /// A run fed by `connect`'s source, called once the networks exist (restored, on resume)
    /// so it can serve them at once. Selection then happens where the experience is made.
    pub fn remote(
        mut cfg: TrainConfig,
        out: &Path,
        resume: bool,
        connect: impl FnOnce(&Sac, u64) -> anyhow::Result<Box<dyn Remote>>,
    ) -> anyhow::Result<Self> {
        cfg.exploration = Exploration::Sac;
        Self::build(cfg, out, resume, Some(Box::new(connect)))
    }

    fn build(cfg: TrainConfig, out: &Path, resume: bool, connect: Option<Connect<'_>>) -> anyhow::Result<Self> {
        std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
        // Before anything in `out` is read or truncated.
        let lock = crate::lock::RunLock::acquire(out)?;
        proto::nets::kernel::init_threads(cfg.threads);
        // A remote run's one env is for evaluation; a local run's is for training (evaluation
        // gets a second unless the env is exclusive, like a simulator connection).
        let first_env = env::make_with(&cfg.env, &cfg.env_config)?;
        let mut spec = NetSpec::for_env(first_env.spec(), cfg.hidden.clone(), cfg.log_std);
        spec.encoder = first_env.picture().map(|p| cfg.encoder_spec(p));
        anyhow::ensure!(
            !(cfg.bootstrap_proposals && spec.encoder.is_some()),
            "bootstrap_proposals needs vector observations: {}'s are pictures, whose proposals live in the encoder's embedding",
            cfg.env
        );
        let hyper = cfg.sac_hyper();
        let mut sac = Sac::new(spec.clone(), hyper, &mut stream(cfg.seed, STREAM_INIT))?;
        let mut replay = match spec.encoder {
            Some(_) => ReplayBuffer::for_pictures(spec.obs_dim, spec.act_dim, cfg.buffer_size),
            None => ReplayBuffer::new(spec.obs_dim, spec.act_dim, cfg.buffer_size),
        };
        let (mut source, eval_env) = match connect {
            None => {
                let collector = Collector::new(first_env, cfg.seed).with_context(|| format!("starting {}", cfg.env))?;
                let eval_env = match collector.env().exclusive() {
                    true => None,
                    false => Some(env::make_with(&cfg.env, &cfg.env_config)?),
                };
                anyhow::ensure!(
                    cfg.envs == 1 || eval_env.is_some(),
                    "envs = {}: {} is one simulator, which only one env can drive",
                    cfg.envs,
                    cfg.env
                );
                let mut collectors = vec![collector];
                for i in 1..cfg.envs {
                    let env = env::make_with(&cfg.env, &cfg.env_config)?;
                    let seed = cfg.seed.wrapping_add(i as u64);
                    collectors.push(Collector::new(env, seed).with_context(|| format!("starting {} env {i}", cfg.env))?);
                }
                (Pending::Local(collectors), eval_env)
            }
            Some(connect) => (Pending::Remote(connect), Some(first_env)),
        };
        let mut state = None;
        if resume {
            let s = checkpoint::load(out, &mut sac, &mut replay)?;
            if let Pending::Local(collectors) = &mut source {
                let saved = s.collector.as_ref().with_context(|| {
                    format!("{} was saved by a distributed learner, which has no training env to resume", out.display())
                })?;
                anyhow::ensure!(
                    s.extra_collectors.len() + 1 == collectors.len(),
                    "{} was saved with {} training envs, and this run has envs = {}",
                    out.display(),
                    s.extra_collectors.len() + 1,
                    collectors.len()
                );
                for (i, (c, saved)) in collectors.iter_mut().zip(std::iter::once(saved).chain(&s.extra_collectors)).enumerate() {
                    c.restore(saved).with_context(|| format!("restoring training env {i}"))?;
                }
            }
            tracing::info!(step = s.step, replay = replay.len(), "resuming from the checkpoint");
            state = Some(s);
        }
        let keep = state.as_ref().map(|s| s.step);
        std::fs::write(out.join("config.toml"), cfg.to_toml()?)?;
        std::fs::write(out.join("net_spec.json"), serde_json::to_vec_pretty(&spec)?)?;
        let mut expert_replay = None;
        let expert = match &cfg.expert_dataset {
            None => None,
            Some(path) => {
                let data = actor::dataset::Dataset::load(path)?;
                data.check_dims(path, spec.obs_dim, spec.act_dim)?;
                let transitions = data.transitions();
                tracing::info!(path = %path.display(), episodes = data.episodes.len(), steps = transitions.len(), "expert dataset loaded");
                // SACfD: the demonstrations seed the replay (a resumed replay already holds them).
                if cfg.sacfd && state.is_none() {
                    for t in &transitions {
                        replay.push(t)?;
                    }
                }
                if cfg.expert_mix > 0.0 {
                    // A minibatch share of nothing cannot be sampled (it panicked in the sampler).
                    anyhow::ensure!(
                        !transitions.is_empty(),
                        "--expert-mix {}: {} holds no transitions to mix into the minibatches",
                        cfg.expert_mix,
                        path.display()
                    );
                    let mut buf = ReplayBuffer::new(spec.obs_dim, spec.act_dim, transitions.len());
                    for t in &transitions {
                        buf.push(t)?;
                    }
                    expert_replay = Some(buf);
                }
                Some(clusterer::build::Rows::from_transitions(&transitions))
            }
        };
        let selective = match cfg.exploration {
            Exploration::Sac => None,
            _ => Some(Selective {
                expert,
                model: state.as_ref().and_then(|s| s.cluster_model.clone()),
                embed: match (&spec.encoder, state.as_ref().and_then(|s| s.cluster_encoder.as_ref())) {
                    (Some(es), Some(w)) => Some(
                        proto::nets::Encoder::from_weights_named(es, w, CLUSTER_ENCODER, true)
                            .context("the checkpoint's cluster_encoder")?,
                    ),
                    _ => None,
                },
                rebuilder: Rebuilder::new(
                    cfg.cluster_config()?,
                    Schedule {
                        first: cfg.learning_starts,
                        every: NonZeroU64::new(cfg.cluster_every).context("cluster_every must be at least 1")?,
                    },
                    1,
                    state.as_ref().map_or(0, |s| s.step),
                    state.as_ref().map_or(0, |s| s.cluster_version),
                    state.as_ref().and_then(|s| s.cluster_rng.clone()).unwrap_or_else(|| stream(cfg.seed, STREAM_CLUSTER)),
                ),
                last_build: state.as_ref().and_then(|s| s.cluster_stats.clone()),
                selections: 0,
                select_s: 0.0,
                entropy_sum: 0.0,
                fallbacks: 0,
                one_cluster: 0,
                proposed: 0,
                spread_sum: 0.0,
                spread_count: 0,
                returns: state
                    .as_ref()
                    .and_then(|s| s.select_returns.clone())
                    .unwrap_or_else(|| ReturnCorrelation::new(RETURN_HORIZON, cfg.gamma, RETURN_WINDOW)),
                margins: state
                    .as_ref()
                    .and_then(|s| s.select_margins.clone())
                    .unwrap_or_else(|| ReturnCorrelation::new(RETURN_HORIZON, cfg.gamma, RETURN_WINDOW)),
            }),
        };
        let mut tables = vec![Table::Eval, Table::Episodes, Table::Train];
        tables.extend(selective.as_ref().map(|_| Table::Selection));
        let experience = match source {
            Pending::Local(collectors) => Experience::Local(Rollout::from_parts(
                collectors,
                Explorer::resume(
                    cfg.select_config(),
                    state.as_ref().and_then(|s| s.explore_rng.clone()).unwrap_or_else(|| stream(cfg.seed, STREAM_EXPLORE)),
                    state.as_ref().and_then(|s| s.select_rng.clone()).unwrap_or_else(|| stream(cfg.seed, STREAM_SELECT)),
                ),
            )),
            Pending::Remote(connect) => Experience::Remote(connect(&sac, state.as_ref().map_or(0, |s| s.critic_updates))?),
        };
        let mut t = Self {
            selective,
            expert_replay,
            _lock: lock,
            experience,
            eval_env,
            sample_rng: stream(cfg.seed, STREAM_SAMPLE),
            update_rng: stream(cfg.seed, STREAM_UPDATE),
            step: 0,
            critic_updates: 0,
            policy_updates: 0,
            rejected_updates: 0,
            wall_offset: 0.0,
            last_return: None,
            last_critic: CriticStats::default(),
            last_actor: ActorStats::default(),
            log: RunLog::open(out, &tables, keep)?,
            cfg,
            out: out.to_path_buf(),
            sac,
            replay,
        };
        if let Some(s) = state {
            t.step = s.step;
            t.critic_updates = s.critic_updates;
            t.policy_updates = s.policy_updates;
            t.rejected_updates = s.rejected_updates;
            t.wall_offset = s.wall_s;
            t.sample_rng = s.sample_rng;
            t.update_rng = s.update_rng;
            t.last_return = s.last_return;
        }
        Ok(t)
    }

    pub fn step(&self) -> u64 {
        self.step
    }

    pub fn replay_len(&self) -> usize {
        self.replay.len()
    }

    pub fn critic_updates(&self) -> u64 {
        self.critic_updates
    }

    pub fn sac(&self) -> &Sac {
        &self.sac
    }

    fn loop_state(&self, wall_s: f64) -> LoopState {
        LoopState {
            format_version: FORMAT_VERSION,
            step: self.step,
            critic_updates: self.critic_updates,
            policy_updates: self.policy_updates,
            rejected_updates: self.rejected_updates,
            wall_s,
            log_alpha: self.sac.scalars().log_alpha,
            adam_steps: self.sac.scalars().adam_steps,
            encoder_adam_steps: self.sac.scalars().encoder_adam_steps,
            explore_rng: self.rollout().map(|r| r.explorer().streams().0.clone()),
            sample_rng: self.sample_rng.clone(),
            update_rng: self.update_rng.clone(),
            collector: self.rollout().map(|r| r.collectors()[0].save()),
            extra_collectors: self.rollout().map_or_else(Vec::new, |r| r.collectors()[1..].iter().map(|c| c.save()).collect()),
            replay_head: self.replay.head(),
            replay_inserted: self.replay.inserted(),
            last_return: self.last_return,
            cluster_model: self.selective.as_ref().and_then(|s| s.model.clone()),
            cluster_version: self.selective.as_ref().map_or(0, |s| s.rebuilder.version()),
            cluster_rng: self.selective.as_ref().map(|s| s.rebuilder.rng().clone()),
            select_rng: self.selective.as_ref().and(self.rollout()).map(|r| r.explorer().streams().1.clone()),
            cluster_stats: self.selective.as_ref().and_then(|s| s.last_build.clone()),
            select_returns: self.selective.as_ref().map(|s| s.returns.clone()),
            select_margins: self.selective.as_ref().map(|s| s.margins.clone()),
            cluster_encoder: self.selective.as_ref().and_then(|s| s.embed.as_ref()).map(|e| e.weights_named(CLUSTER_ENCODER)),
        }
    }

    fn rollout(&self) -> Option<&Rollout> {
        match &self.experience {
            Experience::Local(r) => Some(r),
            Experience::Remote(_) => None,
        }
    }

    /// Adds one step's choice to the selection diagnostics.
    fn note_decision(&mut self, decision: &Decision, act_s: f64, track_return: bool) {
        let Some(sel) = self.selective.as_mut() else { return };
        sel.selections += 1;
        sel.select_s += act_s;
        match decision {
            Decision::Sample { fallback } => sel.fallbacks += u64::from(*fallback),
            Decision::Chosen(choice) => {
                sel.entropy_sum += choice.entropy() as f64;
                sel.one_cluster += u64::from(choice.one_cluster);
                sel.proposed += u64::from(choice.proposed);
                if let Some(spread) = choice.value_spread {
                    sel.spread_sum += spread as f64;
                    sel.spread_count += 1;
                }
                if let Some(v) = choice.value.filter(|_| track_return) {
                    sel.returns.chose(v);
                }
                if let Some(v) = choice.margin.filter(|_| track_return) {
                    sel.margins.chose(v);
                }
            }
            Decision::Uniform => {}
        }
    }

    /// Rebuilds the cluster model from the replay (paper Algorithm 1) when one is due.
    fn rebuild_clusters(&mut self) -> anyhow::Result<()> {
        let Some(sel) = self.selective.as_mut() else { return Ok(()) };
        if !self.cfg.needs_model() || !sel.rebuilder.due(self.step, self.replay.len()) {
            return Ok(());
        }
        let (o, a) = (self.sac.spec().obs_dim, self.sac.spec().act_dim);
        let expert = sel.expert.as_ref().map(|e| e as &dyn clusterer::build::Pool);
        let (sac, eta) = (&self.sac, self.cfg.eta);
        // Pictures are clustered by the encoder's embedding of the state, joined with the
        // action; the model is then read with this very encoder, kept beside it until the next
        // rebuild (the live one moves with every update).
        let embed = sac.policy().encoder().cloned();
        let built = sel.rebuilder.rebuild(self.step, (o, a), &self.replay, expert, |members, rng| {
            let values = match eta {
                Eta::Reward => members.rewards.clone(),
                Eta::Expert => members.sources.iter().map(|&s| if s == Source::Expert { 1.0 } else { 0.0 }).collect(),
                Eta::Q | Eta::TargetQ | Eta::Advantage => critic_values(sac, members, (o, a), eta, rng),
            };
            if let Some(enc) = &embed {
                clusterer::build::embed_members(enc, members, a);
            }
            Ok(values)
        })?;
        let stats = built.stats;
        tracing::debug!(
            step = self.step,
            n_clusters = stats.n_clusters,
            rebuild_s = stats.linkage_s + stats.kmeans_s,
            "cluster model rebuilt"
        );
        self.log.scalars(
            self.step,
            &[
                ("cluster/n_clusters", stats.n_clusters as f64),
                ("cluster/rebuild_s", stats.linkage_s + stats.kmeans_s),
                ("cluster/expert_fraction_top5", stats.expert_fraction_top5 as f64),
            ],
        )?;
        let mut model = built.model;
        // The encoder is this run's own snapshot (`sel.embed`); the version names its age.
        model.encoder_version = embed.is_some().then_some(self.policy_updates);
        sel.model = Some(model);
        sel.embed = embed;
        sel.last_build = Some(stats);
        Ok(())
    }

    fn log_selection(&mut self, wall_s: f64) -> anyhow::Result<()> {
        let step = self.step;
        let Some(sel) = self.selective.as_mut() else { return Ok(()) };
        let n = sel.selections.max(1) as f64;
        let (select_us, entropy, one_cluster) = (sel.select_s / n * 1e6, sel.entropy_sum / n, sel.one_cluster as f64 / n);
        let proposed = sel.proposed as f64 / n;
        let spread = (sel.spread_count > 0).then(|| sel.spread_sum / sel.spread_count as f64);
        let return_corr = sel.returns.spearman();
        let margin_corr = sel.margins.spearman();
        let cell = |v: Option<f64>| v.map_or(Cell::Blank, |v| Cell::Fixed(v, 4));
        let b = sel.last_build.clone().unwrap_or_default();
        let cells = [
            Cell::Int(b.n_clusters as u64),
            Cell::Fixed(b.linkage_s + b.kmeans_s, 4),
            Cell::Fixed(select_us, 1),
            Cell::Fixed(entropy, 4),
            Cell::F32(b.expert_fraction_top5),
            Cell::Int(sel.fallbacks),
            Cell::Int(sel.rebuilder.version()),
            Cell::Fixed(one_cluster, 4),
            cell(spread),
            cell(return_corr),
            cell(margin_corr),
            Cell::Fixed(proposed, 4),
        ];
        (sel.selections, sel.select_s, sel.entropy_sum, sel.one_cluster, sel.proposed) = (0, 0.0, 0.0, 0, 0);
        (sel.spread_sum, sel.spread_count) = (0.0, 0);
        self.log.row(Table::Selection, step, wall_s, &cells)
    }

    pub fn checkpoint(&self, wall_s: f64) -> anyhow::Result<()> {
        checkpoint::save(&self.out, &self.sac, &self.replay, &self.loop_state(wall_s))
            .with_context(|| format!("writing a checkpoint in {}", self.out.display()))
    }

    fn note_rejected(&mut self, e: UpdateError) -> anyhow::Result<()> {
        match e {
            UpdateError::Rejected { .. } => {
                self.rejected_updates += 1;
                tracing::warn!(step = self.step, rejected = self.rejected_updates, "{e}; keeping the last good weights");
                Ok(())
            }
            other => Err(other.into()),
        }
    }

    /// One round of updates, following the schedule in the config.
    fn update_round(&mut self) -> anyhow::Result<()> {
        for _ in 0..self.cfg.critic_updates {
            let batch = match &self.expert_replay {
                None => self.replay.sample(self.cfg.batch_size, &mut self.sample_rng),
                Some(expert) => {
                    let n = ((self.cfg.batch_size as f64) * self.cfg.expert_mix).round() as usize;
                    let online = self.replay.sample(self.cfg.batch_size - n, &mut self.sample_rng);
                    online.concat(expert.sample(n, &mut self.sample_rng))
                }
            };
            let bootstrap = match (&self.selective, self.cfg.bootstrap_proposals) {
                (Some(sel), true) => sel.model.as_ref().and_then(|m| m.propose_nearest(&batch.next_obs, batch.len)),
                _ => None,
            };
            let stats = match &bootstrap {
                Some(p) => self.sac.update_critic_bootstrapped(&batch, p, &mut self.update_rng),
                None => self.sac.update_critic(&batch, &mut self.update_rng),
            };
            match stats {
                Ok(s) => self.last_critic = s,
                Err(e) => self.note_rejected(e)?,
            }
            self.critic_updates += 1;
            if self.critic_updates % self.cfg.policy_every as u64 == 0 {
                for _ in 0..self.cfg.policy_updates {
                    match self.sac.update_actor(&batch, &mut self.update_rng) {
                        Ok(s) => self.last_actor = s,
                        Err(e) => self.note_rejected(e)?,
                    }
                    self.policy_updates += 1;
                }
            }
            if self.critic_updates % self.cfg.target_every as u64 == 0 {
                self.sac.update_targets();
            }
        }
        Ok(())
    }

    fn evaluate(&mut self, wall_s: f64) -> anyhow::Result<(f64, f64)> {
        let policy = self.sac.policy();
        let (episodes, seed) = (self.cfg.eval_episodes, self.cfg.seed + EVAL_SEED_OFFSET);
        let returns = match (self.eval_env.as_mut(), &mut self.experience) {
            (Some(env), _) => actor::eval::evaluate(env.as_mut(), policy, episodes, seed)?,
            (None, Experience::Local(rollout)) => {
                rollout.collectors_mut()[0].borrow_env(|env| actor::eval::evaluate(env, policy, episodes, seed))??
            }
            (None, Experience::Remote(_)) => unreachable!("a remote run always has its own eval env"),
        };
        let (mean, std) = mean_std(&returns);
        let min = returns.iter().copied().fold(f64::INFINITY, f64::min);
        let max = returns.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let cells = [Cell::F64(mean), Cell::F64(std), Cell::F64(min), Cell::F64(max)];
        self.log.row(Table::Eval, self.step, wall_s, &cells)?;
        Ok((mean, std))
    }

    fn log_episode(&mut self, end: EpisodeEnd, wall_s: f64) -> anyhow::Result<()> {
        self.last_return = Some(end.episode_return);
        let cells = [Cell::F64(end.episode_return), Cell::Int(end.length as u64)];
        self.log.row(Table::Episodes, self.step, wall_s, &cells)
    }

    fn log_train(&mut self, wall_s: f64, steps_per_s: f64) -> anyhow::Result<()> {
        let (c, a) = (self.last_critic, self.last_actor);
        let cells = [
            Cell::F32(c.q_loss),
            Cell::F32(c.q_mean),
            Cell::F32(a.policy_loss),
            Cell::F32(a.entropy),
            Cell::F64(a.alpha),
            Cell::Int(self.rejected_updates),
            Cell::Fixed(steps_per_s, 1),
        ];
        self.log.row(Table::Train, self.step, wall_s, &cells)?;
        self.log.flush()
    }

    /// One step of the local env: warm-up or exploration action, with a cluster rebuild first
    /// when one is due.
    fn local_step(&mut self) -> anyhow::Result<Incoming> {
        // A model is built as learning starts, then every `cluster_every` steps.
        self.rebuild_clusters()?;
        // Uniform actions until learning starts, then the policy (and the selection).
        let learning = self.step >= self.cfg.learning_starts;
        let policy = learning.then(|| self.sac.policy());
        let critic = (self.cfg.exploration == Exploration::ArgmaxQ).then(|| self.sac.critics());
        let model = self.selective.as_ref().and_then(|s| s.model.as_ref());
        let Experience::Local(rollout) = &mut self.experience else { unreachable!("only local runs step an env") };
        let embed = self.selective.as_ref().and_then(|s| s.embed.as_ref());
        let stepped = rollout.step(policy, model, critic, embed)?;
        if learning {
            for (i, d) in stepped.decisions.iter().enumerate() {
                // The return that followed a choice is followed in the first env only.
                self.note_decision(d, stepped.act_s, i == 0);
            }
        }
        // A lost simulator loses its episode, and its step is not counted.
        if let (Some(sel), Some(first), true) = (self.selective.as_mut(), stepped.transitions.first(), learning) {
            let end = first.terminated || first.truncated;
            sel.returns.reward(first.reward as f64, end);
            sel.margins.reward(first.reward as f64, end);
        }
        Ok(Incoming { actor_id: 0, seq: 0, transitions: stepped.transitions, episodes: stepped.episodes })
    }

    /// Trains until `cfg.steps` env steps, or until `stop` is raised (then checkpoints).
    pub fn run(&mut self, stop: &AtomicBool) -> anyhow::Result<Summary> {
        let clock = Instant::now();
        let wall = |offset: f64| offset + clock.elapsed().as_secs_f64();
        let mut progress = Progress::new(self.cfg.steps, self.step);
        let mut final_eval = None;
        let mut rate_mark = (Instant::now(), self.step);
        let mut steps_per_s = 0.0;
        while self.step < self.cfg.steps {
            if stop.load(Ordering::Relaxed) {
                self.checkpoint(wall(self.wall_offset))?;
                progress.finish(&format!("interrupted at step {}; checkpoint written", self.step));
                return Ok(Summary { outcome: Outcome::Interrupted { step: self.step }, step: self.step, final_eval });
            }
            let incoming = match &mut self.experience {
                Experience::Remote(remote) => match remote.receive()? {
                    Some(batch) => batch,
                    None => continue,
                },
                Experience::Local(_) => self.local_step()?,
            };
            let mut checkpoint_due = false;
            for transition in &incoming.transitions {
                if self.step == self.cfg.steps {
                    break;
                }
                self.replay.push(transition).with_context(|| format!("{} at env step {}", self.cfg.env, self.step + 1))?;
                self.step += 1;
                if self.step > self.cfg.learning_starts && self.step % self.cfg.update_every == 0 {
                    self.update_round()?;
                    if let Experience::Remote(remote) = &mut self.experience {
                        remote.updated(&self.sac, self.critic_updates, self.step)?;
                    }
                }
                if self.step % self.cfg.log_every == 0 {
                    let (t0, s0) = rate_mark;
                    steps_per_s = (self.step - s0) as f64 / t0.elapsed().as_secs_f64().max(1e-9);
                    rate_mark = (Instant::now(), self.step);
                    self.log_train(wall(self.wall_offset), steps_per_s)?;
                    self.log_selection(wall(self.wall_offset))?;
                }
                let at_end = self.step == self.cfg.steps;
                if at_end || (self.cfg.eval_every > 0 && self.step % self.cfg.eval_every == 0) {
                    let eval = self.evaluate(wall(self.wall_offset))?;
                    if let Experience::Remote(remote) = &mut self.experience {
                        remote.evaluated(eval.0);
                    }
                    final_eval = Some(eval);
                }
                checkpoint_due |= self.cfg.checkpoint_every > 0 && self.step % self.cfg.checkpoint_every == 0 && !at_end;
            }
            for end in &incoming.episodes {
                self.log_episode(*end, wall(self.wall_offset))?;
            }
            // After the whole arrival: a checkpoint inside it would save envs (or an actor's
            // batch) ahead of the replay.
            if checkpoint_due {
                self.checkpoint(wall(self.wall_offset))?;
            }
            if let Experience::Remote(remote) = &mut self.experience {
                remote.consumed(&incoming, self.step, self.critic_updates)?;
            }
            progress.update(self.step, self.last_return, final_eval.map(|e| e.0), steps_per_s);
        }
        self.checkpoint(wall(self.wall_offset))?;
        self.plot()?;
        progress.finish(&format!("done: {} steps, final eval {:?}", self.step, final_eval.map(|e| e.0)));
        Ok(Summary { outcome: Outcome::Finished, step: self.step, final_eval })
    }

    /// `DIR/curve.png` from `DIR/eval.csv`.
    pub fn plot(&self) -> anyhow::Result<()> {
        let (_, rows) = csv::read(&self.out.join("eval.csv"))?;
        let points = rows.iter().map(|r| (r[0], r[2], r[3])).collect();
        let title = format!("SAC ({:?}) on {}, seed {}", self.cfg.preset, self.cfg.env, self.cfg.seed);
        plot::learning_curves(&self.out.join("curve.png"), &title, &[Curve { label: "eval return", points }])
    }
}

/// Raises the returned flag on SIGINT or SIGTERM, so the loop can checkpoint and exit.
pub fn stop_on_signals() -> anyhow::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).context("installing signal handlers")?;
    }
    Ok(stop)
}
