//! The networks both sides run: the learner trains them, actors run the policy (and, for
//! critic-scored selection, the critic). One definition, so a weight file means the same thing
//! in every process.
//!
//! Tensor names (also the safetensors keys, loadable in PyTorch; weights are `[out, in]` as in
//! `torch.nn.Linear`):
//! - `policy.fc{i}.weight|bias` — hidden layers, ReLU after each
//! - `policy.mean.weight|bias`, `policy.log_std.weight|bias` — the Gaussian heads
//! - `q{1..N}.fc{i}.weight|bias` — the critics (twin by default, an ensemble of N) on
//!   `concat(obs, action)`, last layer has 1 output; `q{k}.ln{i}.weight|bias` with layer norm;
//!   with batch renormalisation (CrossQ) `q{k}.bn{i}.weight|bias|running_mean|running_var` in
//!   front of `fc{i}` (the running statistics are not trained)
//! - targets use the prefixes `q1_target.` … `qN_target.`
//! - with picture observations, `encoder.conv{i}.weight|bias`, `encoder.fc.*`, `encoder.ln.*`
//!   (the critics' encoder, which the policy reads too) and `encoder_target.*`
//!
//! The maths runs on flat `f32` buffers with hand-written backward passes, calling the same
//! `gemm` kernels candle uses ([`kernel`]). Why not candle's autograd: profiling a Hopper update
//! (256-256, batch 256) put 41 % of the time in gemm and the rest in per-op overhead (broadcast
//! adds, ReLU masks, zero-filled gradient buffers), 16.9 ms per critic+policy step; fusing
//! bias/ReLU and skipping the gradients that are thrown away (the critic's, during the policy
//! step) cut that severalfold (`learner bench-update`). candle stays as the test oracle
//! ([`oracle`]): the tests hold outputs and gradients to its autograd on the same weights.

use rand::Rng;
use serde::{Deserialize, Serialize};

/// Calls `$f::<P, NV>` for the runtime `$p` ∈ 1..=3 positions (or rows) and `$nv` ∈ 1..=4 vectors:
/// the AVX2 tiles' shapes (`lanes`, `winograd`).
macro_rules! dispatch {
    ($p:expr, $nv:expr, $($f:ident)::+, $($arg:expr),*) => {
        match ($p, $nv) {
            (1, 1) => $($f)::+::<1, 1>($($arg),*),
            (1, 2) => $($f)::+::<1, 2>($($arg),*),
            (1, 3) => $($f)::+::<1, 3>($($arg),*),
            (1, 4) => $($f)::+::<1, 4>($($arg),*),
            (2, 1) => $($f)::+::<2, 1>($($arg),*),
            (2, 2) => $($f)::+::<2, 2>($($arg),*),
            (2, 3) => $($f)::+::<2, 3>($($arg),*),
            (2, 4) => $($f)::+::<2, 4>($($arg),*),
            (3, 1) => $($f)::+::<3, 1>($($arg),*),
            (3, 2) => $($f)::+::<3, 2>($($arg),*),
            (3, 3) => $($f)::+::<3, 3>($($arg),*),
            (3, 4) => $($f)::+::<3, 4>($($arg),*),
            // A tile wider than its registers would read and write past the bounds asserted.
            (p, nv) => unreachable!("a tile of {p} positions × {nv} vectors"),
        }
    };
}

pub mod conv;
mod critic;
mod direct;
pub mod io;
pub mod kernel;
mod lanes;
mod layers;
#[cfg(any(test, feature = "oracle"))]
pub mod oracle;
mod policy;
pub mod pool;
mod winograd;

pub use conv::{Encoder, EncoderPass, EncoderSpec, is_pixel, pixels_to_input};
pub use critic::{Critics, QPass, QRole, value_of as critic_value};
pub use io::{Array, Weights};
use layers::Linear;
pub use layers::Tape;
pub use policy::{PolicyPass, TanhGaussian, standard_normal};

pub type Result<T> = std::result::Result<T, NetError>;

#[derive(Debug, thiserror::Error)]
pub enum NetError {
    #[error("weights are missing tensor '{0}'")]
    Missing(String),
    #[error("tensor '{name}' has shape {got:?}, expected {expected:?}")]
    Shape { name: String, got: Vec<usize>, expected: Vec<usize> },
    #[error("tensor '{0}' holds NaN or infinite values")]
    NotFinite(String),
    #[error("network spec: {0}")]
    Spec(String),
    #[error("safetensors: {0}")]
    Format(String),
    #[error("{0}")]
    Io(String),
}

/// How the policy's log-std head is bounded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum LogStdMode {
    /// CleanRL: `min + (max - min) * (tanh(x) + 1) / 2` with `[-5, 2]`; smooth, never saturates hard.
    #[default]
    TanhRescale,
    /// Haarnoja et al.: `clamp(x, -20, 2)`.
    Clamp,
}

/// The shapes that define every network of a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NetSpec {
    pub obs_dim: usize,
    pub act_dim: usize,
    pub hidden: Vec<usize>,
    pub log_std: LogStdMode,
    /// Action bounds: the policy's tanh output is mapped onto `[low, high]`.
    pub action_low: Vec<f64>,
    pub action_high: Vec<f64>,
    /// Picture observations go through this encoder first; the policy and critic layers then
    /// read its features. The critics train it; the policy reads its output detached.
    #[serde(default)]
    pub encoder: Option<EncoderSpec>,
    /// The critics' shape: how many, and whether layer norm follows their hidden layers.
    #[serde(default)]
    pub critic: CriticSpec,
}

/// The critics' own shape (issue 32).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CriticSpec {
    /// Q networks: 2 is SAC's twin; more is an ensemble whose target takes the minimum over a
    /// random 2 of them and whose value for the policy is their mean (REDQ, RLPD).
    pub count: usize,
    /// Layer norm between every hidden layer and its ReLU (RLPD, SimbaV2).
    pub norm: bool,
    /// Batch renormalisation in front of every linear layer (CrossQ).
    #[serde(default)]
    pub renorm: bool,
    /// The critics' hidden widths when they differ from the policy's (CrossQ's are wider);
    /// empty: [`NetSpec::hidden`].
    #[serde(default)]
    pub hidden: Vec<usize>,
}

impl Default for CriticSpec {
    fn default() -> Self {
        Self { count: 2, norm: false, renorm: false, hidden: Vec::new() }
    }
}

impl NetSpec {
    /// The networks for `env` with `hidden` layer widths.
    pub fn for_env(env: &crate::EnvSpec, hidden: Vec<usize>, log_std: LogStdMode) -> Self {
        NetSpec {
            obs_dim: env.observation.dim(),
            act_dim: env.action.dim(),
            hidden,
            log_std,
            action_low: env.action.low().to_vec(),
            action_high: env.action.high().to_vec(),
            encoder: None,
            critic: CriticSpec::default(),
        }
    }

    /// The critics' hidden widths.
    pub fn critic_hidden(&self) -> &[usize] {
        if self.critic.hidden.is_empty() { &self.hidden } else { &self.critic.hidden }
    }

    /// What the policy and critic layers read: the encoder's features, or the observation.
    pub fn features(&self) -> usize {
        self.encoder.as_ref().map_or(self.obs_dim, |e| e.features)
    }

    /// Checks what a spec from a file or the network must hold before networks are built from it.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(NetError::Spec(m));
        if self.obs_dim == 0 || self.act_dim == 0 {
            return bad(format!("obs_dim {} and act_dim {} must both be at least 1", self.obs_dim, self.act_dim));
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return bad(format!("hidden must list at least one non-zero layer width, got {:?}", self.hidden));
        }
        // Far above any real ensemble, so that a spec from the network cannot ask for an
        // absurd allocation.
        if !(2..=64).contains(&self.critic.count) {
            return bad(format!("critics must number 2 to 64, got {}", self.critic.count));
        }
        if self.critic.hidden.contains(&0) {
            return bad(format!("critic hidden widths must be non-zero, got {:?}", self.critic.hidden));
        }
        if self.critic.norm && self.critic.renorm {
            return bad("the critics take layer norm or batch renormalisation, not both".into());
        }
        if self.action_low.len() != self.act_dim || self.action_high.len() != self.act_dim {
            return bad(format!(
                "{} / {} action bounds for act_dim {}",
                self.action_low.len(),
                self.action_high.len(),
                self.act_dim
            ));
        }
        if self.action_low.iter().zip(&self.action_high).any(|(l, h)| !(l.is_finite() && h.is_finite() && l < h)) {
            return bad("action bounds must be finite with low < high".into());
        }
        if let Some(e) = &self.encoder {
            e.validate()?;
            if e.input_len() != self.obs_dim {
                return bad(format!(
                    "the encoder reads {}×{}×{} = {} values, the observation has {}",
                    e.height,
                    e.width,
                    e.channels,
                    e.input_len(),
                    self.obs_dim
                ));
            }
        }
        Ok(())
    }

    /// Every trained parameter as `(name, shape, fan_in)` in a fixed order, for `prefix` in
    /// `policy`, `q1` … `qN`, `q1_target` … `qN_target`. Normalisations' have fan-in 0.
    pub fn parameters(&self, prefix: &str) -> Vec<(String, Vec<usize>, usize)> {
        let mut out = Vec::new();
        let policy = prefix == "policy";
        let input = if policy { self.features() } else { self.features() + self.act_dim };
        let hidden = if policy { &self.hidden[..] } else { self.critic_hidden() };
        let renorm = !policy && self.critic.renorm;
        let mut fan_in = input;
        for (i, &h) in hidden.iter().enumerate() {
            if renorm {
                out.push((format!("{prefix}.bn{i}.weight"), vec![fan_in], 0));
                out.push((format!("{prefix}.bn{i}.bias"), vec![fan_in], 0));
            }
            out.push((format!("{prefix}.fc{i}.weight"), vec![h, fan_in], fan_in));
            out.push((format!("{prefix}.fc{i}.bias"), vec![h], fan_in));
            if !policy && self.critic.norm {
                out.push((format!("{prefix}.ln{i}.weight"), vec![h], 0));
                out.push((format!("{prefix}.ln{i}.bias"), vec![h], 0));
            }
            fan_in = h;
        }
        if prefix == "policy" {
            for head in ["mean", "log_std"] {
                out.push((format!("{prefix}.{head}.weight"), vec![self.act_dim, fan_in], fan_in));
                out.push((format!("{prefix}.{head}.bias"), vec![self.act_dim], fan_in));
            }
        } else {
            let i = hidden.len();
            if renorm {
                out.push((format!("{prefix}.bn{i}.weight"), vec![fan_in], 0));
                out.push((format!("{prefix}.bn{i}.bias"), vec![fan_in], 0));
            }
            out.push((format!("{prefix}.fc{i}.weight"), vec![1, fan_in], fan_in));
            out.push((format!("{prefix}.fc{i}.bias"), vec![1], fan_in));
        }
        out
    }

    /// The running statistics of `prefix`'s batch renormalisations (none without them), as
    /// `(name, shape)`: `bn{i}.running_mean`, then `bn{i}.running_var`, layer by layer.
    pub fn statistics(&self, prefix: &str) -> Vec<(String, Vec<usize>)> {
        if prefix == "policy" || !self.critic.renorm {
            return Vec::new();
        }
        self.parameters(prefix)
            .into_iter()
            .filter(|(name, _, _)| name.contains(".bn") && name.ends_with(".weight"))
            .flat_map(|(name, shape, _)| {
                let layer = name.trim_end_matches(".weight").to_string();
                [(format!("{layer}.running_mean"), shape.clone()), (format!("{layer}.running_var"), shape)]
            })
            .collect()
    }
}

/// Weights for `prefix` drawn as torch.nn.Linear draws them: `U(-1/√fan_in, 1/√fan_in)` for
/// weight and bias, tensor after tensor in [`NetSpec::parameters`] order; layer norm's as
/// torch's (scale 1, shift 0, no draw).
pub(crate) fn init_weights(spec: &NetSpec, prefix: &str, rng: &mut impl Rng) -> Weights {
    let mut w = Weights::new();
    for (name, shape, fan_in) in spec.parameters(prefix) {
        let n: usize = shape.iter().product();
        let data = match fan_in {
            0 => vec![if name.ends_with(".weight") { 1.0 } else { 0.0 }; n],
            _ => {
                let bound = 1.0 / (fan_in as f64).sqrt();
                (0..n).map(|_| rng.random_range(-bound..bound) as f32).collect()
            }
        };
        w.insert(name, Array { shape, data });
    }
    w
}

/// Which kind of layer a parameter of [`NetSpec::parameters`] belongs to, by its layer's name.
fn kind(name: &str) -> &str {
    let layer = name.rsplit('.').nth(1).unwrap_or("");
    &layer[..layer.len().min(2)]
}

/// The `(weight, bias)` pairs of `prefix`'s layers of `kind` (`fc`, `ln` or `bn`; the policy's
/// heads count as `fc`) from `weights`, each made into a layer by `build` (from the weight's
/// shape and the two tensors), in order.
fn pairs<T>(
    spec: &NetSpec,
    prefix: &str,
    weights: &Weights,
    check_finite: bool,
    want: &str,
    build: impl Fn(&[usize], Vec<f32>, Vec<f32>) -> Option<T>,
) -> Result<Vec<T>> {
    let norm = |name: &str| matches!(kind(name), "ln" | "bn");
    let params: Vec<_> =
        spec.parameters(prefix).into_iter().filter(|p| if want == "fc" { !norm(&p.0) } else { kind(&p.0) == want }).collect();
    params
        .chunks_exact(2)
        .map(|pair| {
            let (w, b) = (
                io::take(weights, &pair[0].0, &pair[0].1, check_finite)?,
                io::take(weights, &pair[1].0, &pair[1].1, check_finite)?,
            );
            build(&pair[0].1, w.data.clone(), b.data.clone())
                .ok_or_else(|| NetError::Spec(format!("{} does not fit its shape", pair[0].0)))
        })
        .collect()
}

/// The layer norms of `prefix`, in order, from `weights` (none without them).
fn norms(spec: &NetSpec, prefix: &str, weights: &Weights, check_finite: bool) -> Result<Vec<layers::LayerNorm>> {
    pairs(spec, prefix, weights, check_finite, "ln", |_, w, b| layers::LayerNorm::new(w, b))
}

/// The batch renormalisations of `prefix`, in order, with their running statistics, from
/// `weights` (none without them).
fn renorms(spec: &NetSpec, prefix: &str, weights: &Weights, check_finite: bool) -> Result<Vec<layers::BatchRenorm>> {
    let stats = spec.statistics(prefix);
    let affine = pairs(spec, prefix, weights, check_finite, "bn", |_, w, b| Some((w, b)))?;
    affine
        .into_iter()
        .zip(stats.chunks_exact(2))
        .map(|((w, b), names)| {
            let ((mean_name, shape), var_name) = (&names[0], &names[1].0);
            let mean = io::take(weights, mean_name, shape, check_finite)?.data.clone();
            let var = io::take(weights, var_name, shape, check_finite)?.data.clone();
            if var.iter().any(|v| *v < 0.0) {
                return Err(NetError::Spec(format!("{var_name} holds a negative variance")));
            }
            layers::BatchRenorm::new(w, b, mean, var).ok_or_else(|| NetError::Spec(format!("{mean_name} does not fit its shape")))
        })
        .collect()
}

/// The linear layers of `prefix`, in order, from `weights`.
fn linears(spec: &NetSpec, prefix: &str, weights: &Weights, check_finite: bool) -> Result<Vec<Linear>> {
    pairs(spec, prefix, weights, check_finite, "fc", |shape, w, b| Linear::new(shape[1], shape[0], w, b))
}

/// Initial running statistics of `prefix`'s batch renormalisations: mean 0, variance 1.
pub(crate) fn init_statistics(spec: &NetSpec, prefix: &str) -> Weights {
    spec.statistics(prefix)
        .into_iter()
        .map(|(name, shape)| {
            let v = if name.ends_with("running_var") { 1.0 } else { 0.0 };
            let n = shape.iter().product();
            (name, Array { shape, data: vec![v; n] })
        })
        .collect()
}

/// `tensors` (in [`NetSpec::parameters`] order) named for `prefix`.
fn named<'a>(spec: &NetSpec, prefix: &str, tensors: impl Iterator<Item = &'a Vec<f32>>) -> Weights {
    spec.parameters(prefix)
        .into_iter()
        .zip(tensors)
        .map(|((name, shape, _), data)| (name, Array { shape, data: data.clone() }))
        .collect()
}

/// Running statistics (in [`NetSpec::statistics`] order) named for `prefix`.
fn named_statistics<'a>(spec: &NetSpec, prefix: &str, stats: impl Iterator<Item = &'a Vec<f32>>) -> Weights {
    spec.statistics(prefix)
        .into_iter()
        .zip(stats)
        .map(|((name, shape), data)| (name, Array { shape, data: data.clone() }))
        .collect()
}

#[cfg(test)]
mod tests;
