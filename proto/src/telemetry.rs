//! Prometheus metrics: every name the three processes export, described once here so the
//! dashboard (`deploy/grafana/`) and the processes cannot drift apart, and the `/metrics`
//! endpoint. Rates (steps/s, ingest/s, updates/s) are `rate()` of the counters.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};

use metrics::{Unit, describe_counter, describe_gauge, describe_histogram};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder};

pub const REJECTED: &str = "ss_messages_rejected_total";
pub const DROPPED: &str = "ss_messages_dropped_total";
/// Frame bytes this process published, by what they carry (`kind`).
pub const BYTES_SENT: &str = "ss_bytes_sent_total";

pub const LEARNER_ENV_STEPS: &str = "ss_learner_env_steps_total";
pub const LEARNER_INGESTED: &str = "ss_learner_transitions_ingested_total";
pub const LEARNER_UPDATES: &str = "ss_learner_updates_total";
pub const LEARNER_POLICY_LAG: &str = "ss_learner_policy_lag_versions";
pub const LEARNER_VERSION: &str = "ss_learner_weights_version";
pub const LEARNER_PUBLISHED: &str = "ss_learner_weights_published_total";
pub const LEARNER_WAIT: &str = "ss_learner_wait_seconds";
pub const LEARNER_ACTORS: &str = "ss_learner_live_actors";
pub const LEARNER_EVAL: &str = "ss_learner_eval_return";

pub const ACTOR_ENV_STEPS: &str = "ss_actor_env_steps_total";
pub const ACTOR_ENV_RESTARTS: &str = "ss_actor_env_restarts_total";
pub const ACTOR_BATCHES: &str = "ss_actor_batches_sent_total";
pub const ACTOR_WEIGHTS_LATENCY: &str = "ss_actor_weights_latency_seconds";
pub const ACTOR_VERSION: &str = "ss_actor_policy_version";
pub const ACTOR_UNACKED: &str = "ss_actor_unacked_batches";
pub const ACTOR_THROTTLED: &str = "ss_actor_throttle_seconds";
pub const ACTOR_ACK_TIMEOUTS: &str = "ss_actor_ack_timeouts_total";
pub const ACTOR_FALLBACKS: &str = "ss_actor_selection_fallbacks_total";
pub const ACTOR_ONE_CLUSTER: &str = "ss_actor_one_cluster_choices_total";
pub const ACTOR_PROPOSED: &str = "ss_actor_proposal_choices_total";
pub const ACTOR_ENCODER_MISSING: &str = "ss_actor_encoder_missing_steps_total";
pub const ACTOR_MODEL_VERSION: &str = "ss_actor_cluster_model_version";
pub const ACTOR_RETURN: &str = "ss_actor_episode_return";

pub const CLUSTERER_INGESTED: &str = "ss_clusterer_transitions_ingested_total";
pub const CLUSTERER_REBUILD: &str = "ss_clusterer_rebuild_seconds";
pub const CLUSTERER_CLUSTERS: &str = "ss_clusterer_clusters";
pub const CLUSTERER_BUFFER: &str = "ss_clusterer_buffer_transitions";
pub const CLUSTERER_EXPERT_TOP5: &str = "ss_clusterer_expert_fraction_top5";

#[derive(Debug, thiserror::Error)]
#[error("cannot serve /metrics on {addr}: {msg}")]
pub struct TelemetryError {
    pub addr: SocketAddr,
    pub msg: String,
}

fn describe() {
    describe_counter!(REJECTED, "Frames refused: foreign, old schema, truncated, oversized, another run or an unexpected kind");
    describe_counter!(DROPPED, "Frames lost on the way (unacknowledged batches given up on)");
    describe_counter!(BYTES_SENT, Unit::Bytes, "Frame bytes published, by what they carry");
    describe_counter!(LEARNER_ENV_STEPS, "Env steps the learner has inserted into its replay");
    describe_counter!(LEARNER_INGESTED, "Transitions received from actors");
    describe_counter!(LEARNER_UPDATES, "Critic updates done");
    describe_histogram!(LEARNER_POLICY_LAG, "Learner policy version minus the version that produced a batch");
    describe_gauge!(LEARNER_VERSION, "Version of the newest published policy");
    describe_counter!(LEARNER_PUBLISHED, "Policy weights published");
    describe_histogram!(LEARNER_WAIT, Unit::Seconds, "Each wait of the learner for transitions (sum: total idle time)");
    describe_gauge!(LEARNER_ACTORS, "Actors heard from in the last 5 s");
    describe_gauge!(LEARNER_EVAL, "Mean return of the latest evaluation");
    describe_counter!(ACTOR_ENV_STEPS, "Env steps taken by this actor");
    describe_counter!(ACTOR_ENV_RESTARTS, "Episodes lost to a simulator that went away (reconnected after)");
    describe_counter!(ACTOR_BATCHES, "Transition batches sent");
    describe_histogram!(
        ACTOR_WEIGHTS_LATENCY,
        Unit::Seconds,
        "Time from the learner publishing weights to this actor holding them"
    );
    describe_gauge!(ACTOR_VERSION, "Policy version the actor acts with");
    describe_gauge!(ACTOR_UNACKED, "Batches sent but not yet acknowledged by the learner");
    describe_histogram!(ACTOR_THROTTLED, Unit::Seconds, "Each wait of the actor for the learner to catch up (sum: total)");
    describe_counter!(ACTOR_ACK_TIMEOUTS, "Times the actor gave up waiting for an acknowledgement");
    describe_counter!(ACTOR_FALLBACKS, "Steps that fell back to plain policy sampling for want of a fresh cluster model");
    describe_counter!(
        ACTOR_ONE_CLUSTER,
        "Selections whose candidates all fell into one cluster (the model could not tell them apart)"
    );
    describe_counter!(
        ACTOR_ENCODER_MISSING,
        "Steps without the cluster model because this actor no longer held the image encoder it was built with"
    );
    describe_counter!(ACTOR_PROPOSED, "Selections that took an expert proposal over the policy's samples (--proposals)");
    describe_gauge!(ACTOR_MODEL_VERSION, "Version of the cluster model in use (0: none)");
    describe_gauge!(ACTOR_RETURN, "Return of the latest finished training episode");
    describe_counter!(CLUSTERER_INGESTED, "Transitions received by the clusterer");
    describe_histogram!(CLUSTERER_REBUILD, Unit::Seconds, "Duration of a cluster rebuild");
    describe_gauge!(CLUSTERER_CLUSTERS, "N_c of the latest model");
    describe_gauge!(CLUSTERER_BUFFER, "Transitions held for drawing the clustering buffer");
    describe_gauge!(CLUSTERER_EXPERT_TOP5, "Fraction of expert members in the 5 highest-valued clusters");
}

/// Installs the recorder and, with `addr`, serves `/metrics` there. Without it the counters
/// still count (for the logs) but nothing is exported.
pub fn serve(addr: Option<SocketAddr>) -> Result<(), TelemetryError> {
    let Some(addr) = addr else { return Ok(()) };
    let err = |e: &dyn std::fmt::Display| TelemetryError { addr, msg: e.to_string() };
    PrometheusBuilder::new()
        .with_http_listener(addr)
        .set_buckets_for_metric(Matcher::Full(LEARNER_POLICY_LAG.into()), &[0.0, 1.0, 2.0, 3.0, 5.0, 8.0, 13.0, 21.0])
        .map_err(|e| err(&e))?
        .set_buckets_for_metric(
            Matcher::Full(ACTOR_WEIGHTS_LATENCY.into()),
            &[0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 1.0],
        )
        .map_err(|e| err(&e))?
        .set_buckets_for_metric(Matcher::Full(LEARNER_WAIT.into()), &[0.0001, 0.001, 0.01, 0.1, 1.0, 10.0])
        .map_err(|e| err(&e))?
        .set_buckets_for_metric(Matcher::Full(ACTOR_THROTTLED.into()), &[0.0001, 0.001, 0.01, 0.1, 1.0, 10.0])
        .map_err(|e| err(&e))?
        .set_buckets_for_metric(Matcher::Full(CLUSTERER_REBUILD.into()), &[0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0])
        .map_err(|e| err(&e))?
        .install()
        .map_err(|e| err(&e))?;
    describe();
    // A counter that was never incremented does not exist for Prometheus, so "nothing refused"
    // would read as "no data": every process exports its refusals at 0 from the start.
    metrics::counter!(REJECTED).absolute(0);
    Ok(())
}

static REJECTED_SEEN: AtomicU64 = AtomicU64::new(0);

/// Counts a refused frame; logs the 1st, 2nd, 4th, 8th… so a flood cannot drown the log.
pub fn rejected(key: &'static str, reason: &'static str, detail: &str) {
    metrics::counter!(REJECTED, "key" => key, "reason" => reason).increment(1);
    let n = REJECTED_SEEN.fetch_add(1, Ordering::Relaxed) + 1;
    if n.is_power_of_two() {
        tracing::warn!(key, reason, total = n, "rejected a frame: {detail}");
    }
}

/// Frames refused so far by this process (all keys).
pub fn rejected_count() -> u64 {
    REJECTED_SEEN.load(Ordering::Relaxed)
}

/// Structured logs on stderr, filtered by `RUST_LOG` (default `info`), coloured on a terminal.
pub fn init_logs() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}
