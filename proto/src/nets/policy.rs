//! The tanh-squashed diagonal Gaussian policy: what the learner trains and every actor,
//! evaluation and recording runs, through the same code, so one set of weights and one noise
//! stream give the same actions everywhere, bit for bit.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use super::conv::Encoder;
use super::io::Weights;
use super::layers::{Linear, Mlp, Tape};
use super::{LogStdMode, NetSpec, Result};

// CleanRL's [-5, 2] for the tanh rescaling, Haarnoja et al.'s [-20, 2] for the clamp.
pub(crate) const LOG_STD_MAX: f32 = 2.0;
pub(crate) const LOG_STD_MIN_TANH: f32 = -5.0;
pub(crate) const LOG_STD_MIN_CLAMP: f32 = -20.0;

/// `n` standard-normal draws: the policy's noise. Every process draws it this way, so a
/// generator in the same state gives the same actions in the learner and in an actor.
pub fn standard_normal<R: Rng + ?Sized>(rng: &mut R, n: usize) -> Vec<f32> {
    (0..n).map(|_| StandardNormal.sample(rng)).collect()
}

/// The policy `obs → tanh(mean + std·ε)` mapped onto the action bounds; with picture
/// observations, the encoder's features in place of `obs`.
#[derive(Clone, Debug, PartialEq)]
pub struct TanhGaussian {
    /// The critics' encoder (picture observations only). The policy's own gradient never
    /// reaches it (`tensors()` leaves it out): the critic loss trains it, as in DrQ.
    encoder: Option<Encoder>,
    trunk: Mlp,
    mean: Linear,
    log_std: Linear,
    mode: LogStdMode,
    /// `(high - low) / 2` and `(high + low) / 2` per action dimension.
    scale: Vec<f32>,
    shift: Vec<f32>,
}

/// One pass of the policy over a batch, with what the backward pass needs.
pub struct PolicyPass {
    tape: Tape,
    raw_tanh: Vec<f32>,
    std: Vec<f32>,
    eps: Vec<f32>,
    y: Vec<f32>,
    /// `batch × act_dim`, inside the action bounds.
    pub action: Vec<f32>,
    /// `batch`: log π(a|s) with the tanh and scale corrections.
    pub log_prob: Vec<f32>,
}

impl TanhGaussian {
    /// Weights drawn as torch.nn.Linear draws them, `U(-1/√fan_in, 1/√fan_in)`, in
    /// [`NetSpec::parameters`] order.
    pub fn init(spec: &NetSpec, rng: &mut impl Rng) -> Result<Self> {
        let mut policy = Self::layers(spec, &super::init_weights(spec, "policy", rng), false)?;
        policy.encoder = spec.encoder.as_ref().map(|e| Encoder::init(e, rng)).transpose()?;
        Ok(policy)
    }

    /// The policy from tensors named as in [`NetSpec::parameters`]`("policy")`. `check_finite`
    /// refuses NaN/inf: set it for anything from a file or the network.
    pub fn from_weights(spec: &NetSpec, weights: &Weights, check_finite: bool) -> Result<Self> {
        let mut policy = Self::layers(spec, weights, check_finite)?;
        policy.encoder = spec.encoder.as_ref().map(|e| Encoder::from_weights(e, weights, check_finite)).transpose()?;
        Ok(policy)
    }

    /// The layers after the encoder, without it.
    fn layers(spec: &NetSpec, weights: &Weights, check_finite: bool) -> Result<Self> {
        spec.validate()?;
        let mut linears = super::linears(spec, "policy", weights, check_finite)?;
        let log_std = linears.pop().ok_or_else(|| super::NetError::Spec("no log_std head".into()))?;
        let mean = linears.pop().ok_or_else(|| super::NetError::Spec("no mean head".into()))?;
        let (scale, shift) =
            spec.action_low.iter().zip(&spec.action_high).map(|(l, h)| (((h - l) / 2.0) as f32, ((h + l) / 2.0) as f32)).unzip();
        Ok(Self {
            encoder: None,
            trunk: Mlp { layers: linears, relu_last: true, norms: vec![], renorms: vec![] },
            mean,
            log_std,
            mode: spec.log_std,
            scale,
            shift,
        })
    }

    /// Every tensor by its name in [`NetSpec::parameters`]`("policy")`, and the encoder's.
    pub fn weights(&self, spec: &NetSpec) -> Weights {
        let mut w = super::named(spec, "policy", self.tensors());
        if let Some(e) = &self.encoder {
            w.extend(e.weights());
        }
        w
    }

    /// Values per observation (a picture's, with an encoder).
    pub fn obs_dim(&self) -> usize {
        self.encoder.as_ref().map_or(self.trunk.input_dim(), |e| e.spec().input_len())
    }

    pub fn encoder(&self) -> Option<&Encoder> {
        self.encoder.as_ref()
    }

    pub fn encoder_mut(&mut self) -> Option<&mut Encoder> {
        self.encoder.as_mut()
    }

    /// What the layers after the encoder read: its features of `obs`, or `obs` itself.
    pub fn features(&self, obs: Vec<f32>, batch: usize) -> Vec<f32> {
        match &self.encoder {
            Some(e) => e.encode(&obs, batch),
            None => obs,
        }
    }

    pub fn act_dim(&self) -> usize {
        self.scale.len()
    }

    /// A zeroed policy of the same shape: the buffer a gradient is added into (no encoder:
    /// the policy's gradient stops before it).
    pub fn zeros_like(&self) -> Self {
        Self {
            encoder: None,
            trunk: self.trunk.zeros_like(),
            mean: self.mean.zeros_like(),
            log_std: self.log_std.zeros_like(),
            mode: self.mode,
            scale: self.scale.clone(),
            shift: self.shift.clone(),
        }
    }

    fn hidden(&self) -> usize {
        self.trunk.output_dim()
    }

    /// The policy on `obs` (`batch × obs_dim`) with standard-normal `eps` (`batch × act_dim`).
    pub fn forward(&self, obs: Vec<f32>, batch: usize, eps: Vec<f32>) -> PolicyPass {
        let features = self.features(obs, batch);
        self.forward_features(features, batch, eps)
    }

    /// The policy on features already encoded ([`TanhGaussian::features`]): training encodes a
    /// batch once for the critics and the policy.
    pub fn forward_features(&self, features: Vec<f32>, batch: usize, eps: Vec<f32>) -> PolicyPass {
        let obs = features;
        let a = self.act_dim();
        let mut tape = Tape::default();
        self.trunk.forward(obs, batch, &mut tape);
        let mean = self.mean.forward(tape.output(), batch);
        let raw = self.log_std.forward(tape.output(), batch);
        let (raw_tanh, log_std): (Vec<f32>, Vec<f32>) = match self.mode {
            LogStdMode::TanhRescale => raw
                .iter()
                .map(|r| {
                    let t = r.tanh();
                    (t, LOG_STD_MIN_TANH + 0.5 * (LOG_STD_MAX - LOG_STD_MIN_TANH) * (t + 1.0))
                })
                .unzip(),
            LogStdMode::Clamp => raw.iter().map(|&r| (r, r.clamp(LOG_STD_MIN_CLAMP, LOG_STD_MAX))).unzip(),
        };
        let std: Vec<f32> = log_std.iter().map(|l| l.exp()).collect();
        let half_log_2pi = 0.5 * (2.0 * std::f32::consts::PI).ln();
        let mut y = vec![0.0; batch * a];
        let mut action = vec![0.0; batch * a];
        let mut log_prob = vec![0.0; batch];
        for r in 0..batch {
            let mut lp = 0.0;
            for j in 0..a {
                let k = r * a + j;
                let yk = (mean[k] + std[k] * eps[k]).tanh();
                y[k] = yk;
                action[k] = yk * self.scale[j] + self.shift[j];
                // log N(x; mean, std) = -ε²/2 - log std - log √(2π); then the change of variables
                // through tanh and the scale, +1e-6 as in CleanRL/SB3.
                lp += -0.5 * eps[k] * eps[k] - log_std[k] - half_log_2pi - (self.scale[j] * (1.0 - yk * yk) + 1e-6).ln();
            }
            log_prob[r] = lp;
        }
        PolicyPass { tape, raw_tanh, std, eps, y, action, log_prob }
    }

    /// Adds into `grads` the gradient of `Σ d_action·action + d_log_prob·Σ log_prob` over the
    /// batch of `pass` (`d_action`: `batch × act_dim`).
    pub fn backward(&self, pass: &PolicyPass, d_action: &[f32], d_log_prob: f32, grads: &mut TanhGaussian) {
        let (a, h) = (self.act_dim(), self.hidden());
        let b = pass.log_prob.len();
        let mut d_mean = vec![0.0; b * a];
        let mut d_raw = vec![0.0; b * a];
        for r in 0..b {
            for j in 0..a {
                let k = r * a + j;
                let (y, s) = (pass.y[k], self.scale[j]);
                let dy = d_action[k] * s + d_log_prob * 2.0 * s * y / (s * (1.0 - y * y) + 1e-6);
                let dx = dy * (1.0 - y * y);
                d_mean[k] = dx;
                let d_log_std = dx * pass.eps[k] * pass.std[k] - d_log_prob;
                d_raw[k] = d_log_std
                    * match self.mode {
                        LogStdMode::TanhRescale => {
                            0.5 * (LOG_STD_MAX - LOG_STD_MIN_TANH) * (1.0 - pass.raw_tanh[k] * pass.raw_tanh[k])
                        }
                        LogStdMode::Clamp => {
                            let r = pass.raw_tanh[k];
                            if (LOG_STD_MIN_CLAMP..=LOG_STD_MAX).contains(&r) { 1.0 } else { 0.0 }
                        }
                    };
            }
        }
        let hid = pass.tape.output();
        self.mean.add_param_grads(hid, &d_mean, b, &mut grads.mean, false);
        self.log_std.add_param_grads(hid, &d_raw, b, &mut grads.log_std, false);
        let mut dh = vec![0.0; b * h];
        self.mean.input_grad(&d_mean, b, &mut dh, false);
        self.log_std.input_grad(&d_raw, b, &mut dh, true);
        self.trunk.backward(&pass.tape, dh, b, Some(&mut grads.trunk), false);
    }

    /// One stochastic action for each of `n` observation rows (`n × act_dim`).
    pub fn sample(&self, obs: Vec<f32>, n: usize, rng: &mut (impl Rng + ?Sized)) -> Vec<f32> {
        let eps = standard_normal(rng, n * self.act_dim());
        self.forward(obs, n, eps).action
    }

    /// `per_row` stochastic actions for each row of `obs` (`n × obs_dim`), rows repeated in
    /// place: `n·per_row × act_dim`. With one row, the candidate set of selective sampling.
    pub fn sample_repeated(&self, obs: &[f32], per_row: usize, rng: &mut (impl Rng + ?Sized)) -> Vec<f32> {
        let n = obs.len() / self.obs_dim();
        // Encoded once per row, then repeated: the candidates share their state.
        let features = self.features(obs.to_vec(), n);
        let f = features.len() / n.max(1);
        let rows: Vec<f32> =
            features.chunks_exact(f.max(1)).flat_map(|r| std::iter::repeat_n(r, per_row).flatten().copied()).collect();
        let eps = standard_normal(rng, n * per_row * self.act_dim());
        self.forward_features(rows, n * per_row, eps).action
    }

    /// The deterministic action `tanh(mean)` on the bounds for `n` rows (evaluation).
    pub fn mode(&self, obs: &[f32], n: usize) -> Vec<f32> {
        let mut tape = Tape::default();
        self.trunk.forward(self.features(obs.to_vec(), n), n, &mut tape);
        let mean = self.mean.forward(tape.output(), n);
        let a = self.act_dim();
        mean.iter().enumerate().map(|(k, m)| m.tanh() * self.scale[k % a] + self.shift[k % a]).collect()
    }

    /// `[trunk…, mean.weight, mean.bias, log_std.weight, log_std.bias]`.
    pub fn tensors(&self) -> impl Iterator<Item = &Vec<f32>> {
        self.trunk.tensors().chain(self.mean.tensors()).chain(self.log_std.tensors())
    }

    pub fn tensors_mut(&mut self) -> impl Iterator<Item = &mut Vec<f32>> {
        self.trunk.tensors_mut().chain(self.mean.tensors_mut()).chain(self.log_std.tensors_mut())
    }
}

impl PolicyPass {
    /// The hidden features the heads read (`batch × hidden`).
    pub fn features(&self) -> &[f32] {
        self.tape.output()
    }
}
