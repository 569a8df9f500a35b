//! The networks again in candle, with candle's autograd: the oracle the hand-written forward
//! and backward passes are tested against (feature `oracle`, for tests only).

use std::collections::BTreeMap;

use candle_core::{D, DType, Device, Tensor};

use super::{LogStdMode, NetError, NetSpec};

type Result<T> = std::result::Result<T, candle_core::Error>;

/// Named candle tensors.
pub type Weights = BTreeMap<String, Tensor>;

/// The candle form of engine weights.
pub fn from_engine(w: &super::Weights) -> Result<Weights> {
    w.iter().map(|(k, a)| Ok((k.clone(), Tensor::from_slice(&a.data, a.shape.as_slice(), &Device::Cpu)?))).collect()
}

fn take(weights: &Weights, name: &str, shape: &[usize]) -> Result<Tensor> {
    let t = weights.get(name).ok_or_else(|| candle_core::Error::Msg(NetError::Missing(name.to_string()).to_string()))?;
    if t.dims() != shape {
        candle_core::bail!("tensor '{name}' has shape {:?}, expected {shape:?}", t.dims());
    }
    t.to_dtype(DType::F32)
}

#[derive(Clone, Debug)]
struct Linear {
    weight: Tensor,
    bias: Tensor,
}

impl Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.matmul(&self.weight.t()?)?.broadcast_add(&self.bias)
    }
}

/// A ReLU MLP; `relu_last` says whether the last layer is followed by ReLU too; `norms`,
/// layer norm's scale and shift after each hidden layer (before its ReLU), when it has them;
/// `renorms`, batch renormalisation's scale, shift, running mean and variance in front of
/// every layer, when it has them.
#[derive(Clone, Debug)]
struct Mlp {
    layers: Vec<Linear>,
    relu_last: bool,
    norms: Vec<(Tensor, Tensor)>,
    renorms: Vec<[Tensor; 4]>,
}

/// Which statistics batch renormalisation uses: the running ones (`None`), or the batch's
/// with `Some(clip)` as in [`super::layers::Statistics::Batch`].
pub type Renorm = Option<Option<(f32, f32)>>;

/// Batch renormalisation over the batch dimension in candle's ops; r and d are detached.
fn batch_renorm(x: &Tensor, [w, b, rm, rv]: &[Tensor; 4], mode: Renorm) -> Result<Tensor> {
    let eps = super::layers::RENORM_EPS as f64;
    let run_std = (rv + eps)?.sqrt()?;
    let normed = match mode {
        None => x.broadcast_sub(rm)?.broadcast_div(&run_std)?,
        Some(clip) => {
            let mean = x.mean_keepdim(0)?;
            let centred = x.broadcast_sub(&mean)?;
            let std = (centred.sqr()?.mean_keepdim(0)? + eps)?.sqrt()?;
            let xhat = centred.broadcast_div(&std)?;
            match clip {
                None => xhat,
                Some((r_max, d_max)) => {
                    let r = std.broadcast_div(&run_std)?.detach().clamp(1.0 / r_max, r_max)?;
                    let d = mean.broadcast_sub(rm)?.broadcast_div(&run_std)?.detach().clamp(-d_max, d_max)?;
                    xhat.broadcast_mul(&r)?.broadcast_add(&d)?
                }
            }
        }
    };
    normed.broadcast_mul(w)?.broadcast_add(b)
}

/// torch's `nn.LayerNorm` over the last dimension, in candle's ops.
fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    centred.broadcast_div(&(var + 1e-5)?.sqrt()?)?.broadcast_mul(weight)?.broadcast_add(bias)
}

impl Mlp {
    fn load(spec: &NetSpec, prefix: &str, weights: &Weights, relu_last: bool) -> Result<Self> {
        let params = spec.parameters(prefix);
        let layer_kind = |name: &str| name.rsplit('.').nth(1).map_or(String::new(), |l| l.chars().take(2).collect());
        let (renorm_params, params): (Vec<_>, Vec<_>) = params.into_iter().partition(|p| layer_kind(&p.0) == "bn");
        let (norms, linears): (Vec<_>, Vec<_>) = params.into_iter().partition(|p| layer_kind(&p.0) == "ln");
        let n = if prefix == "policy" { spec.hidden.len() } else { spec.critic_hidden().len() + 1 };
        let pair = |p: &[(String, Vec<usize>, usize)]| -> Result<(Tensor, Tensor)> {
            Ok((take(weights, &p[0].0, &p[0].1)?, take(weights, &p[1].0, &p[1].1)?))
        };
        let mut layers = Vec::with_capacity(n);
        for p in linears.chunks_exact(2).take(n) {
            let (weight, bias) = pair(p)?;
            layers.push(Linear { weight, bias });
        }
        let norms = norms.chunks_exact(2).map(pair).collect::<Result<_>>()?;
        let stats = spec.statistics(prefix);
        let renorms = renorm_params
            .chunks_exact(2)
            .zip(stats.chunks_exact(2))
            .map(|(p, s)| {
                let (w, b) = pair(p)?;
                Ok([w, b, take(weights, &s[0].0, &s[0].1)?, take(weights, &s[1].0, &s[1].1)?])
            })
            .collect::<Result<_>>()?;
        Ok(Self { layers, relu_last, norms, renorms })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, None)
    }

    fn forward_with(&self, x: &Tensor, mode: Renorm) -> Result<Tensor> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            if let Some(bn) = self.renorms.get(i) {
                h = batch_renorm(&h, bn, mode)?;
            }
            h = layer.forward(&h)?;
            if let Some((w, b)) = self.norms.get(i) {
                h = layer_norm(&h, w, b)?;
            }
            if i < last || self.relu_last {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}

const LOG_STD_MIN_TANH: f64 = super::policy::LOG_STD_MIN_TANH as f64;
const LOG_STD_MIN_CLAMP: f64 = super::policy::LOG_STD_MIN_CLAMP as f64;
const LOG_STD_MAX: f64 = super::policy::LOG_STD_MAX as f64;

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
    pub fn load(spec: &NetSpec, weights: &Weights) -> Result<Self> {
        let trunk = Mlp::load(spec, "policy", weights, true)?;
        let h = *spec.hidden.last().unwrap_or(&spec.obs_dim);
        let head = |name: &str| -> Result<Linear> {
            Ok(Linear {
                weight: take(weights, &format!("policy.{name}.weight"), &[spec.act_dim, h])?,
                bias: take(weights, &format!("policy.{name}.bias"), &[spec.act_dim])?,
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
        mean.tanh()?.broadcast_mul(&self.scale)?.broadcast_add(&self.bias)
    }
}

/// One Q network on `concat(obs, action)`.
#[derive(Clone, Debug)]
pub struct QNet {
    mlp: Mlp,
}

impl QNet {
    /// `prefix` is `q1` … `qN` or `q1_target` … `qN_target`.
    pub fn load(spec: &NetSpec, prefix: &str, weights: &Weights) -> Result<Self> {
        Ok(Self { mlp: Mlp::load(spec, prefix, weights, false)? })
    }

    /// `[batch, 1]`
    pub fn forward(&self, obs: &Tensor, action: &Tensor) -> Result<Tensor> {
        self.mlp.forward(&Tensor::cat(&[obs, action], D::Minus1)?)
    }

    /// As [`QNet::forward`], batch renormalisation by `mode`'s statistics.
    pub fn forward_with(&self, obs: &Tensor, action: &Tensor, mode: Renorm) -> Result<Tensor> {
        self.mlp.forward_with(&Tensor::cat(&[obs, action], D::Minus1)?, mode)
    }
}
