//! The training loop: insert experience, update SAC, evaluate, write metrics and checkpoints.
//! Experience comes through a [`Driver`]: the run's own envs in this process ([`LocalEnvs`],
//! env stepping from the `actor` crate) or actors elsewhere (the distributed learner,
//! [`crate::serve`]); the schedule of updates, evaluations, logs and checkpoints is
//! [`Trainer::run`]'s, one ingest path for both.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use anyhow::Context;
use proto::nets::NetSpec;

use actor::collect::{Collector, EpisodeEnd};
use actor::env;
use actor::explore::{Explorer, STREAM_EXPLORE, STREAM_SELECT};
use actor::rollout::Rollout;
use actor::select::Exploration;
use clusterer::rebuild::{Rebuilder, Schedule};
use proto::cluster::{ClusterModel, Source};

use crate::checkpoint::{self, FORMAT_VERSION, LoopState};
use crate::config::{Eta, TrainConfig};
use crate::diagnostics::SelectionLog;
use crate::frames::FrameLayout;
use crate::metrics::csv;
use crate::metrics::plot::{self, Curve};
use crate::metrics::run_log::{Cell, RunLog, Table};
use crate::progress::Progress;
use crate::replay::ReplayBuffer;
use crate::rng::{Rng64, stream};
use crate::sac::{ActorStats, CriticStats, Sac, UpdateError};

/// Transitions that arrived together: one step of the local envs, or one actor's batch.
pub struct Incoming {
    pub actor_id: u32,
    pub seq: u64,
    pub transitions: Vec<proto::Transition>,
    pub episodes: Vec<EpisodeEnd>,
    /// How an actor's selective choices went over these steps (`None` for the local envs,
    /// whose choices the trainer counts itself, and for actors that do not select).
    pub selection: Option<proto::wire::SelectionReport>,
}

/// Where a run's experience comes from, and what it is told back: the one seam between the
/// training loop and the two ways of running it.
pub trait Driver {
    /// The next arrival, or `None` after a short wait without one (the loop then checks for a
    /// stop signal and asks again). `core` is the run to act with.
    fn next(&mut self, core: &mut Core) -> anyhow::Result<Option<Incoming>>;
    /// After every update round (publishes the weights when they are due).
    fn updated(&mut self, _sac: &Sac, _critic_updates: u64) -> anyhow::Result<()> {
        Ok(())
    }
    /// After each evaluation.
    fn evaluated(&mut self, _mean: f64) {}
    /// The arrival has been inserted and trained on: its sender may send more.
    fn consumed(&mut self, _batch: &Incoming, _step: u64) -> anyhow::Result<()> {
        Ok(())
    }
    /// The env evaluation borrows where the run has none of its own (an exclusive simulator).
    fn borrow_env(&mut self) -> Option<&mut Collector> {
        None
    }
    /// Adds what a checkpoint keeps of the driver (its envs, its streams) to `state`.
    fn save(&self, _state: &mut LoopState, _selective: bool) {}
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Finished,
    /// A signal asked the run to stop; a checkpoint was written at `step`.
    Interrupted {
        step: u64,
    },
    /// The run's `wall_limit` passed at `step`, before `steps`; it was evaluated there.
    OutOfTime {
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

/// A run's state, whatever drives it: the networks, the replay, the counters and streams,
/// the logs, selective sampling's model.
pub struct Core {
    cfg: TrainConfig,
    out: PathBuf,
    sac: Sac,
    replay: ReplayBuffer,
    /// None where the env is exclusive and local: evaluation then borrows the driver's.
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
    /// selection.csv's counts: from the local choices, or from the actors' reports (a
    /// distributed run opens the table with the first report, as only the actors know
    /// whether they select).
    selection: Option<SelectionLog>,
    /// The expert data as a buffer of its own, for `expert_mix` minibatches.
    expert_replay: Option<ReplayBuffer>,
    _lock: crate::lock::RunLock,
}

/// A run and its driver.
pub struct Trainer<D> {
    core: Core,
    driver: D,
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
    let mut q = sac.value(&obs, &act, n, eta == Eta::TargetQ);
    if eta == Eta::Advantage {
        let k = ADVANTAGE_SAMPLES;
        let rows: Vec<f32> = obs.chunks_exact(o).flat_map(|r| (0..k).flat_map(move |_| r.iter().copied())).collect();
        let sampled = sac.sample_actions(rows.clone(), n * k, rng);
        let baseline = sac.value(&rows, &sampled, n * k, false);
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
    choices: actor::diagnostics::ChoiceStats,
}

/// Policy samples per buffer member that the advantage's baseline averages over.
const ADVANTAGE_SAMPLES: usize = 8;

/// The first half of a run's construction, the same for both drivers: the lock, the
/// networks and replay (restored, on resume, with the checkpoint's loop state).
struct Opened {
    cfg: TrainConfig,
    out: PathBuf,
    lock: crate::lock::RunLock,
    spec: NetSpec,
    sac: Sac,
    replay: ReplayBuffer,
    state: Option<LoopState>,
}

impl Opened {
    /// Also returns the env the networks' shapes were read from, for the driver to use.
    fn open(cfg: TrainConfig, out: &Path, resume: bool) -> anyhow::Result<(Self, Box<dyn env::Env>)> {
        std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
        // Before anything in `out` is read or truncated.
        let lock = crate::lock::RunLock::acquire(out)?;
        proto::nets::kernel::init_threads(cfg.threads);
        let first_env = env::make_with(&cfg.env, &cfg.env_config)?;
        let spec = cfg.net_spec(first_env.spec(), first_env.picture());
        let mut sac = Sac::new(spec.clone(), cfg.sac_hyper(), &mut stream(cfg.seed, STREAM_INIT))?;
        let mut replay = match first_env.picture() {
            Some(p) => {
                let layout = FrameLayout { pixels: p.height * p.width, channels: p.channels / p.frames, frames: p.frames };
                ReplayBuffer::for_pictures(layout, spec.act_dim, cfg.buffer_size)
            }
            None => ReplayBuffer::new(spec.obs_dim, spec.act_dim, cfg.buffer_size),
        };
        let state = match resume {
            true => {
                same_networks(out, &spec)?;
                let s = checkpoint::load(out, &mut sac, &mut replay)?;
                tracing::info!(step = s.step, replay = replay.len(), "resuming from the checkpoint");
                Some(s)
            }
            false => None,
        };
        Ok((Self { cfg, out: out.to_path_buf(), lock, spec, sac, replay, state }, first_env))
    }
}

/// A resume must build the networks the run saved: the weights are read by the names the new
/// shapes give, so `--critics 2` on an ensemble of 3 or `--critic-norm false` on a layer-norm
/// critic would otherwise drop tensors without a word (and the next checkpoint forget them).
fn same_networks(out: &Path, spec: &NetSpec) -> anyhow::Result<()> {
    let path = out.join("net_spec.json");
    // Runs older than net_spec.json: the checkpoint's shape checks are all there is.
    let Ok(text) = std::fs::read(&path) else { return Ok(()) };
    let saved: serde_json::Value =
        serde_json::from_slice(&text).with_context(|| format!("{} is not valid JSON", path.display()))?;
    let now = serde_json::to_value(spec)?;
    let (Some(saved), Some(now)) = (saved.as_object(), now.as_object()) else {
        anyhow::bail!("{} does not hold a network spec", path.display());
    };
    // A key the saved file lacks is one added since, with the value its runs had as default.
    fn agrees(saved: &serde_json::Value, now: &serde_json::Value) -> bool {
        match (saved.as_object(), now.as_object()) {
            (Some(s), Some(n)) => n.iter().all(|(k, v)| s.get(k).is_none_or(|sv| agrees(sv, v))),
            _ => saved == now,
        }
    }
    let differ: Vec<String> = now
        .iter()
        .filter(|(k, v)| saved.get(*k).is_some_and(|s| !agrees(s, v)))
        .map(|(k, v)| format!("{k}: {} in the run, {v} now", saved[k]))
        .collect();
    anyhow::ensure!(
        differ.is_empty(),
        "--resume {}: the settings give other networks than the run's ({}); a resumed run keeps its networks, so drop the flag that changes them",
        out.display(),
        differ.join("; ")
    );
    Ok(())
}

/// The expert dataset's parts a run uses: its rows for the clustering buffer, its
/// transitions in the replay (SACfD, on a fresh run) and as a buffer of their own (RLPD's mix).
fn load_expert(
    cfg: &TrainConfig,
    spec: &NetSpec,
    replay: &mut ReplayBuffer,
    fresh: bool,
) -> anyhow::Result<(Option<clusterer::build::Rows>, Option<ReplayBuffer>)> {
    let Some(path) = &cfg.expert_dataset else { return Ok((None, None)) };
    let data = actor::dataset::Dataset::load(path)?;
    data.check_dims(path, spec.obs_dim, spec.act_dim)?;
    let transitions = data.transitions();
    tracing::info!(path = %path.display(), episodes = data.episodes.len(), steps = transitions.len(), "expert dataset loaded");
    // SACfD: the demonstrations seed the replay (a resumed replay already holds them).
    if cfg.sacfd && fresh {
        for t in &transitions {
            replay.push(t)?;
        }
    }
    let mut expert_replay = None;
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
    Ok((Some(clusterer::build::Rows::from_transitions(&transitions)), expert_replay))
}

impl Selective {
    fn new(
        cfg: &TrainConfig,
        spec: &NetSpec,
        expert: Option<clusterer::build::Rows>,
        state: Option<&LoopState>,
    ) -> anyhow::Result<Self> {
        let embed = match (&spec.encoder, state.and_then(|s| s.cluster_encoder.as_ref())) {
            (Some(es), Some(w)) => Some(
                proto::nets::Encoder::from_weights_named(es, w, CLUSTER_ENCODER, true)
                    .context("the checkpoint's cluster_encoder")?,
            ),
            _ => None,
        };
        let saved_stats = state.and_then(|s| s.select_returns.clone().zip(s.select_margins.clone()));
        Ok(Self {
            expert,
            model: state.and_then(|s| s.cluster_model.clone()),
            embed,
            rebuilder: Rebuilder::new(
                cfg.cluster.clone(),
                Schedule { first: cfg.learning_starts, every: cfg.cluster.every },
                1,
                state.map_or(0, |s| s.step),
                state.map_or(0, |s| s.cluster_version),
                state.and_then(|s| s.cluster_rng.clone()).unwrap_or_else(|| stream(cfg.seed, STREAM_CLUSTER)),
            ),
            last_build: state.and_then(|s| s.cluster_stats.clone()),
            choices: actor::diagnostics::ChoiceStats::new(cfg.gamma, saved_stats),
        })
    }
}

impl Core {
    /// The second half: the files of the run, the expert data, selective sampling's state and
    /// the counters (from the checkpoint, on resume). `distributed`: a learner fed by actors,
    /// whose config.toml leaves out what only they and the clusterer use.
    fn new(o: Opened, eval_env: Option<Box<dyn env::Env>>, distributed: bool) -> anyhow::Result<Self> {
        let Opened { cfg, out, lock, spec, sac, mut replay, state } = o;
        let saved = match distributed {
            true => cfg.to_toml_learner_only()?,
            false => cfg.to_toml()?,
        };
        // Rewritten on every resume, which needs config.toml whole.
        crate::durable::write(&out.join("config.toml"), saved)?;
        crate::durable::write(&out.join("net_spec.json"), serde_json::to_vec_pretty(&spec)?)?;
        let (expert, expert_replay) = load_expert(&cfg, &spec, &mut replay, state.is_none())?;
        let selective = match cfg.select.mode {
            Exploration::Sac => None,
            _ => Some(Selective::new(&cfg, &spec, expert, state.as_ref())?),
        };
        let mut tables = vec![Table::Eval, Table::Episodes, Table::Train];
        // A resumed distributed run whose actors reported keeps their rows up to the checkpoint.
        let reported = distributed && state.is_some() && out.join(Table::Selection.file()).exists();
        let selection = (selective.is_some() || reported).then(SelectionLog::default);
        tables.extend(selection.as_ref().map(|_| Table::Selection));
        let s = state.as_ref();
        Ok(Self {
            log: RunLog::open(&out, &tables, s.map(|s| s.step))?,
            selective,
            selection,
            expert_replay,
            _lock: lock,
            eval_env,
            sample_rng: s.map_or_else(|| stream(cfg.seed, STREAM_SAMPLE), |s| s.sample_rng.clone()),
            update_rng: s.map_or_else(|| stream(cfg.seed, STREAM_UPDATE), |s| s.update_rng.clone()),
            step: s.map_or(0, |s| s.step),
            critic_updates: s.map_or(0, |s| s.critic_updates),
            policy_updates: s.map_or(0, |s| s.policy_updates),
            rejected_updates: s.map_or(0, |s| s.rejected_updates),
            wall_offset: s.map_or(0.0, |s| s.wall_s),
            last_return: s.and_then(|s| s.last_return),
            last_critic: CriticStats::default(),
            last_actor: ActorStats::default(),
            cfg,
            out,
            sac,
            replay,
        })
    }

    /// A run fed by actors elsewhere: its one env is for evaluation, and selection happens
    /// where the experience is made. The networks exist (restored, on resume) once this
    /// returns, so the caller can serve them before the first batch.
    pub fn for_actors(mut cfg: TrainConfig, out: &Path, resume: bool) -> anyhow::Result<Self> {
        cfg.select.mode = Exploration::Sac;
        let (opened, first_env) = Opened::open(cfg, out, resume)?;
        Self::new(opened, Some(first_env), true)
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

    /// The loop state a checkpoint keeps, less the driver's part ([`Driver::save`]).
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
            renorm_steps: self.sac.scalars().renorm_steps,
            explore_rng: None,
            sample_rng: self.sample_rng.clone(),
            update_rng: self.update_rng.clone(),
            collector: None,
            extra_collectors: Vec::new(),
            replay_head: self.replay.head(),
            replay_inserted: self.replay.inserted(),
            last_return: self.last_return,
            cluster_model: self.selective.as_ref().and_then(|s| s.model.clone()),
            cluster_version: self.selective.as_ref().map_or(0, |s| s.rebuilder.version()),
            cluster_rng: self.selective.as_ref().map(|s| s.rebuilder.rng().clone()),
            select_rng: None,
            cluster_stats: self.selective.as_ref().and_then(|s| s.last_build.clone()),
            select_returns: self.selective.as_ref().map(|s| s.choices.saved().0),
            select_margins: self.selective.as_ref().map(|s| s.choices.saved().1),
            cluster_encoder: self.selective.as_ref().and_then(|s| s.embed.as_ref()).map(|e| e.weights_named(CLUSTER_ENCODER)),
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
        tracing::debug!(step = self.step, n_clusters = stats.n_clusters, rebuild_s = stats.build_s(), "cluster model rebuilt");
        self.log.scalars(
            self.step,
            &[
                ("cluster/n_clusters", stats.n_clusters as f64),
                ("cluster/rebuild_s", stats.build_s()),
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
        let Some(log) = self.selection.as_mut() else { return Ok(()) };
        if let Some(sel) = self.selective.as_mut() {
            let mut report = sel.choices.take();
            // The model the rows name is the last one built (a checkpoint keeps its stats).
            report.model = Some(sel.last_build.clone().unwrap_or_default().summary(sel.rebuilder.version()));
            log.absorb(0, &report);
        }
        let cells = log.row();
        self.log.row(Table::Selection, self.step, wall_s, &cells)
    }

    /// An actor's account of its choices; the first one opens selection.csv.
    fn absorb_selection(&mut self, actor_id: u32, report: &proto::wire::SelectionReport) -> anyhow::Result<()> {
        if self.selection.is_none() {
            self.log.add(&self.out, Table::Selection)?;
            tracing::info!(actor = actor_id, "the actors select: writing selection.csv from their reports");
        }
        self.selection.get_or_insert_with(SelectionLog::default).absorb(actor_id, report);
        Ok(())
    }

    fn checkpoint(&mut self, driver: &impl Driver, wall_s: f64) -> anyhow::Result<()> {
        self.log.sync().with_context(|| format!("syncing the metrics in {}", self.out.display()))?;
        let mut state = self.loop_state(wall_s);
        driver.save(&mut state, self.selective.is_some());
        checkpoint::save(&self.out, &self.sac, &self.replay, &state)
            .with_context(|| format!("writing a checkpoint in {}", self.out.display()))?;
        // The curve so far, so a run hours in (or stopped) has one to look at; this is also the
        // end's curve (a run ends with a checkpoint). A picture that fails is not worth the run.
        if let Err(e) = self.plot() {
            tracing::warn!("curve.png not drawn: {e:#}");
        }
        Ok(())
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
        for _ in 0..self.cfg.critic_updates * self.cfg.utd {
            let batch = match &self.expert_replay {
                None => self.replay.sample(self.cfg.batch_size, &mut self.sample_rng),
                Some(expert) => {
                    let n = ((self.cfg.batch_size as f64) * self.cfg.expert_mix).round() as usize;
                    let online = self.replay.sample(self.cfg.batch_size - n, &mut self.sample_rng);
                    online.concat(expert.sample(n, &mut self.sample_rng))
                }
            };
            let bootstrap = match (&self.selective, self.cfg.bootstrap_proposals) {
                // Pictures: the model's states are the embedding of the encoder it was built
                // with, so the next pictures go through that one first.
                (Some(sel), true) => sel.model.as_ref().and_then(|m| match &sel.embed {
                    Some(enc) => m.propose_nearest(&enc.encode(&batch.next_obs, batch.len), batch.len),
                    None => m.propose_nearest(&batch.next_obs, batch.len),
                }),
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

    fn evaluate(&mut self, driver: &mut impl Driver, wall_s: f64) -> anyhow::Result<(f64, f64)> {
        let policy = self.sac.policy();
        let (episodes, seed) = (self.cfg.eval_episodes, self.cfg.seed.wrapping_add(EVAL_SEED_OFFSET));
        let returns = match (self.eval_env.as_mut(), driver.borrow_env()) {
            (Some(env), _) => actor::eval::evaluate(env.as_mut(), policy, episodes, seed)?,
            (None, Some(collector)) => collector.borrow_env(|env| actor::eval::evaluate(env, policy, episodes, seed))??,
            (None, None) => anyhow::bail!("{}: no env to evaluate on", self.cfg.env),
        };
        let (mean, std) = proto::stats::mean_std(&returns);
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

    /// `DIR/curve.png` from `DIR/eval.csv`.
    /// Draws curve.png from eval.csv; nothing before the first evaluation.
    pub fn plot(&self) -> anyhow::Result<()> {
        let (_, rows) = csv::read(&self.out.join("eval.csv"))?;
        if rows.is_empty() {
            return Ok(());
        }
        let points = rows.iter().map(|r| (r[0], r[2], r[3])).collect();
        let title = format!("SAC ({:?}) on {}, seed {}", self.cfg.preset, self.cfg.env, self.cfg.seed);
        plot::learning_curves(&self.out.join("curve.png"), &title, &[Curve { label: "eval return", points }])
    }
}

impl Trainer<LocalEnvs> {
    /// A new run in `out` that steps its own envs, or — with `resume` — the run saved there.
    pub fn new(cfg: TrainConfig, out: &Path, resume: bool) -> anyhow::Result<Self> {
        let (opened, first_env) = Opened::open(cfg, out, resume)?;
        let (driver, eval_env) = LocalEnvs::new(&opened.cfg, first_env, opened.state.as_ref(), out)?;
        Ok(Self { core: Core::new(opened, eval_env, false)?, driver })
    }
}

impl<D: Driver> Trainer<D> {
    /// `core` fed by `driver` (a distributed learner: [`Core::for_actors`] and its Zenoh side).
    pub fn with_driver(core: Core, driver: D) -> Self {
        Self { core, driver }
    }

    pub fn core(&self) -> &Core {
        &self.core
    }

    pub fn checkpoint(&mut self, wall_s: f64) -> anyhow::Result<()> {
        self.core.checkpoint(&self.driver, wall_s)
    }

    /// Trains until `cfg.steps` env steps, or until `stop` is raised (then checkpoints).
    pub fn run(&mut self, stop: &AtomicBool) -> anyhow::Result<Summary> {
        let Self { core, driver } = self;
        let clock = Instant::now();
        let wall = |offset: f64| offset + clock.elapsed().as_secs_f64();
        let mut progress = Progress::new(core.cfg.steps, core.step);
        let mut final_eval = None;
        let mut rate_mark = (Instant::now(), core.step);
        let mut steps_per_s = 0.0;
        let limit = core.cfg.wall_limit as f64;
        let mut outcome = Outcome::Finished;
        let (started_at, mut evaluated_at) = (core.step, None);
        while core.step < core.cfg.steps {
            if limit > 0.0 && wall(core.wall_offset) >= limit {
                // The budget's last evaluation is at the step it ran out, once (a resumed run
                // that is already out of time has it in eval.csv).
                if evaluated_at != Some(core.step) && core.step != started_at {
                    let eval = core.evaluate(driver, wall(core.wall_offset))?;
                    driver.evaluated(eval.0);
                    final_eval = Some(eval);
                }
                outcome = Outcome::OutOfTime { step: core.step };
                break;
            }
            if stop.load(Ordering::Relaxed) {
                core.checkpoint(driver, wall(core.wall_offset))?;
                progress.finish(&format!("interrupted at step {}; checkpoint written", core.step));
                return Ok(Summary { outcome: Outcome::Interrupted { step: core.step }, step: core.step, final_eval });
            }
            let Some(incoming) = driver.next(core)? else { continue };
            let mut checkpoint_due = false;
            if let Some(report) = &incoming.selection {
                core.absorb_selection(incoming.actor_id, report)?;
            }
            for transition in &incoming.transitions {
                if core.step == core.cfg.steps {
                    break;
                }
                core.replay.push(transition).with_context(|| format!("{} at env step {}", core.cfg.env, core.step + 1))?;
                core.step += 1;
                if core.step > core.cfg.learning_starts && core.step % core.cfg.update_every == 0 {
                    core.update_round()?;
                    driver.updated(&core.sac, core.critic_updates)?;
                }
                if core.step % core.cfg.log_every == 0 {
                    let (t0, s0) = rate_mark;
                    steps_per_s = (core.step - s0) as f64 / t0.elapsed().as_secs_f64().max(1e-9);
                    rate_mark = (Instant::now(), core.step);
                    core.log_train(wall(core.wall_offset), steps_per_s)?;
                    core.log_selection(wall(core.wall_offset))?;
                }
                let at_end = core.step == core.cfg.steps;
                if at_end || (core.cfg.eval_every > 0 && core.step % core.cfg.eval_every == 0) {
                    let eval = core.evaluate(driver, wall(core.wall_offset))?;
                    driver.evaluated(eval.0);
                    final_eval = Some(eval);
                    evaluated_at = Some(core.step);
                }
                checkpoint_due |= core.cfg.checkpoint_every > 0 && core.step % core.cfg.checkpoint_every == 0 && !at_end;
            }
            for end in &incoming.episodes {
                core.log_episode(*end, wall(core.wall_offset))?;
            }
            // After the whole arrival: a checkpoint inside it would save envs (or an actor's
            // batch) ahead of the replay.
            if checkpoint_due {
                core.checkpoint(driver, wall(core.wall_offset))?;
            }
            driver.consumed(&incoming, core.step)?;
            progress.update(core.step, core.last_return, final_eval.map(|e| e.0), steps_per_s);
        }
        core.checkpoint(driver, wall(core.wall_offset))?;
        tracing::info!(
            transitions = core.replay.len(),
            observation_bytes_per_transition = core.replay.observation_bytes() / core.replay.len().max(1),
            "replay memory"
        );
        let how = match outcome {
            Outcome::OutOfTime { .. } => format!("out of time ({} s)", core.cfg.wall_limit),
            _ => "done".into(),
        };
        progress.finish(&format!("{how}: {} steps, final eval {:?}", core.step, final_eval.map(|e| e.0)));
        Ok(Summary { outcome, step: core.step, final_eval })
    }
}

/// The run's own envs (`envs` of them, in lockstep), stepped with the live networks (so
/// nothing is published), and how their actions are chosen: the distributed actor's code,
/// with the run's seed and actor 0's streams.
pub struct LocalEnvs {
    rollout: Rollout,
}

impl LocalEnvs {
    /// The training envs (the first is `first`, env `i` seeded `seed + i`), restored from
    /// `state` on resume, and the env evaluation runs on: a second instance, unless the env is
    /// exclusive (a simulator connection), when evaluation borrows the first.
    fn new(
        cfg: &TrainConfig,
        first: Box<dyn env::Env>,
        state: Option<&LoopState>,
        out: &Path,
    ) -> anyhow::Result<(Self, Option<Box<dyn env::Env>>)> {
        let collector = Collector::new(first, cfg.seed).with_context(|| format!("starting {}", cfg.env))?;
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
        if let Some(s) = state {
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
        let explorer = Explorer::resume(
            cfg.select,
            state.and_then(|s| s.explore_rng.clone()).unwrap_or_else(|| stream(cfg.seed, STREAM_EXPLORE)),
            state.and_then(|s| s.select_rng.clone()).unwrap_or_else(|| stream(cfg.seed, STREAM_SELECT)),
        );
        Ok((Self { rollout: Rollout::from_parts(collectors, explorer) }, eval_env))
    }
}

impl Driver for LocalEnvs {
    /// One step of the envs: warm-up or exploration actions, with a cluster rebuild first when
    /// one is due (a model is built as learning starts, then every `cluster_every` steps).
    fn next(&mut self, core: &mut Core) -> anyhow::Result<Option<Incoming>> {
        core.rebuild_clusters()?;
        // Uniform actions until learning starts, then the policy (and the selection).
        let learning = core.step >= core.cfg.learning_starts;
        let policy = learning.then(|| core.sac.policy());
        let critic = (core.cfg.select.mode == Exploration::ArgmaxQ).then(|| core.sac.critics());
        let model = core.selective.as_ref().and_then(|s| s.model.as_ref());
        let embed = core.selective.as_ref().and_then(|s| s.embed.as_ref());
        let stepped = self.rollout.step(policy, model, critic, embed)?;
        if let (Some(sel), true) = (core.selective.as_mut(), learning) {
            for (i, d) in stepped.decisions.iter().enumerate() {
                // The return that followed a choice is followed in the first env only.
                sel.choices.note(d, stepped.act_s, i == 0);
            }
            // A lost simulator loses its episode, and its step is not counted.
            if let Some(first) = stepped.transitions.first() {
                sel.choices.reward(first.reward as f64, first.terminated || first.truncated);
            }
        }
        Ok(Some(Incoming { actor_id: 0, seq: 0, transitions: stepped.transitions, episodes: stepped.episodes, selection: None }))
    }

    fn borrow_env(&mut self) -> Option<&mut Collector> {
        self.rollout.collectors_mut().first_mut()
    }

    fn save(&self, state: &mut LoopState, selective: bool) {
        let (explore, select) = self.rollout.explorer().streams();
        state.explore_rng = Some(explore.clone());
        state.select_rng = selective.then(|| select.clone());
        state.collector = self.rollout.collectors().first().map(|c| c.save());
        state.extra_collectors = self.rollout.collectors()[1..].iter().map(|c| c.save()).collect();
    }
}

/// One copy of the signal set-up for every process: the actor's.
pub use actor::remote::stop_on_signals;
