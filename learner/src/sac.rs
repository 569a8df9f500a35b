//! The SAC update (Haarnoja et al. 2018 v2, CleanRL's formulation): twin critics with Polyak
//! targets, a tanh-Gaussian policy, and an optionally auto-tuned entropy temperature.
//!
//! The networks are those of [`proto::nets`] (same parameter names, shapes and maths); the
//! update runs them through [`crate::fastnet`], whose gradients the tests check against candle.

use candle_core::{Device, Tensor};
use proto::nets::{LogStdMode, NetSpec, Policy, Weights};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::adam::{Adam, AdamConfig};
use crate::fastnet::{Mlp, Tape, View, concat_rows, matmul, zeros_like};
use crate::replay::Batch;
use crate::rng::{Rng64, standard_normal};

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SacHyper {
    pub gamma: f64,
    /// Polyak factor: `target ← (1 - tau) target + tau online`.
    pub tau: f64,
    pub policy_lr: f64,
    pub q_lr: f64,
    /// `None`: auto-tuned towards entropy `-|A|`, starting at `alpha_init`. `Some(a)`: fixed.
    pub alpha: Option<f64>,
    pub alpha_init: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum UpdateError {
    /// The update was not applied; the weights are those before it.
    #[error("{what} update rejected: {reason}")]
    Rejected { what: &'static str, reason: String },
    /// The update left a non-finite weight: the run cannot go on from these weights.
    #[error("{what} update made {name} non-finite; stopping (the last checkpoint is intact)")]
    Diverged { what: &'static str, name: String },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Net(#[from] proto::nets::NetError),
}

/// The parameters of one network group, in [`NetSpec::parameters`] order.
#[derive(Clone, Debug)]
pub(crate) struct Params {
    pub(crate) names: Vec<String>,
    pub(crate) shapes: Vec<Vec<usize>>,
    pub(crate) values: Vec<Vec<f32>>,
}

impl Params {
    fn init(spec: &NetSpec, prefixes: &[&str], rng: &mut Rng64) -> Self {
        let mut p = Params { names: Vec::new(), shapes: Vec::new(), values: Vec::new() };
        for prefix in prefixes {
            for (name, shape, fan_in) in spec.parameters(prefix) {
                // torch.nn.Linear's default: U(-1/√fan_in, 1/√fan_in) for weight and bias.
                let bound = 1.0 / (fan_in as f64).sqrt();
                let n: usize = shape.iter().product();
                p.values.push((0..n).map(|_| rng.random_range(-bound..bound) as f32).collect());
                p.names.push(name);
                p.shapes.push(shape);
            }
        }
        p
    }

    /// A copy named for the target networks (`q1.fc0.weight` → `q1_target.fc0.weight`).
    fn target_copy(&self) -> Self {
        let names = self
            .names
            .iter()
            .map(|n| n.split_once('.').map_or_else(|| n.clone(), |(net, rest)| format!("{net}_target.{rest}")))
            .collect();
        Params { names, shapes: self.shapes.clone(), values: self.values.clone() }
    }

    pub(crate) fn weights(&self, device: &Device) -> candle_core::Result<Weights> {
        let mut w = Weights::new();
        for ((name, shape), v) in self.names.iter().zip(&self.shapes).zip(&self.values) {
            w.insert(name.clone(), Tensor::from_slice(v, shape.as_slice(), device)?);
        }
        Ok(w)
    }

    pub(crate) fn sizes(&self) -> Vec<usize> {
        self.values.iter().map(Vec::len).collect()
    }
}

/// The largest gradient entry an update takes. Below it Adam's moments stay finite
/// (v ≤ G_MAX² < f32::MAX) and a step moves a weight by at most 10·lr·G_MAX/eps, so checking the
/// gradient first lets the step run in place, with nothing to copy for a rollback.
const G_MAX: f32 = 1e18;

/// One Adam step on `params` from `grads`, or nothing (and the reason) if a gradient is not
/// finite or too large.
fn apply(what: &'static str, params: &mut Params, grads: &[Vec<f32>], opt: &mut Adam) -> Result<(), UpdateError> {
    // Folds rather than `any`: branch-free, so the scan vectorizes (it reads every gradient).
    let bounded = |g: &Vec<f32>| g.iter().fold(true, |ok, x| ok & (x.abs() <= G_MAX));
    if let Some(i) = grads.iter().position(|g| !bounded(g)) {
        return Err(UpdateError::Rejected {
            what,
            reason: format!("gradient of {} is not finite or above {G_MAX:e}", params.names[i]),
        });
    }
    opt.begin_step();
    let finite = opt.update_all(&mut params.values, grads);
    // Unreachable with sane learning rates (see G_MAX); if it happens the weights are gone, so
    // the run stops here and keeps its last checkpoint rather than training on garbage.
    if let Some(i) = finite.iter().position(|ok| !ok) {
        return Err(UpdateError::Diverged { what, name: params.names[i].clone() });
    }
    Ok(())
}

#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct CriticStats {
    pub q_loss: f32,
    pub q_mean: f32,
}

#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct ActorStats {
    pub policy_loss: f32,
    pub entropy: f32,
    pub alpha: f64,
}

const LOG_STD_MAX: f32 = 2.0;
const LOG_STD_MIN_TANH: f32 = -5.0;
const LOG_STD_MIN_CLAMP: f32 = -20.0;

/// One pass of the policy over a batch, with what the backward pass needs.
pub(crate) struct PolicyPass {
    tape: Tape,
    raw_tanh: Vec<f32>,
    log_std: Vec<f32>,
    std: Vec<f32>,
    eps: Vec<f32>,
    y: Vec<f32>,
    pub(crate) action: Vec<f32>,
    pub(crate) log_prob: Vec<f32>,
}

pub struct Sac {
    pub(crate) spec: NetSpec,
    pub(crate) hyper: SacHyper,
    pub(crate) policy_params: Params,
    pub(crate) q_params: Params,
    pub(crate) target_params: Params,
    trunk: Mlp,
    q: Mlp,
    scale: Vec<f32>,
    bias: Vec<f32>,
    pub(crate) policy_opt: Adam,
    pub(crate) q_opt: Adam,
    pub(crate) log_alpha: f64,
    pub(crate) alpha_opt: Adam,
    target_entropy: f64,
}

impl Sac {
    pub fn new(spec: NetSpec, hyper: SacHyper, rng: &mut Rng64) -> Self {
        let policy_params = Params::init(&spec, &["policy"], rng);
        let q_params = Params::init(&spec, &["q1", "q2"], rng);
        let target_params = q_params.target_copy();
        let mut trunk_dims = vec![spec.obs_dim];
        trunk_dims.extend(&spec.hidden);
        let mut q_dims = vec![spec.obs_dim + spec.act_dim];
        q_dims.extend(&spec.hidden);
        q_dims.push(1);
        let scale = spec.action_low.iter().zip(&spec.action_high).map(|(l, h)| ((h - l) / 2.0) as f32).collect();
        let bias = spec.action_low.iter().zip(&spec.action_high).map(|(l, h)| ((h + l) / 2.0) as f32).collect();
        Self {
            policy_opt: Adam::new(AdamConfig::with_lr(hyper.policy_lr), &policy_params.sizes()),
            q_opt: Adam::new(AdamConfig::with_lr(hyper.q_lr), &q_params.sizes()),
            alpha_opt: Adam::new(AdamConfig::with_lr(hyper.q_lr), &[1]),
            log_alpha: hyper.alpha.unwrap_or(hyper.alpha_init).ln(),
            target_entropy: -(spec.act_dim as f64),
            trunk: Mlp { dims: trunk_dims, relu_last: true },
            q: Mlp { dims: q_dims, relu_last: false },
            scale,
            bias,
            spec,
            hyper,
            policy_params,
            q_params,
            target_params,
        }
    }

    pub fn spec(&self) -> &NetSpec {
        &self.spec
    }

    pub fn alpha(&self) -> f64 {
        self.log_alpha.exp()
    }

    /// The policy as `proto::nets::Policy` (what actors and evaluation run).
    pub fn policy(&self) -> Result<Policy, UpdateError> {
        Ok(Policy::load(&self.spec, &self.policy_params.weights(&Device::Cpu)?, false)?)
    }

    /// Every network's weights by name (policy, critics, targets).
    pub fn all_weights(&self) -> candle_core::Result<Weights> {
        let mut w = self.policy_params.weights(&Device::Cpu)?;
        w.extend(self.q_params.weights(&Device::Cpu)?);
        w.extend(self.target_params.weights(&Device::Cpu)?);
        Ok(w)
    }

    fn q_len(&self) -> usize {
        2 * self.q.layers()
    }

    /// The policy on `obs` (`batch × obs_dim`) with standard-normal `eps` (`batch × act_dim`).
    pub(crate) fn policy_forward(&self, obs: Vec<f32>, batch: usize, eps: Vec<f32>) -> PolicyPass {
        let (a, h) = (self.spec.act_dim, *self.trunk.dims.last().unwrap_or(&self.spec.obs_dim));
        let p = &self.policy_params.values;
        let nt = 2 * self.trunk.layers();
        let mut tape = Tape::default();
        self.trunk.forward(&p[..nt], obs, batch, &mut tape);
        let head = |w: &Vec<f32>, b: &Vec<f32>| {
            let mut out = Vec::with_capacity(batch * a);
            for _ in 0..batch {
                out.extend_from_slice(b);
            }
            matmul(&mut out, View::rows(tape.output(), batch, h), View::transposed(w, a, h), true);
            out
        };
        let mean = head(&p[nt], &p[nt + 1]);
        let raw = head(&p[nt + 2], &p[nt + 3]);
        let (raw_tanh, log_std): (Vec<f32>, Vec<f32>) = match self.spec.log_std {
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
                action[k] = yk * self.scale[j] + self.bias[j];
                lp += -0.5 * eps[k] * eps[k] - log_std[k] - half_log_2pi - (self.scale[j] * (1.0 - yk * yk) + 1e-6).ln();
            }
            log_prob[r] = lp;
        }
        PolicyPass { tape, raw_tanh, log_std, std, eps, y, action, log_prob }
    }

    fn q_forward(&self, params: &[Vec<f32>], obs: &[f32], action: &[f32], batch: usize) -> Tape {
        let input = concat_rows(obs, self.spec.obs_dim, action, self.spec.act_dim, batch);
        let mut tape = Tape::default();
        self.q.forward(params, input, batch, &mut tape);
        tape
    }

    /// One critic step on `batch`: regress both Q networks onto the soft Bellman target.
    pub fn update_critic(&mut self, batch: &Batch, rng: &mut Rng64) -> Result<CriticStats, UpdateError> {
        crate::fastnet::on_pool(|| self.critic_step(batch, rng))
    }

    fn critic_step(&mut self, batch: &Batch, rng: &mut Rng64) -> Result<CriticStats, UpdateError> {
        let b = batch.len;
        let eps = standard_normal(rng, b * self.spec.act_dim);
        let next = self.policy_forward(batch.next_obs.clone(), b, eps);
        let n = self.q_len();
        let t = &self.target_params.values;
        // The two critics are independent: each runs on its own core (fastnet::join), which on
        // small layers beats splitting every matmul across threads.
        let (q1t, q2t) = crate::fastnet::join(
            || self.q_forward(&t[..n], &batch.next_obs, &next.action, b),
            || self.q_forward(&t[n..], &batch.next_obs, &next.action, b),
        );
        let (alpha, gamma) = (self.alpha() as f32, self.hyper.gamma as f32);
        let target: Vec<f32> = (0..b)
            .map(|i| {
                let soft_v = q1t.output()[i].min(q2t.output()[i]) - alpha * next.log_prob[i];
                batch.reward[i] + (1.0 - batch.done[i]) * gamma * soft_v
            })
            .collect();
        let q = &self.q_params.values;
        let mut grads = zeros_like(q);
        let (g1, g2) = grads.split_at_mut(n);
        // Squared error of one critic against the target; adds its weight gradients into `g`.
        let regress = |params: &[Vec<f32>], g: &mut [Vec<f32>]| -> (f64, f64) {
            let tape = self.q_forward(params, &batch.obs, &batch.action, b);
            let (mut loss, mut q_sum) = (0.0f64, 0.0f64);
            let d: Vec<f32> = (0..b)
                .map(|i| {
                    let e = tape.output()[i] - target[i];
                    loss += (e as f64).powi(2);
                    q_sum += tape.output()[i] as f64;
                    2.0 * e / b as f32
                })
                .collect();
            self.q.backward(params, &tape, d, b, Some(g), false);
            (loss, q_sum)
        };
        let ((l1, q_sum), (l2, _)) = crate::fastnet::join(|| regress(&q[..n], g1), || regress(&q[n..], g2));
        let q_loss = ((l1 + l2) / b as f64) as f32;
        if !q_loss.is_finite() {
            return Err(UpdateError::Rejected { what: "critic", reason: format!("loss is {q_loss}") });
        }
        apply("critic", &mut self.q_params, &grads, &mut self.q_opt)?;
        Ok(CriticStats { q_loss, q_mean: (q_sum / b as f64) as f32 })
    }

    /// One policy step (and, when auto-tuned, one temperature step) on `batch`.
    pub fn update_actor(&mut self, batch: &Batch, rng: &mut Rng64) -> Result<ActorStats, UpdateError> {
        crate::fastnet::on_pool(|| self.actor_step(batch, rng))
    }

    fn actor_step(&mut self, batch: &Batch, rng: &mut Rng64) -> Result<ActorStats, UpdateError> {
        let (b, a, o) = (batch.len, self.spec.act_dim, self.spec.obs_dim);
        let eps = standard_normal(rng, b * a);
        let pi = self.policy_forward(batch.obs.clone(), b, eps);
        let n = self.q_len();
        let q = &self.q_params.values;
        let (tape1, tape2) = crate::fastnet::join(
            || self.q_forward(&q[..n], &batch.obs, &pi.action, b),
            || self.q_forward(&q[n..], &batch.obs, &pi.action, b),
        );
        let alpha = self.alpha() as f32;
        let (mut loss, mut log_pi_sum) = (0.0f64, 0.0f64);
        let mut d1 = vec![0.0; b];
        let mut d2 = vec![0.0; b];
        for i in 0..b {
            let (v1, v2) = (tape1.output()[i], tape2.output()[i]);
            loss += (alpha * pi.log_prob[i] - v1.min(v2)) as f64;
            log_pi_sum += pi.log_prob[i] as f64;
            // d/dq of -mean(min(q1, q2)): the smaller one takes the gradient (ties: q1).
            if v1 <= v2 { d1[i] = -1.0 / b as f32 } else { d2[i] = -1.0 / b as f32 }
        }
        let policy_loss = (loss / b as f64) as f32;
        if !policy_loss.is_finite() {
            return Err(UpdateError::Rejected { what: "policy", reason: format!("loss is {policy_loss}") });
        }
        // Only the action gradient is wanted from the critics; their weight gradients are skipped.
        let (dx1, dx2) = crate::fastnet::join(
            || self.q.backward(&q[..n], &tape1, d1, b, None, true).unwrap_or_default(),
            || self.q.backward(&q[n..], &tape2, d2, b, None, true).unwrap_or_default(),
        );
        let dlogp = alpha / b as f32;
        let mut d_mean = vec![0.0; b * a];
        let mut d_raw = vec![0.0; b * a];
        for r in 0..b {
            for j in 0..a {
                let k = r * a + j;
                let col = r * (o + a) + o + j;
                let da = dx1[col] + dx2[col];
                let (y, s) = (pi.y[k], self.scale[j]);
                let dy = da * s + dlogp * 2.0 * s * y / (s * (1.0 - y * y) + 1e-6);
                let dx = dy * (1.0 - y * y);
                d_mean[k] = dx;
                let d_log_std = dx * pi.eps[k] * pi.std[k] - dlogp;
                d_raw[k] = d_log_std
                    * match self.spec.log_std {
                        LogStdMode::TanhRescale => {
                            0.5 * (LOG_STD_MAX - LOG_STD_MIN_TANH) * (1.0 - pi.raw_tanh[k] * pi.raw_tanh[k])
                        }
                        LogStdMode::Clamp => {
                            let r = pi.raw_tanh[k];
                            if (LOG_STD_MIN_CLAMP..=LOG_STD_MAX).contains(&r) { 1.0 } else { 0.0 }
                        }
                    };
                debug_assert!(pi.log_std[k].is_finite());
            }
        }
        let p = &self.policy_params.values;
        let nt = 2 * self.trunk.layers();
        let h = *self.trunk.dims.last().unwrap_or(&o);
        let hid = pi.tape.output();
        let mut grads = zeros_like(p);
        for (head, d) in [(nt, &d_mean), (nt + 2, &d_raw)] {
            matmul(&mut grads[head], View::transposed(d, b, a), View::rows(hid, b, h), false);
            for row in d.chunks_exact(a) {
                for (acc, v) in grads[head + 1].iter_mut().zip(row) {
                    *acc += v;
                }
            }
        }
        let mut dh = vec![0.0; b * h];
        matmul(&mut dh, View::rows(&d_mean, b, a), View::rows(&p[nt], a, h), false);
        matmul(&mut dh, View::rows(&d_raw, b, a), View::rows(&p[nt + 2], a, h), true);
        self.trunk.backward(&p[..nt], &pi.tape, dh, b, Some(&mut grads[..nt]), false);
        apply("policy", &mut self.policy_params, &grads, &mut self.policy_opt)?;
        let mean_log_pi = log_pi_sum / b as f64;
        if self.hyper.alpha.is_none() {
            // CleanRL's loss -exp(log α)·(log π + H̄), with log π from this step's sample (as SB3
            // does) rather than a fresh forward pass: the same estimator, one pass cheaper.
            let grad = -(alpha as f64) * (mean_log_pi + self.target_entropy);
            if grad.is_finite() {
                let mut v = [self.log_alpha as f32];
                self.alpha_opt.begin_step();
                self.alpha_opt.update(0, &mut v, &[grad as f32]);
                self.log_alpha = v[0] as f64;
            }
        }
        Ok(ActorStats { policy_loss, entropy: -mean_log_pi as f32, alpha: self.alpha() })
    }

    /// `target ← (1 - tau) target + tau online` for both critics.
    pub fn update_targets(&mut self) {
        let tau = self.hyper.tau as f32;
        for (t, o) in self.target_params.values.iter_mut().zip(&self.q_params.values) {
            for (t, o) in t.iter_mut().zip(o) {
                *t = (1.0 - tau) * *t + tau * o;
            }
        }
    }

    /// `m` stochastic actions for one observation (`m × act_dim`): the candidate set.
    pub fn sample_candidates(&self, obs: &[f32], m: usize, rng: &mut Rng64) -> Vec<f32> {
        let rows: Vec<f32> = (0..m).flat_map(|_| obs.iter().copied()).collect();
        self.sample_actions(rows, m, rng)
    }

    /// One stochastic action for each of `n` observation rows (`n × act_dim`).
    pub fn sample_actions(&self, obs: Vec<f32>, n: usize, rng: &mut Rng64) -> Vec<f32> {
        let eps = standard_normal(rng, n * self.spec.act_dim);
        self.policy_forward(obs, n, eps).action
    }

    /// min(Q1, Q2) of `n` observation/action rows, from the online critics or the targets.
    pub fn q_min(&self, obs: &[f32], action: &[f32], n: usize, target: bool) -> Vec<f32> {
        let params = if target { &self.target_params.values } else { &self.q_params.values };
        let k = self.q_len();
        let q1 = self.q_forward(&params[..k], obs, action, n);
        let q2 = self.q_forward(&params[k..], obs, action, n);
        q1.output().iter().zip(q2.output()).map(|(a, b)| a.min(*b)).collect()
    }

    /// A stochastic action for one observation (exploration).
    pub fn sample_action(&self, obs: &[f32], rng: &mut Rng64) -> Vec<f32> {
        let eps = standard_normal(rng, self.spec.act_dim);
        self.policy_forward(obs.to_vec(), 1, eps).action
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::stream;
    use candle_core::Var;
    use proto::nets::QNet;

    fn small(mode: LogStdMode) -> Sac {
        let spec = NetSpec {
            obs_dim: 3,
            act_dim: 2,
            hidden: vec![16, 16],
            log_std: mode,
            action_low: vec![-1.0, -2.0],
            action_high: vec![1.0, 2.0],
        };
        let hyper = SacHyper { gamma: 0.99, tau: 0.005, policy_lr: 3e-4, q_lr: 1e-3, alpha: None, alpha_init: 0.5 };
        Sac::new(spec, hyper, &mut stream(3, 0))
    }

    fn batch(rng: &mut Rng64, b: usize) -> Batch {
        Batch {
            len: b,
            obs: standard_normal(rng, b * 3),
            action: standard_normal(rng, b * 2).iter().map(|v| v.tanh()).collect(),
            reward: standard_normal(rng, b),
            next_obs: standard_normal(rng, b * 3),
            done: (0..b).map(|i| if i % 5 == 0 { 1.0 } else { 0.0 }).collect(),
        }
    }

    /// Gradients of candle's autograd on `proto::nets` for the same losses, to hold the hand-written
    /// backward passes to.
    fn candle_grads(sac: &Sac, bt: &Batch, eps_next: &[f32], eps: &[f32]) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
        let dev = Device::Cpu;
        let b = bt.len;
        let t = |v: &[f32], c: usize| Tensor::from_slice(v, (b, c), &dev).unwrap();
        let vars = |p: &Params| -> (Vec<Var>, Weights) {
            let vs: Vec<Var> = p
                .values
                .iter()
                .zip(&p.shapes)
                .map(|(v, s)| Var::from_tensor(&Tensor::from_slice(v, s.as_slice(), &dev).unwrap()).unwrap())
                .collect();
            let w = p.names.iter().cloned().zip(vs.iter().map(|v| v.as_tensor().clone())).collect();
            (vs, w)
        };
        let spec = &sac.spec;
        let (pv, pw) = vars(&sac.policy_params);
        let (qv, qw) = vars(&sac.q_params);
        let tw = sac.target_params.weights(&dev).unwrap();
        let policy = Policy::load(spec, &pw, false).unwrap();
        let (q1, q2) = (QNet::load(spec, "q1", &qw, false).unwrap(), QNet::load(spec, "q2", &qw, false).unwrap());
        let (q1t, q2t) = (QNet::load(spec, "q1_target", &tw, false).unwrap(), QNet::load(spec, "q2_target", &tw, false).unwrap());
        let (obs, next_obs) = (t(&bt.obs, 3), t(&bt.next_obs, 3));
        let alpha = sac.alpha();
        // critic
        let next = policy.sample(&next_obs, &t(eps_next, 2)).unwrap();
        let soft =
            (q1t.forward(&next_obs, &next.action).unwrap().minimum(&q2t.forward(&next_obs, &next.action).unwrap()).unwrap()
                - (next.log_prob * alpha).unwrap())
            .unwrap();
        let nd = (1.0 - t(&bt.done, 1)).unwrap();
        let target = (t(&bt.reward, 1) + (nd * soft).unwrap().affine(sac.hyper.gamma, 0.0).unwrap()).unwrap().detach();
        let act = t(&bt.action, 2);
        let l1 = q1.forward(&obs, &act).unwrap().sub(&target).unwrap().sqr().unwrap().mean_all().unwrap();
        let l2 = q2.forward(&obs, &act).unwrap().sub(&target).unwrap().sqr().unwrap().mean_all().unwrap();
        let g = (l1 + l2).unwrap().backward().unwrap();
        let qg = qv.iter().map(|v| g.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap()).collect();
        // actor
        let pi = policy.sample(&obs, &t(eps, 2)).unwrap();
        let minq = q1.forward(&obs, &pi.action).unwrap().minimum(&q2.forward(&obs, &pi.action).unwrap()).unwrap();
        let loss = ((pi.log_prob * alpha).unwrap() - minq).unwrap().mean_all().unwrap();
        let g = loss.backward().unwrap();
        let pg = pv.iter().map(|v| g.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap()).collect();
        (qg, pg)
    }

    fn close(a: &[Vec<f32>], b: &[Vec<f32>], what: &str) {
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            let scale = y.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
            for (k, (u, v)) in x.iter().zip(y).enumerate() {
                assert!((u - v).abs() <= 1e-3 * scale, "{what} tensor {i}[{k}]: {u} vs candle {v}");
            }
        }
    }

    #[test]
    fn gradients_match_candle_autograd() {
        for mode in [LogStdMode::TanhRescale, LogStdMode::Clamp] {
            let mut sac = small(mode);
            let mut rng = stream(9, 9);
            let bt = batch(&mut rng, 32);
            // Same noise for both implementations: replay the RNG stream.
            let mut r1 = stream(5, 5);
            let eps_next = standard_normal(&mut r1.clone(), 32 * 2);
            let (want_q, want_p) = {
                let mut r = r1.clone();
                let e1 = standard_normal(&mut r, 64);
                let e2 = standard_normal(&mut r, 64);
                assert_eq!(e1, eps_next);
                candle_grads(&sac, &bt, &e1, &e2)
            };
            let before_q = sac.q_params.values.clone();
            let before_p = sac.policy_params.values.clone();
            // With beta1 = 0 Adam's first moment is the gradient itself: read it from there.
            let recording = AdamConfig { lr: 1e-6, beta1: 0.0, beta2: 0.0, eps: 1e-30 };
            sac.q_opt = Adam::new(recording.clone(), &sac.q_params.sizes());
            sac.policy_opt = Adam::new(recording, &sac.policy_params.sizes());
            sac.update_critic(&bt, &mut r1).unwrap();
            // The actor step must see the critic as candle did: restore it.
            sac.q_params.values = before_q;
            sac.update_actor(&bt, &mut r1).unwrap();
            close(&sac.q_opt.m, &want_q, "critic");
            close(&sac.policy_opt.m, &want_p, "policy");
            assert_ne!(sac.policy_params.values, before_p);
        }
    }

    #[test]
    fn sampled_and_greedy_actions_match_proto_policy() {
        let sac = small(LogStdMode::TanhRescale);
        let policy = sac.policy().unwrap();
        let obs = [0.3f32, -0.1, 0.7];
        let mut r = stream(1, 2);
        let ours = sac.sample_action(&obs, &mut r);
        let eps = standard_normal(&mut stream(1, 2), 2);
        let x = Tensor::from_slice(&obs, (1, 3), &Device::Cpu).unwrap();
        let theirs = policy.sample(&x, &Tensor::from_slice(&eps, (1, 2), &Device::Cpu).unwrap()).unwrap();
        let theirs = theirs.action.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (a, b) in ours.iter().zip(&theirs) {
            assert!((a - b).abs() < 1e-5, "{ours:?} vs {theirs:?}");
        }
    }

    #[test]
    fn non_finite_batches_are_rejected_and_weights_kept() {
        let mut sac = small(LogStdMode::TanhRescale);
        let mut rng = stream(2, 2);
        let mut bt = batch(&mut rng, 8);
        bt.reward[3] = f32::NAN;
        let before = sac.q_params.values.clone();
        let err = sac.update_critic(&bt, &mut rng).unwrap_err();
        assert!(matches!(err, UpdateError::Rejected { what: "critic", .. }), "{err}");
        assert_eq!(sac.q_params.values, before);
        assert_eq!(sac.q_opt.step, 0);
        bt.reward[3] = 0.0;
        bt.obs[0] = f32::INFINITY;
        let before = sac.policy_params.values.clone();
        assert!(sac.update_actor(&bt, &mut rng).is_err());
        assert_eq!(sac.policy_params.values, before);
    }
}
