//! The wire format: every message between actor, learner and clusterer, its framing, and a
//! decoder that answers foreign, old, truncated, oversized or malformed input with an error,
//! never a panic.
//!
//! A frame is `MAGIC (4) | schema (u16 LE) | run id (u128 LE) | bincode(body)`, bincode with the
//! standard (varint) configuration and a hard size limit, and no trailing bytes.

use serde::{Deserialize, Serialize};

use crate::Transition;
use crate::cluster::ClusterModel;
use crate::nets::NetSpec;

pub const MAGIC: [u8; 4] = *b"SSZ1";
/// Bumped whenever a message changes shape; peers with another schema are refused.
/// 4: `NetSpec` carries the image encoder. 5: `ClusterModel` carries expert proposals.
/// 8: the encoder has `strided` convolutions. 9: `CriticSpec` carries batch
/// renormalisation (CrossQ) and the critics' own widths. 10: batches carry the actor's
/// [`SelectionReport`]; `ClusterModel` its build time.
pub const SCHEMA_VERSION: u16 = 10;
const HEADER: usize = 4 + 2 + 16;
/// No frame may exceed this: a 512-512 policy is ~2.5 MB, a transition batch far less.
pub const MAX_FRAME: usize = 64 << 20;

/// Identifies one training run; processes of another run are ignored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct RunId(pub u128);

impl std::fmt::Display for RunId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:032x}", self.0)
    }
}

impl std::str::FromStr for RunId {
    type Err = String;

    /// 32 hex digits, as [`RunId`]'s `Display` writes them (surrounding whitespace allowed).
    fn from_str(s: &str) -> Result<Self, String> {
        u128::from_str_radix(s.trim(), 16).map(RunId).map_err(|e| format!("'{}' is not a run id (32 hex digits): {e}", s.trim()))
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Role {
    Learner,
    Actor,
    Clusterer,
}

/// Transitions from one actor, stamped with what produced them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TransitionBatch {
    pub actor_id: u32,
    /// Numbers this actor's batches 1, 2, …; the learner acknowledges by it (see [`Ack`]).
    pub seq: u64,
    /// The policy version the actions came from (for policy-lag accounting); 0 before the
    /// actor has any weights (uniform warm-up actions).
    pub policy_version: u64,
    /// The actor's env steps so far, this batch included.
    pub env_steps: u64,
    pub transitions: Vec<Transition>,
    /// Training episodes that ended inside this batch.
    pub episodes: Vec<EpisodeReport>,
    /// How the actor's selective choices went over this batch's steps; `None` from an actor
    /// that does not select (plain SAC).
    pub selection: Option<SelectionReport>,
}

/// Selective sampling's choices over some steps, counted where they are made: the synchronous
/// trainer sums them in-process, a distributed learner from its actors' batches, and both write
/// the same `selection.csv` from them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SelectionCounts {
    /// Choices made (one per env per step).
    pub selections: u64,
    /// Seconds spent choosing (policy and selection).
    pub select_s: f64,
    /// Sum over choices of the entropy of the candidates' group distribution.
    pub entropy_sum: f64,
    /// Steps that fell back to a plain sample for want of a fresh model.
    pub fallbacks: u64,
    /// Choices whose candidates all fell in one cluster (the model could not tell them apart).
    pub one_cluster: u64,
    /// Choices that took an expert proposal over the policy's samples.
    pub proposed: u64,
    pub spread_sum: f64,
    pub spread_count: u64,
}

impl SelectionCounts {
    pub fn add(&mut self, other: &SelectionCounts) {
        self.selections = self.selections.saturating_add(other.selections);
        self.select_s += other.select_s;
        self.entropy_sum += other.entropy_sum;
        self.fallbacks = self.fallbacks.saturating_add(other.fallbacks);
        self.one_cluster = self.one_cluster.saturating_add(other.one_cluster);
        self.proposed = self.proposed.saturating_add(other.proposed);
        self.spread_sum += other.spread_sum;
        self.spread_count = self.spread_count.saturating_add(other.spread_count);
    }
}

/// The cluster model a set of choices was made with, as the diagnostics name it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ModelSummary {
    pub version: u64,
    pub n_clusters: u64,
    /// Seconds the clusterer took to build it (linkage and k-means).
    pub build_s: f64,
    pub expert_fraction_top5: f32,
}

impl ModelSummary {
    pub fn of(model: &ClusterModel) -> Self {
        Self {
            version: model.version,
            n_clusters: model.values.len() as u64,
            build_s: f64::from(model.build_s),
            expert_fraction_top5: model.expert_fraction_top5,
        }
    }
}

/// An actor's [`SelectionCounts`] since its previous batch, the newest model it chose with,
/// and its rolling rank correlations of the chosen value (and margin) with the return that
/// followed in its first env.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SelectionReport {
    pub counts: SelectionCounts,
    pub model: Option<ModelSummary>,
    pub return_corr: Option<f64>,
    pub margin_corr: Option<f64>,
}

impl SelectionReport {
    /// The first value that no actor could have sent: one that is not finite, a time that is
    /// negative, a fraction or a correlation outside its range. (An entropy summed from rounded
    /// probabilities may dip a hair below 0: it is only required finite.)
    fn fault(&self) -> Option<(&'static str, f64)> {
        let (c, m) = (&self.counts, self.model.unwrap_or_default());
        let checks = [
            ("select_s", c.select_s, 0.0, f64::INFINITY),
            ("entropy_sum", c.entropy_sum, f64::NEG_INFINITY, f64::INFINITY),
            ("spread_sum", c.spread_sum, 0.0, f64::INFINITY),
            ("build_s", m.build_s, 0.0, f64::INFINITY),
            ("expert_fraction_top5", f64::from(m.expert_fraction_top5), 0.0, 1.0),
            ("return_corr", self.return_corr.unwrap_or(0.0), -1.0, 1.0),
            ("margin_corr", self.margin_corr.unwrap_or(0.0), -1.0, 1.0),
        ];
        checks.into_iter().find(|&(_, v, lo, hi)| !(v.is_finite() && (lo..=hi).contains(&v))).map(|(name, v, _, _)| (name, v))
    }
}

/// Why a batch that decoded cannot be used by a run.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum BatchError {
    #[error(
        "transition {index} has obs/next_obs/action of {obs}/{next_obs}/{action} values, the run's env {want_obs}/{want_obs}/{want_act}"
    )]
    Shape { index: usize, obs: usize, next_obs: usize, action: usize, want_obs: usize, want_act: usize },
    #[error("transition {index} holds a non-finite value")]
    NotFinite { index: usize },
    #[error("transition {index}: action[{dim}] = {value} is outside the env's bounds [{low}, {high}]")]
    OutOfBounds { index: usize, dim: usize, value: f32, low: f64, high: f64 },
    #[error("transition {index}: {field} holds {value} where the run's observation is a picture (whole numbers 0-255)")]
    NotPicture { index: usize, field: &'static str, value: f32 },
    #[error("the selection report's {field} is {value}")]
    Selection { field: &'static str, value: f64 },
}

impl BatchError {
    /// The label metrics count it under.
    pub fn reason(&self) -> &'static str {
        match self {
            BatchError::Shape { .. } => "shape",
            BatchError::NotFinite { .. } => "non_finite",
            BatchError::OutOfBounds { .. } => "out_of_bounds",
            BatchError::NotPicture { .. } => "not_picture",
            BatchError::Selection { .. } => "selection",
        }
    }
}

/// How far past a bound an action may lie and still count as inside: the policy's
/// `tanh · scale + bias` in f32 can round one ulp past it, which a clip would undo.
const BOUND_SLACK: f64 = 1e-5;

impl TransitionBatch {
    /// Checks every transition against the run's spaces (observation size, the action box
    /// `low`..`high`), and the selection report's numbers: the learner and the clusterer take
    /// batches from any peer, so neither may let one of another env, with a NaN, or with an
    /// action the env could not take in.
    pub fn validate(&self, obs_dim: usize, low: &[f64], high: &[f64]) -> Result<(), BatchError> {
        if let Some((field, value)) = self.selection.as_ref().and_then(SelectionReport::fault) {
            return Err(BatchError::Selection { field, value });
        }
        let act_dim = low.len();
        for (index, t) in self.transitions.iter().enumerate() {
            if t.obs.len() != obs_dim || t.next_obs.len() != obs_dim || t.action.len() != act_dim {
                return Err(BatchError::Shape {
                    index,
                    obs: t.obs.len(),
                    next_obs: t.next_obs.len(),
                    action: t.action.len(),
                    want_obs: obs_dim,
                    want_act: act_dim,
                });
            }
            if !(t.reward.is_finite() && t.obs.iter().chain(&t.next_obs).chain(&t.action).all(|v| v.is_finite())) {
                return Err(BatchError::NotFinite { index });
            }
            for (dim, ((&value, &lo), &hi)) in t.action.iter().zip(low).zip(high).enumerate() {
                let slack = BOUND_SLACK * (hi - lo).abs().max(1.0);
                if !((lo - slack)..=(hi + slack)).contains(&(value as f64)) {
                    return Err(BatchError::OutOfBounds { index, dim, value, low: lo, high: hi });
                }
            }
        }
        Ok(())
    }

    /// Checks that every observation is a picture's bytes, as a run with an image encoder
    /// stores them: its replay keeps frames as bytes and refuses anything else, so a batch that
    /// passed [`Self::validate`] alone could still end the learner.
    pub fn validate_pictures(&self) -> Result<(), BatchError> {
        match self.transitions.iter().enumerate().find_map(|(i, t)| t.not_picture().map(|fault| (i, fault))) {
            Some((index, (field, value))) => Err(BatchError::NotPicture { index, field, value }),
            None => Ok(()),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeReport {
    pub episode_return: f64,
    pub length: u64,
}

/// Policy weights as safetensors bytes (tensor names in [`crate::nets`]), with the spec and env
/// they belong to so an actor of another env or shape refuses them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PolicyWeights {
    pub version: u64,
    pub updates: u64,
    pub env: String,
    pub spec: NetSpec,
    /// Wall clock at publication (ns since the Unix epoch), for broadcast-latency metrics.
    pub sent_unix_ns: u64,
    #[serde(with = "serde_bytes_compat")]
    pub safetensors: Vec<u8>,
}

/// The learner has inserted (and trained on) an actor's batches up to `seq`: the actor's
/// samples-per-insert window moves on.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Ack {
    pub actor_id: u32,
    pub seq: u64,
    /// Env steps the learner has consumed from all actors.
    pub learner_steps: u64,
    pub policy_version: u64,
}

/// What the learner announces on its hello key: the run's env and network shapes, which every
/// other process takes its dimensions from (never from whichever peer speaks first).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    pub env: String,
    pub spec: NetSpec,
    /// Env steps (over all actors) before the learner starts updating: the clusterer's first
    /// model waits for them, as a one-process run's does, so it is never built from warm-up
    /// actions alone.
    pub learning_starts: u64,
    /// The run's discount: actors follow the return after their choices with it, as the
    /// synchronous trainer does, for `return_corr` and `margin_corr`.
    pub gamma: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Heartbeat {
    pub role: Role,
    pub id: u32,
    pub uptime_s: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Body {
    Transitions(TransitionBatch),
    Weights(PolicyWeights),
    ClusterModel(ClusterModel),
    Heartbeat(Heartbeat),
    Ack(Ack),
    Hello(Hello),
}

impl Body {
    pub fn kind(&self) -> &'static str {
        match self {
            Body::Transitions(_) => "transitions",
            Body::Weights(_) => "weights",
            Body::ClusterModel(_) => "cluster_model",
            Body::Heartbeat(_) => "heartbeat",
            Body::Ack(_) => "ack",
            Body::Hello(_) => "hello",
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum WireError {
    #[error("frame of {0} bytes is shorter than the {HEADER}-byte header")]
    Truncated(usize),
    #[error("not a Selective Sampling frame (magic {0:02x?})")]
    Foreign([u8; 4]),
    #[error("schema {got}, this build speaks {SCHEMA_VERSION}")]
    Schema { got: u16 },
    #[error("frame of {len} bytes exceeds the {MAX_FRAME}-byte limit")]
    Oversized { len: usize },
    #[error("frame from run {got}, this process belongs to run {want}")]
    ForeignRun { got: RunId, want: RunId },
    #[error("malformed body: {0}")]
    Malformed(String),
    #[error("{0} trailing bytes after the body")]
    Trailing(usize),
    #[error("cannot encode: {0}")]
    Encode(String),
}

fn config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<MAX_FRAME>()
}

pub fn encode(run: RunId, body: &Body) -> Result<Vec<u8>, WireError> {
    let mut out = Vec::with_capacity(HEADER + 256);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&SCHEMA_VERSION.to_le_bytes());
    out.extend_from_slice(&run.0.to_le_bytes());
    let payload = bincode::serde::encode_to_vec(body, config()).map_err(|e| WireError::Encode(e.to_string()))?;
    out.extend_from_slice(&payload);
    if out.len() > MAX_FRAME {
        return Err(WireError::Oversized { len: out.len() });
    }
    Ok(out)
}

/// Nanoseconds since the Unix epoch (0 if the clock is before it).
pub fn unix_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

/// Decodes a frame of run `want` (any run when `None`).
pub fn decode(frame: &[u8], want: Option<RunId>) -> Result<(RunId, Body), WireError> {
    if frame.len() > MAX_FRAME {
        return Err(WireError::Oversized { len: frame.len() });
    }
    if frame.len() < HEADER {
        return Err(WireError::Truncated(frame.len()));
    }
    let magic: [u8; 4] = [frame[0], frame[1], frame[2], frame[3]];
    if magic != MAGIC {
        return Err(WireError::Foreign(magic));
    }
    let schema = u16::from_le_bytes([frame[4], frame[5]]);
    if schema != SCHEMA_VERSION {
        return Err(WireError::Schema { got: schema });
    }
    let mut run = [0u8; 16];
    run.copy_from_slice(&frame[6..HEADER]);
    let run = RunId(u128::from_le_bytes(run));
    if let Some(want) = want {
        if run != want {
            return Err(WireError::ForeignRun { got: run, want });
        }
    }
    let (body, used): (Body, usize) =
        bincode::serde::decode_from_slice(&frame[HEADER..], config()).map_err(|e| WireError::Malformed(e.to_string()))?;
    let rest = frame.len() - HEADER - used;
    if rest != 0 {
        return Err(WireError::Trailing(rest));
    }
    Ok((run, body))
}

/// Bytes as one length-prefixed blob rather than a sequence of numbers.
mod serde_bytes_compat {
    use serde::{Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_bytes(v)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Vec<u8>;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("bytes")
            }
            fn visit_bytes<E: serde::de::Error>(self, v: &[u8]) -> Result<Vec<u8>, E> {
                Ok(v.to_vec())
            }
            fn visit_byte_buf<E: serde::de::Error>(self, v: Vec<u8>) -> Result<Vec<u8>, E> {
                Ok(v)
            }
        }
        d.deserialize_byte_buf(V)
    }
}

#[cfg(test)]
mod tests;
