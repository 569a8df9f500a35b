//! The networks both sides run: the learner trains them, actors run the policy (and, for
//! critic-scored selection, the critic). One definition, so a weight file means the same thing
//! in every process.
//!
//! Tensor names (also the safetensors keys, loadable in PyTorch; weights are `[out, in]` as in
//! `torch.nn.Linear`):
//! - `policy.fc{i}.weight|bias` — hidden layers, ReLU after each
//! - `policy.mean.weight|bias`, `policy.log_std.weight|bias` — the Gaussian heads
//! - `q{1,2}.fc{i}.weight|bias` — twin critics on `concat(obs, action)`, last layer has 1 output
//! - targets use the prefixes `q1_target.` / `q2_target.`

use std::collections::BTreeMap;

use candle_core::{D, DType, Device, Tensor};
use serde::{Deserialize, Serialize};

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
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

/// How the policy's log-std head is bounded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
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
        }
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
        Ok(())
    }

    /// Every parameter as `(name, shape, fan_in)` in a fixed order, for `prefix` in
    /// `policy`, `q1`, `q2`, `q1_target`, `q2_target`.
    pub fn parameters(&self, prefix: &str) -> Vec<(String, Vec<usize>, usize)> {
        let mut out = Vec::new();
        let input = if prefix == "policy" { self.obs_dim } else { self.obs_dim + self.act_dim };
        let mut fan_in = input;
        for (i, &h) in self.hidden.iter().enumerate() {
            out.push((format!("{prefix}.fc{i}.weight"), vec![h, fan_in], fan_in));
            out.push((format!("{prefix}.fc{i}.bias"), vec![h], fan_in));
            fan_in = h;
        }
        if prefix == "policy" {
            for head in ["mean", "log_std"] {
                out.push((format!("{prefix}.{head}.weight"), vec![self.act_dim, fan_in], fan_in));
                out.push((format!("{prefix}.{head}.bias"), vec![self.act_dim], fan_in));
            }
        } else {
            let i = self.hidden.len();
            out.push((format!("{prefix}.fc{i}.weight"), vec![1, fan_in], fan_in));
            out.push((format!("{prefix}.fc{i}.bias"), vec![1], fan_in));
        }
        out
    }
}

/// Named tensors: a network's weights, in memory or on the wire.
pub type Weights = BTreeMap<String, Tensor>;

fn take(weights: &Weights, name: &str, shape: &[usize], check_finite: bool) -> Result<Tensor> {
    let t = weights.get(name).ok_or_else(|| NetError::Missing(name.to_string()))?;
    if t.dims() != shape {
        return Err(NetError::Shape { name: name.to_string(), got: t.dims().to_vec(), expected: shape.to_vec() });
    }
    if check_finite && !all_finite(t)? {
        return Err(NetError::NotFinite(name.to_string()));
    }
    Ok(t.clone())
}

pub fn all_finite(t: &Tensor) -> Result<bool> {
    let v = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
    Ok(v.iter().all(|x| x.is_finite()))
}

#[derive(Clone, Debug)]
struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)?)
    }
}

/// A ReLU MLP; `relu_last` says whether the last layer is followed by ReLU too.
#[derive(Clone, Debug)]
struct Mlp {
    layers: Vec<Linear>,
    relu_last: bool,
}

impl Mlp {
    fn load(spec: &NetSpec, prefix: &str, weights: &Weights, relu_last: bool, check: bool) -> Result<Self> {
        let params = spec.parameters(prefix);
        let n = if prefix == "policy" { spec.hidden.len() } else { spec.hidden.len() + 1 };
        let mut layers = Vec::with_capacity(n);
        for pair in params.chunks_exact(2).take(n) {
            layers.push(Linear {
                weight: take(weights, &pair[0].0, &pair[0].1, check)?,
                bias: take(weights, &pair[1].0, &pair[1].1, check)?,
            });
        }
        Ok(Self { layers, relu_last })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h)?;
            if i < last || self.relu_last {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}

const LOG_STD_MIN_TANH: f64 = -5.0;
const LOG_STD_MIN_CLAMP: f64 = -20.0;
const LOG_STD_MAX: f64 = 2.0;

/// A tanh-squashed diagonal Gaussian policy.
#[derive(Clone, Debug)]
pub struct Policy {
    trunk: Mlp,
    mean: Linear,
    log_std: Linear,
    mode: LogStdMode,
    /// `(high - low) / 2` and `(high + low) / 2`, shape `[act_dim]`.
    scale: Tensor,
    bias: Tensor,
    act_dim: usize,
}

/// A batch of sampled actions with their log-probabilities.
pub struct Sampled {
    /// `[batch, act_dim]`, inside the action bounds.
    pub action: Tensor,
    /// `[batch, 1]`, log π(a|s) with the tanh and scale corrections.
    pub log_prob: Tensor,
}

impl Policy {
    /// Builds the policy from `weights`. `check_finite` rejects weights holding NaN/inf: set it
    /// for anything that arrives from a file or the network.
    pub fn load(spec: &NetSpec, weights: &Weights, check_finite: bool) -> Result<Self> {
        spec.validate()?;
        let trunk = Mlp::load(spec, "policy", weights, true, check_finite)?;
        let h = *spec.hidden.last().unwrap_or(&spec.obs_dim);
        let head = |name: &str| -> Result<Linear> {
            Ok(Linear {
                weight: take(weights, &format!("policy.{name}.weight"), &[spec.act_dim, h], check_finite)?,
                bias: take(weights, &format!("policy.{name}.bias"), &[spec.act_dim], check_finite)?,
            })
        };
        let device = trunk.layers.first().map(|l| l.weight.device().clone()).unwrap_or(Device::Cpu);
        let scale: Vec<f32> = spec.action_low.iter().zip(&spec.action_high).map(|(l, h)| ((h - l) / 2.0) as f32).collect();
        let bias: Vec<f32> = spec.action_low.iter().zip(&spec.action_high).map(|(l, h)| ((h + l) / 2.0) as f32).collect();
        Ok(Self {
            trunk,
            mean: head("mean")?,
            log_std: head("log_std")?,
            mode: spec.log_std,
            scale: Tensor::from_vec(scale, spec.act_dim, &device)?,
            bias: Tensor::from_vec(bias, spec.act_dim, &device)?,
            act_dim: spec.act_dim,
        })
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// `(mean, log_std)` of the pre-tanh Gaussian.
    pub fn gaussian(&self, obs: &Tensor) -> Result<(Tensor, Tensor)> {
        let h = self.trunk.forward(obs)?;
        let mean = self.mean.forward(&h)?;
        let raw = self.log_std.forward(&h)?;
        let log_std = match self.mode {
            LogStdMode::TanhRescale => {
                let span = 0.5 * (LOG_STD_MAX - LOG_STD_MIN_TANH);
                ((raw.tanh()? + 1.0)? * span)?.affine(1.0, LOG_STD_MIN_TANH)?
            }
            LogStdMode::Clamp => raw.clamp(LOG_STD_MIN_CLAMP, LOG_STD_MAX)?,
        };
        Ok((mean, log_std))
    }

    /// Reparameterised samples `tanh(mean + std * noise)` scaled to the bounds; `noise` is
    /// standard normal, `[batch, act_dim]`, drawn by the caller so runs replay from a seed.
    pub fn sample(&self, obs: &Tensor, noise: &Tensor) -> Result<Sampled> {
        let (mean, log_std) = self.gaussian(obs)?;
        let std = log_std.exp()?;
        let x = (mean + (std * noise)?)?;
        let y = x.tanh()?;
        let action = y.broadcast_mul(&self.scale)?.broadcast_add(&self.bias)?;
        // log N(x; mean, std) = -noise²/2 - log std - log √(2π), since (x - mean) / std = noise.
        let half_log_2pi = 0.5 * (2.0 * std::f64::consts::PI).ln();
        let log_normal = ((noise.sqr()? * -0.5)? - log_std)?.affine(1.0, -half_log_2pi)?;
        // The change of variables through tanh and the scale; +1e-6 as in CleanRL/SB3.
        let jac = ((1.0 - y.sqr()?)?.broadcast_mul(&self.scale)? + 1e-6)?.log()?;
        let log_prob = (log_normal - jac)?.sum_keepdim(D::Minus1)?;
        Ok(Sampled { action, log_prob })
    }

    /// The deterministic action `tanh(mean)` scaled to the bounds (evaluation).
    pub fn mode(&self, obs: &Tensor) -> Result<Tensor> {
        let h = self.trunk.forward(obs)?;
        let mean = self.mean.forward(&h)?;
        Ok(mean.tanh()?.broadcast_mul(&self.scale)?.broadcast_add(&self.bias)?)
    }
}

/// One Q network on `concat(obs, action)`.
#[derive(Clone, Debug)]
pub struct QNet {
    mlp: Mlp,
}

impl QNet {
    /// `prefix` is `q1`, `q2`, `q1_target` or `q2_target`.
    pub fn load(spec: &NetSpec, prefix: &str, weights: &Weights, check_finite: bool) -> Result<Self> {
        spec.validate()?;
        Ok(Self { mlp: Mlp::load(spec, prefix, weights, false, check_finite)? })
    }

    /// `[batch, 1]`
    pub fn forward(&self, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        self.mlp.forward(&Tensor::cat(&[obs, action], D::Minus1)?)
    }
}

#[cfg(test)]
mod tests;
