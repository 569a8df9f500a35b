//! The distributed actor (`actor --env NAME --connect ENDPOINT`): steps `envs` environments
//! with the newest policy from the learner, chooses actions with selective sampling from the
//! clusterer's newest model (plain policy sampling, reported, when no fresh model is there),
//! and sends the transitions in batches, keeping at most `window` of them unacknowledged (the
//! actor side of the learner's samples-per-insert limiter, see the learner's `serve` module).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use candle_core::{Device, Tensor};
use proto::bus::{self, Link, Sender};
use proto::cluster::ClusterModel;
use proto::keys;
use proto::nets::{NetSpec, Policy, Weights};
use proto::telemetry as tm;
use proto::wire::{self, Body, EpisodeReport, PolicyWeights, Role, RunId, TransitionBatch};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use zenoh::Wait;

use crate::collect::{Collector, uniform_action};
use crate::env;
use crate::select::{Exploration, SelectConfig, choose};

#[derive(Clone, Debug)]
pub struct ActorOptions {
    pub env: String,
    pub env_config: env::EnvConfig,
    pub link: Link,
    pub zenoh_config: Option<PathBuf>,
    pub envs: usize,
    pub id: u32,
    pub seed: u64,
    pub run: Option<RunId>,
    /// Transitions per batch sent.
    pub batch: usize,
    /// Batches that may be unacknowledged before the actor waits for the learner.
    pub window: u64,
    /// After this long without an acknowledgement the unacknowledged batches count as lost.
    pub ack_timeout: Duration,
    /// A cluster model is fresh while the clusterer was heard from within this time.
    pub model_timeout: Duration,
    pub select: SelectConfig,
    pub metrics: Option<SocketAddr>,
    /// Stop after this many env steps (benchmarks and tests); run forever without it.
    pub max_steps: Option<u64>,
    /// Where to write a JSON summary at the end (weight latencies, drops, fallbacks).
    pub stats_out: Option<PathBuf>,
}

/// What the subscriber callbacks hand to the stepping loop.
#[derive(Default)]
struct Shared {
    policy: Option<(u64, Policy)>,
    model: Option<ClusterModel>,
    /// The last time the clusterer was heard from (a model or a heartbeat).
    clusterer_seen: Option<Instant>,
    latencies_s: Vec<f64>,
    rejected_weights: u64,
    /// When the first usable weights arrived.
    first_weights: Option<Instant>,
}

#[derive(Debug, thiserror::Error)]
enum Refused {
    #[error("weights for {got}, this actor runs {want}")]
    Env { got: String, want: String },
    #[error("weights for obs {obs} / action {act} dims, the env has {want_obs} / {want_act}")]
    Dims { obs: usize, act: usize, want_obs: usize, want_act: usize },
    #[error("weights do not load: {0}")]
    Load(String),
}

fn load_policy(w: &PolicyWeights, env: &str, want: &NetSpec) -> Result<Policy, Refused> {
    if w.env != env {
        return Err(Refused::Env { got: w.env.clone(), want: env.into() });
    }
    let s = &w.spec;
    if s.obs_dim != want.obs_dim
        || s.act_dim != want.act_dim
        || s.action_low != want.action_low
        || s.action_high != want.action_high
    {
        return Err(Refused::Dims { obs: s.obs_dim, act: s.act_dim, want_obs: want.obs_dim, want_act: want.act_dim });
    }
    let tensors =
        candle_core::safetensors::load_buffer(&w.safetensors, &Device::Cpu).map_err(|e| Refused::Load(e.to_string()))?;
    let weights: Weights = tensors.into_iter().collect();
    Policy::load(s, &weights, true).map_err(|e| Refused::Load(e.to_string()))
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
                s.policy = Some((w.version, policy));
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

fn install_model(shared: &Mutex<Shared>, model: ClusterModel, want: &NetSpec) {
    if let Err(e) = model.validate() {
        tm::rejected("cluster_model", "invalid", &e.to_string());
        return;
    }
    if model.obs_dim != want.obs_dim || model.act_dim != want.act_dim {
        let detail = format!("model for {}+{} dims, env has {}+{}", model.obs_dim, model.act_dim, want.obs_dim, want.act_dim);
        tm::rejected("cluster_model", "mismatch", &detail);
        return;
    }
    metrics::gauge!(tm::ACTOR_MODEL_VERSION).set(model.version as f64);
    if let Ok(mut s) = shared.lock() {
        s.model = Some(model);
        s.clusterer_seen = Some(Instant::now());
    }
}

#[derive(serde::Serialize)]
struct Stats {
    actor_id: u32,
    env_steps: u64,
    batches_sent: u64,
    dropped_batches: u64,
    ack_timeouts: u64,
    fallback_steps: u64,
    weight_updates: usize,
    weight_latency_p50_ms: f64,
    weight_latency_p99_ms: f64,
    weight_latency_max_ms: f64,
    weight_latencies_ms: Vec<f64>,
    rejected_weights: u64,
    policy_version: u64,
    /// From the start of the actor to its first usable weights.
    first_weights_after_s: Option<f64>,
    wall_s: f64,
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Policy samples for every row of `obs` (`n × obs_dim`), `per_row` each: `n·per_row × act_dim`.
fn sample(policy: &Policy, obs: &[f32], obs_dim: usize, per_row: usize, rng: &mut impl rand::Rng) -> anyhow::Result<Vec<f32>> {
    let n = obs.len() / obs_dim;
    let rows: Vec<f32> = obs.chunks_exact(obs_dim).flat_map(|o| std::iter::repeat_n(o, per_row).flatten().copied()).collect();
    let a = policy.act_dim();
    let noise: Vec<f32> = (0..n * per_row * a).map(|_| StandardNormal.sample(rng)).collect();
    let input = Tensor::from_vec(rows, (n * per_row, obs_dim), &Device::Cpu)?;
    let noise = Tensor::from_vec(noise, (n * per_row, a), &Device::Cpu)?;
    Ok(policy.sample(&input, &noise)?.action.flatten_all()?.to_vec1::<f32>()?)
}

/// Runs until `max_steps` or SIGINT/SIGTERM (then writes `stats_out` and closes the session).
pub fn run(opts: &ActorOptions) -> anyhow::Result<()> {
    let start = Instant::now();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).context("installing signal handlers")?;
    }
    tm::serve(opts.metrics)?;
    // Exported at 0 from the start, so that "nothing lost" and "never fell back" are data and
    // not absent series (the dashboard plots both).
    metrics::counter!(tm::DROPPED, "key" => "transitions").absolute(0);
    metrics::counter!(tm::ACTOR_FALLBACKS).absolute(0);
    anyhow::ensure!(opts.envs > 0 && opts.batch > 0 && opts.window > 0, "--envs, --batch and --window must be at least 1");
    anyhow::ensure!(
        opts.select.mode != Exploration::ArgmaxQ,
        "--exploration argmax-q needs the critic, which only the learner holds; use softmax, argmax-group or sac"
    );
    let mut collectors = Vec::with_capacity(opts.envs);
    for i in 0..opts.envs {
        let seed = opts.seed.wrapping_add(7919 * opts.id as u64 + i as u64);
        collectors.push(
            Collector::new(env::make_with(&opts.env, &opts.env_config)?, seed)
                .with_context(|| format!("starting {}", opts.env))?,
        );
    }
    let spec = NetSpec::for_env(collectors[0].env().spec(), Vec::new(), Default::default());
    let (obs_dim, act_dim) = (spec.obs_dim, spec.act_dim);
    let session = bus::open(&opts.link, opts.zenoh_config.as_deref())?;
    let run = bus::discover_run(&session, opts.run, Duration::from_secs(24 * 3600))?;
    // Every log line of this actor carries its id and run.
    let _span = tracing::info_span!("actor", id = opts.id, run = %run).entered();
    tracing::info!(env = %opts.env, envs = opts.envs, "actor joined");

    let shared: Arc<Mutex<Shared>> = Arc::default();
    let subscribe = |key: String, kind: &'static str, f: Box<dyn Fn(Body) + Send + Sync>| {
        session
            .declare_subscriber(&key)
            .callback(move |sample| {
                if let Some(body) = bus::accept(kind, &bus::payload(&sample), run) {
                    f(body)
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("cannot subscribe to {key}: {e}"))
    };
    let (s1, env_name, spec1) = (Arc::clone(&shared), opts.env.clone(), spec.clone());
    let _weights = subscribe(
        keys::weights(run),
        "weights",
        Box::new(move |b| {
            if let Body::Weights(w) = b {
                install_weights(&s1, w, &env_name, &spec1, true);
            }
        }),
    )?;
    let (s2, spec2) = (Arc::clone(&shared), spec.clone());
    let _models = subscribe(
        keys::cluster_model(run),
        "cluster_model",
        Box::new(move |b| {
            if let Body::ClusterModel(m) = b {
                install_model(&s2, m, &spec2);
            }
        }),
    )?;
    let s3 = Arc::clone(&shared);
    let _clusterer = subscribe(
        format!("ss/{run}/heartbeat/clusterer/*"),
        "heartbeat",
        Box::new(move |_| {
            if let Ok(mut s) = s3.lock() {
                s.clusterer_seen = Some(Instant::now());
            }
        }),
    )?;
    let acks = bus::queue(&session, &keys::ack(run, opts.id), 1024)?;
    let sender = Sender::new(&session, run, keys::transitions(run, opts.id));
    let _beat = bus::heartbeat(&session, run, Role::Actor, opts.id);

    // A late joiner asks for what was published before it subscribed.
    if let Some((_, Body::Weights(w))) = bus::fetch(&session, &keys::weights(run), Some(run), Duration::from_secs(1)) {
        install_weights(&shared, w, &opts.env, &spec, false);
    }
    if opts.select.mode.uses_clusters() {
        if let Some((_, Body::ClusterModel(m))) =
            bus::fetch(&session, &keys::cluster_model(run), Some(run), Duration::from_millis(500))
        {
            install_model(&shared, m, &spec);
        }
    }

    let mut rng = rand_pcg::Pcg64::seed_from_u64(opts.seed ^ (0x9e37_79b9 * (opts.id as u64 + 1)));
    let (mut steps, mut seq, mut acked, mut dropped, mut ack_timeouts, mut fallbacks) = (0u64, 0u64, 0u64, 0u64, 0u64, 0u64);
    let mut batch: Vec<proto::Transition> = Vec::with_capacity(opts.batch + opts.envs);
    let mut episodes = Vec::new();
    let mut batch_version = None;
    let mut using_model = None::<bool>;
    let mut last_return = None;
    let mut report = Instant::now();
    let mut report_steps = 0;
    let mut obs = Vec::with_capacity(opts.envs * obs_dim);
    loop {
        if opts.max_steps.is_some_and(|m| steps >= m) || stop.load(std::sync::atomic::Ordering::Relaxed) {
            break;
        }
        // The newest policy and model, as the callbacks left them.
        let (policy, model) = {
            let s = shared.lock().map_err(|_| anyhow::anyhow!("actor state poisoned"))?;
            let fresh = s.clusterer_seen.is_some_and(|t| t.elapsed() < opts.model_timeout);
            (s.policy.clone(), if fresh { s.model.clone() } else { None })
        };
        obs.clear();
        for c in &collectors {
            obs.extend_from_slice(c.obs());
        }
        let version = policy.as_ref().map_or(0, |(v, _)| *v);
        batch_version.get_or_insert(version);
        let actions: Vec<f32> = match (&policy, opts.select.mode.uses_clusters(), &model) {
            (None, _, _) => collectors.iter().flat_map(|c| uniform_action(c.env(), &mut rng)).collect(),
            (Some((_, p)), true, Some(m)) => {
                if using_model != Some(true) {
                    tracing::info!(model_version = m.version, "selective sampling with the clusterer's model");
                    using_model = Some(true);
                }
                let m_c = opts.select.candidates;
                let candidates = sample(p, &obs, obs_dim, m_c, &mut rng)?;
                let mut out = Vec::with_capacity(opts.envs * act_dim);
                for (i, o) in obs.chunks_exact(obs_dim).enumerate() {
                    let cands = &candidates[i * m_c * act_dim..(i + 1) * m_c * act_dim];
                    let choice = choose(&opts.select, o, cands, act_dim, Some(m), None, &mut rng);
                    if choice.one_cluster {
                        metrics::counter!(tm::ACTOR_ONE_CLUSTER).increment(1);
                    }
                    out.extend_from_slice(&cands[choice.index * act_dim..(choice.index + 1) * act_dim]);
                }
                out
            }
            (Some((_, p)), uses, _) => {
                if uses {
                    if using_model != Some(false) {
                        tracing::warn!(
                            timeout_s = opts.model_timeout.as_secs_f64(),
                            "no fresh cluster model; falling back to plain policy sampling"
                        );
                        using_model = Some(false);
                    }
                    fallbacks += opts.envs as u64;
                    metrics::counter!(tm::ACTOR_FALLBACKS).increment(opts.envs as u64);
                }
                sample(p, &obs, obs_dim, 1, &mut rng)?
            }
        };
        for (c, a) in collectors.iter_mut().zip(actions.chunks_exact(act_dim)) {
            let Some((t, end)) = c.step_or_restart(a).with_context(|| format!("stepping {}", opts.env))? else {
                metrics::counter!(tm::ACTOR_ENV_RESTARTS).increment(1);
                continue;
            };
            batch.push(t);
            if let Some(end) = end {
                last_return = Some(end.episode_return);
                metrics::gauge!(tm::ACTOR_RETURN).set(end.episode_return);
                episodes.push(EpisodeReport { episode_return: end.episode_return, length: end.length as u64 });
            }
        }
        steps += opts.envs as u64;
        metrics::counter!(tm::ACTOR_ENV_STEPS).increment(opts.envs as u64);
        if batch.len() >= opts.batch {
            seq += 1;
            let body = Body::Transitions(TransitionBatch {
                actor_id: opts.id,
                seq,
                policy_version: batch_version.take().unwrap_or(version),
                env_steps: steps,
                transitions: std::mem::take(&mut batch),
                episodes: std::mem::take(&mut episodes),
            });
            if let Err(e) = sender.send(&body) {
                tracing::warn!("cannot send a batch: {e}");
            }
            metrics::counter!(tm::ACTOR_BATCHES).increment(1);
            // The samples-per-insert window: wait for the learner to train on what it has.
            let waited = Instant::now();
            while seq - acked >= opts.window && !stop.load(std::sync::atomic::Ordering::Relaxed) {
                match acks.recv_timeout(Duration::from_millis(50)) {
                    Ok(Some(sample)) => {
                        if let Some(Body::Ack(a)) = bus::accept("ack", &bus::payload(&sample), run) {
                            acked = acked.max(a.seq.min(seq));
                        }
                    }
                    Ok(None) => {}
                    Err(e) => anyhow::bail!("ack subscriber closed: {e}"),
                }
                if waited.elapsed() > opts.ack_timeout {
                    let lost = seq - acked;
                    dropped += lost;
                    ack_timeouts += 1;
                    metrics::counter!(tm::ACTOR_ACK_TIMEOUTS).increment(1);
                    metrics::counter!(tm::DROPPED, "key" => "transitions").increment(lost);
                    if ack_timeouts.is_power_of_two() {
                        tracing::warn!(
                            lost,
                            total_dropped = dropped,
                            "no acknowledgement from the learner in {:.1} s; counting the batches as lost",
                            opts.ack_timeout.as_secs_f64()
                        );
                    }
                    acked = seq;
                }
            }
            metrics::histogram!(tm::ACTOR_THROTTLED).record(waited.elapsed().as_secs_f64());
            // Acks that arrived while not waiting.
            while let Ok(Some(sample)) = acks.try_recv() {
                if let Some(Body::Ack(a)) = bus::accept("ack", &bus::payload(&sample), run) {
                    acked = acked.max(a.seq.min(seq));
                }
            }
            metrics::gauge!(tm::ACTOR_UNACKED).set((seq - acked) as f64);
        }
        if report.elapsed() > Duration::from_secs(10) {
            let rate = (steps - report_steps) as f64 / report.elapsed().as_secs_f64();
            tracing::info!(steps, steps_per_s = format!("{rate:.0}"), policy_version = version, using_model = using_model.unwrap_or(false), last_return = ?last_return.map(|r: f64| (r * 10.0).round() / 10.0), dropped, "actor progress");
            (report, report_steps) = (Instant::now(), steps);
        }
    }
    if let Some(path) = &opts.stats_out {
        let s = shared.lock().map_err(|_| anyhow::anyhow!("actor state poisoned"))?;
        let mut lat = s.latencies_s.clone();
        lat.sort_by(f64::total_cmp);
        let stats = Stats {
            actor_id: opts.id,
            env_steps: steps,
            batches_sent: seq,
            dropped_batches: dropped,
            ack_timeouts,
            fallback_steps: fallbacks,
            weight_updates: lat.len(),
            weight_latency_p50_ms: quantile(&lat, 0.5) * 1e3,
            weight_latency_p99_ms: quantile(&lat, 0.99) * 1e3,
            weight_latency_max_ms: lat.last().copied().unwrap_or(f64::NAN) * 1e3,
            weight_latencies_ms: lat.iter().map(|s| s * 1e3).collect(),
            rejected_weights: s.rejected_weights,
            policy_version: s.policy.as_ref().map_or(0, |(v, _)| *v),
            first_weights_after_s: s.first_weights.map(|t| t.duration_since(start).as_secs_f64()),
            wall_s: start.elapsed().as_secs_f64(),
        };
        std::fs::write(path, serde_json::to_vec_pretty(&stats)?).with_context(|| format!("cannot write {}", path.display()))?;
    }
    let _ = session.close().wait();
    Ok(())
}
