//! The distributed actor (`actor --env NAME --connect ENDPOINT`): steps `envs` environments
//! ([`Rollout`], as the synchronous trainer does) with the newest policy from the learner and
//! the clusterer's newest model ([`PolicyClient`]; plain policy sampling, reported, when no
//! fresh model is there), and sends the transitions in batches, keeping at most `window` of them
//! unacknowledged ([`BatchWriter`], the actor side of the learner's samples-per-insert limiter,
//! see the learner's `serve` module).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use proto::bus::{self, Link};
use proto::nets::NetSpec;
use proto::telemetry as tm;
use proto::wire::{EpisodeReport, Role, RunId};
use zenoh::Wait;

use crate::diagnostics::ChoiceStats;
use crate::env;
use crate::explore::{Decision, NeedsCritic};
use crate::rollout::Rollout;
use crate::select::{Exploration, SelectConfig};

mod batch_writer;
mod policy_client;

pub use batch_writer::{BatchWriter, WriterStats};
pub use policy_client::{Current, PolicyClient, Refused, load_policy};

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

/// Raises the returned flag on SIGINT or SIGTERM, so a process's loop can stop cleanly (an
/// actor closes its session, a learner checkpoints).
pub fn stop_on_signals() -> anyhow::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop)).context("installing signal handlers")?;
    }
    Ok(stop)
}

/// Runs until `max_steps` or SIGINT/SIGTERM (then writes `stats_out` and closes the session).
pub fn run(opts: &ActorOptions) -> anyhow::Result<()> {
    let start = Instant::now();
    let stop = stop_on_signals()?;
    tm::serve(opts.metrics)?;
    // Exported at 0 from the start, so that "nothing lost" and "never fell back" are data and
    // not absent series (the dashboard plots both).
    metrics::counter!(tm::DROPPED, "key" => "transitions").absolute(0);
    metrics::counter!(tm::ACTOR_FALLBACKS).absolute(0);
    anyhow::ensure!(opts.envs > 0, "--envs must be at least 1");
    anyhow::ensure!(opts.select.mode != Exploration::ArgmaxQ, "{NeedsCritic}");
    let mut rollout =
        Rollout::new(|| Ok(env::make_with(&opts.env, &opts.env_config)?), opts.envs, opts.seed, opts.id, opts.select)?;
    let spec = NetSpec::for_env(rollout.collectors()[0].env().spec(), Vec::new(), Default::default());
    let session = bus::open(&opts.link, opts.zenoh_config.as_deref())?;
    let run = bus::discover_run(&session, opts.run, Duration::from_secs(24 * 3600))?;
    // Every log line of this actor carries its id and run.
    let _span = tracing::info_span!("actor", id = opts.id, run = %run).entered();
    tracing::info!(env = %opts.env, envs = opts.envs, "actor joined");
    let pictures = rollout.collectors()[0].env().picture().is_some();
    let client = PolicyClient::connect(&session, run, &opts.env, &spec, opts.select.mode.uses_clusters(), pictures)?;
    let mut writer = BatchWriter::new(&session, run, opts.id, opts.batch, opts.window, opts.ack_timeout)?;
    if opts.select.mode.uses_clusters() {
        // The learner writes selection.csv from what the batches say of the choices.
        let gamma = bus::announced(&session, run, Duration::from_secs(24 * 3600))?.gamma;
        anyhow::ensure!((0.0..=1.0).contains(&gamma), "the learner of run {run} announced a discount of {gamma}");
        writer = writer.counting(ChoiceStats::new(gamma, None));
    }
    let _beat = bus::heartbeat(&session, run, Role::Actor, opts.id);

    let (mut steps, mut fallbacks) = (0u64, 0u64);
    let mut using_model = None::<bool>;
    let mut last_return = None;
    let mut report = Instant::now();
    let mut report_steps = 0;
    loop {
        if opts.max_steps.is_some_and(|m| steps >= m) || stop.load(Ordering::Relaxed) {
            break;
        }
        let Current { policy, model, embed } = client.current(opts.model_timeout)?;
        let version = policy.as_ref().map_or(0, |(v, _)| *v);
        if policy.is_some() && opts.select.mode.uses_clusters() && using_model != Some(model.is_some()) {
            match &model {
                Some(m) => tracing::info!(model_version = m.version, "selective sampling with the clusterer's model"),
                None => tracing::warn!(
                    timeout_s = opts.model_timeout.as_secs_f64(),
                    "no fresh cluster model; falling back to plain policy sampling"
                ),
            }
            using_model = Some(model.is_some());
        }
        let stepped = rollout.step(policy.as_ref().map(|(_, p)| p.as_ref()), model.as_deref(), None, embed.as_deref())?;
        // As the trainer: choices count from the first policy, the return in the first env.
        let mut choices = writer.choices().filter(|_| policy.is_some());
        for (i, d) in stepped.decisions.iter().enumerate() {
            if let Some(choices) = choices.as_deref_mut() {
                choices.note(d, stepped.act_s, i == 0);
            }
            match d {
                Decision::Sample { fallback: true } => {
                    fallbacks += 1;
                    metrics::counter!(tm::ACTOR_FALLBACKS).increment(1);
                }
                Decision::Chosen(c) => {
                    metrics::counter!(tm::ACTOR_ONE_CLUSTER).increment(u64::from(c.one_cluster));
                    metrics::counter!(tm::ACTOR_PROPOSED).increment(u64::from(c.proposed));
                }
                _ => {}
            }
        }
        if let Some(choices) = choices {
            if let Some(first) = stepped.transitions.first() {
                choices.reward(first.reward as f64, first.terminated || first.truncated);
            }
            if let Some(m) = &model {
                choices.model(proto::wire::ModelSummary::of(m));
            }
        }
        metrics::counter!(tm::ACTOR_ENV_RESTARTS).increment(stepped.restarts as u64);
        for end in &stepped.episodes {
            last_return = Some(end.episode_return);
            metrics::gauge!(tm::ACTOR_RETURN).set(end.episode_return);
        }
        let episodes =
            stepped.episodes.iter().map(|e| EpisodeReport { episode_return: e.episode_return, length: e.length as u64 });
        steps += opts.envs as u64;
        metrics::counter!(tm::ACTOR_ENV_STEPS).increment(opts.envs as u64);
        writer.push(stepped.transitions, episodes, version, steps, &stop)?;
        if report.elapsed() > Duration::from_secs(10) {
            let rate = (steps - report_steps) as f64 / report.elapsed().as_secs_f64();
            let dropped = writer.stats().dropped_batches;
            // Only a bounded actor (`--max-steps`) has an end to estimate.
            let eta_s = opts.max_steps.filter(|_| rate > 0.0).map(|m| (m.saturating_sub(steps) as f64 / rate).round());
            tracing::info!(steps, steps_per_s = format!("{rate:.0}"), eta_s = ?eta_s, policy_version = version, using_model = using_model.unwrap_or(false), last_return = ?last_return.map(|r: f64| (r * 10.0).round() / 10.0), dropped, "actor progress");
            (report, report_steps) = (Instant::now(), steps);
        }
    }
    // Briefly: a learner that is gone must not hold up a stop (compose's grace is 10 s).
    writer.finish(steps, opts.ack_timeout.min(Duration::from_secs(2)))?;
    if let Some(path) = &opts.stats_out {
        let s = client.shared.lock().map_err(|_| anyhow::anyhow!("actor state poisoned"))?;
        let mut lat = s.latencies_s.clone();
        lat.sort_by(f64::total_cmp);
        let w = writer.stats();
        let stats = Stats {
            actor_id: opts.id,
            env_steps: steps,
            batches_sent: w.batches_sent,
            dropped_batches: w.dropped_batches,
            ack_timeouts: w.ack_timeouts,
            fallback_steps: fallbacks,
            weight_updates: lat.len(),
            weight_latency_p50_ms: proto::stats::quantile(&lat, 0.5) * 1e3,
            weight_latency_p99_ms: proto::stats::quantile(&lat, 0.99) * 1e3,
            weight_latency_max_ms: lat.last().copied().unwrap_or(f64::NAN) * 1e3,
            weight_latencies_ms: lat.iter().map(|s| s * 1e3).collect(),
            rejected_weights: s.rejected_weights,
            policy_version: s.policy.as_ref().map_or(0, |(v, _)| *v),
            first_weights_after_s: s.first_weights.map(|t| t.duration_since(start).as_secs_f64()),
            wall_s: start.elapsed().as_secs_f64(),
        };
        std::fs::write(path, serde_json::to_vec_pretty(&stats)?).with_context(|| format!("cannot write {}", path.display()))?;
    }
    drop(client);
    let _ = session.close().wait();
    Ok(())
}
