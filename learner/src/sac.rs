//! The SAC update (Haarnoja et al. 2018 v2, CleanRL's formulation): twin critics with Polyak
//! targets, a tanh-Gaussian policy, and an optionally auto-tuned entropy temperature.
//!
//! The networks and their backward passes are [`proto::nets`]' (the ones actors run); this
//! module is the losses, the optimisers and the order of the steps.

use std::borrow::Cow;

use proto::nets::{
    Critics, Encoder, EncoderPass, NetError, NetSpec, QRole, TanhGaussian, Weights, kernel, pixels_to_input, standard_normal,
};
use serde::{Deserialize, Serialize};

use crate::adam::{Adam, AdamConfig};
use crate::replay::Batch;
use crate::rng::Rng64;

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
    /// Picture observations: the encoder target's Polyak factor (SAC-AE, DrQ: 0.05) and the
    /// random shift of every training image, in pixels (DrQ: 4; 0 = none).
    #[serde(default = "default_encoder_tau")]
    pub encoder_tau: f64,
    #[serde(default)]
    pub shift: usize,
    /// Batch-renormalised critics (CrossQ, which the spec says): critic updates of plain batch
    /// normalisation before r and d correct it.
    #[serde(default = "default_renorm_warmup")]
    pub renorm_warmup: u64,
    /// Adam's β1 of every optimiser.
    #[serde(default = "default_beta1")]
    pub adam_beta1: f64,
}

fn default_renorm_warmup() -> u64 {
    100_000
}

fn default_encoder_tau() -> f64 {
    0.05
}

fn default_beta1() -> f64 {
    0.9
}

/// Batch renormalisation's bounds on r and d once warmed up, and the running statistics'
/// momentum: CrossQ's (sbx, sb3-contrib).
const RENORM_R_MAX: f32 = 3.0;
const RENORM_D_MAX: f32 = 5.0;
const RENORM_MOMENTUM: f32 = 0.01;

#[derive(Debug, thiserror::Error)]
pub enum UpdateError {
    /// The update was not applied; the weights are those before it.
    #[error("{what} update rejected: {reason}")]
    Rejected { what: &'static str, reason: String },
    /// The update left a non-finite weight: the run cannot go on from these weights.
    #[error("{what} update made {name} non-finite; stopping (the last checkpoint is intact)")]
    Diverged { what: &'static str, name: String },
    #[error(transparent)]
    Net(#[from] NetError),
}

/// The largest gradient entry an update takes. Below it Adam's moments stay finite
/// (v ≤ G_MAX² < f32::MAX) and a step moves a weight by at most 10·lr·G_MAX/eps, so checking the
/// gradient first lets the step run in place, with nothing to copy for a rollback.
const G_MAX: f32 = 1e18;

/// One Adam step on `params` from `grads` (`names` in the same order, for the errors), or
/// nothing (and the reason) if a gradient is not finite or too large.
fn apply<'a>(
    what: &'static str,
    names: &[String],
    params: impl Iterator<Item = &'a mut Vec<f32>>,
    grads: impl Iterator<Item = &'a Vec<f32>>,
    opt: &mut Adam,
) -> Result<(), UpdateError> {
    let grads: Vec<&Vec<f32>> = grads.collect();
    // Folds rather than `any`: branch-free, so the scan vectorizes (it reads every gradient).
    let bounded = |g: &Vec<f32>| g.iter().fold(true, |ok, x| ok & (x.abs() <= G_MAX));
    if let Some(i) = grads.iter().position(|g| !bounded(g)) {
        return Err(UpdateError::Rejected { what, reason: format!("gradient of {} is not finite or above {G_MAX:e}", names[i]) });
    }
    opt.begin_step();
    let finite = opt.update_all(params.collect(), grads);
    // Unreachable with sane learning rates (see G_MAX); if it happens the weights are gone, so
    // the run stops here and keeps its last checkpoint rather than training on garbage.
    if let Some(i) = finite.iter().position(|ok| !ok) {
        return Err(UpdateError::Diverged { what, name: names[i].clone() });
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

/// What a checkpoint keeps of a [`Sac`] besides its tensors.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SacScalars {
    pub log_alpha: f64,
    /// Adam steps taken by the policy, critic and temperature optimisers.
    pub adam_steps: [u64; 3],
    /// And by the encoder's (picture observations).
    #[serde(default)]
    pub encoder_adam_steps: u64,
    /// CrossQ: training passes of the batch-renormalised critics so far (the warm-up's clock).
    #[serde(default)]
    pub renorm_steps: u64,
}

/// A critic step's inputs: the observations' features, the next observations' for the policy
/// and for the target critics, and the encoder pass to train through (pictures only).
type CriticInputs<'a> = (Cow<'a, [f32]>, Cow<'a, [f32]>, Cow<'a, [f32]>, Option<EncoderPass>);

/// What picture observations add: the critics' encoder lives in the policy (which reads it
/// detached); its target copy and optimiser live here.
struct Pixels {
    target: Encoder,
    opt: Adam,
    names: Vec<String>,
    /// The last critic step's features of its batch's pictures (taken before that step moved
    /// the encoder), which the policy steps on the same batch read detached instead of
    /// encoding the batch again: DrQ-v2's schedule, one encoder pass in five saved.
    last: Option<LastFeatures>,
}

/// Features of one batch's augmented pictures, with what tells that batch from any other.
struct LastFeatures {
    /// The bits of the batch's actions, rewards, ends and first observation.
    key: Vec<u32>,
    features: Vec<f32>,
}

fn batch_key(batch: &Batch, obs_dim: usize) -> Vec<u32> {
    let first = &batch.obs[..obs_dim.min(batch.obs.len())];
    [&batch.action[..], &batch.reward, &batch.done, first].into_iter().flatten().map(|v| v.to_bits()).collect()
}

/// The two target critics a Bellman target takes the minimum of: the twin, or a pair drawn
/// afresh for each update from an ensemble (REDQ's in-target minimisation; no draw for the
/// twin, so its runs replay as before).
fn target_pair(count: usize, rng: &mut Rng64) -> [usize; 2] {
    use rand::Rng as _;
    if count <= 2 {
        return [0, 1];
    }
    let i = rng.random_range(0..count);
    let j = (i + 1 + rng.random_range(0..count - 1)) % count;
    [i, j]
}

pub struct Sac {
    spec: NetSpec,
    hyper: SacHyper,
    policy: TanhGaussian,
    pixels: Option<Pixels>,
    q: Critics,
    /// The Polyak-averaged targets; CrossQ has none.
    q_target: Option<Critics>,
    /// CrossQ: training passes so far ([`SacScalars::renorm_steps`]).
    renorm_steps: u64,
    /// Tensor names in the order of `tensors()`, for errors and the optimiser state.
    policy_names: Vec<String>,
    q_names: Vec<String>,
    policy_opt: Adam,
    q_opt: Adam,
    log_alpha: f64,
    alpha_opt: Adam,
    target_entropy: f64,
}

fn names(spec: &NetSpec, prefixes: &[String]) -> Vec<String> {
    prefixes.iter().flat_map(|p| spec.parameters(p)).map(|(n, _, _)| n).collect()
}

fn sizes<'a>(tensors: impl Iterator<Item = &'a Vec<f32>>) -> Vec<usize> {
    tensors.map(Vec::len).collect()
}

impl Sac {
    pub fn new(spec: NetSpec, hyper: SacHyper, rng: &mut Rng64) -> Result<Self, UpdateError> {
        if spec.critic.renorm && spec.encoder.is_some() {
            return Err(NetError::Spec("crossq is built for vector observations only, not pictures".into()).into());
        }
        let policy = TanhGaussian::init(&spec, rng)?;
        let q = Critics::init(&spec, rng)?;
        let adam = |lr: f64| AdamConfig { beta1: hyper.adam_beta1, ..AdamConfig::with_lr(lr) };
        let pixels = match (policy.encoder(), &spec.encoder) {
            (Some(e), Some(es)) => Some(Pixels {
                target: e.clone(),
                opt: Adam::new(adam(hyper.q_lr), &sizes(e.tensors())),
                names: es.parameters().into_iter().map(|(n, _, _)| n).collect(),
                last: None,
            }),
            _ => None,
        };
        Ok(Self {
            pixels,
            policy_opt: Adam::new(adam(hyper.policy_lr), &sizes(policy.tensors())),
            q_opt: Adam::new(adam(hyper.q_lr), &sizes(q.tensors())),
            alpha_opt: Adam::new(adam(hyper.q_lr), &[1]),
            log_alpha: hyper.alpha.unwrap_or(hyper.alpha_init).ln(),
            target_entropy: -(spec.act_dim as f64),
            policy_names: names(&spec, &["policy".into()]),
            q_names: names(&spec, &QRole::Online.prefixes(spec.critic.count)),
            // Batch-renormalised critics are CrossQ's, which has no targets.
            q_target: (!spec.critic.renorm).then(|| q.clone()),
            renorm_steps: 0,
            policy,
            q,
            spec,
            hyper,
        })
    }

    pub fn spec(&self) -> &NetSpec {
        &self.spec
    }

    pub fn alpha(&self) -> f64 {
        self.log_alpha.exp()
    }

    /// The policy (what actors, evaluation and recording run).
    pub fn policy(&self) -> &TanhGaussian {
        &self.policy
    }

    /// The online critics.
    pub fn critics(&self) -> &Critics {
        &self.q
    }

    /// Every network's weights by name (policy, critics, targets).
    pub fn weights(&self) -> Weights {
        let mut w = self.policy.weights(&self.spec);
        w.extend(self.q.weights(&self.spec, QRole::Online));
        if let Some(t) = &self.q_target {
            w.extend(t.weights(&self.spec, QRole::Target));
        }
        if let Some(px) = &self.pixels {
            w.extend(px.target.weights_named(proto::nets::conv::TARGET));
        }
        w
    }

    /// The optimisers' moments, `{policy,q,alpha}_opt.{m,v}.<param>`, and the scalars.
    pub fn optimizer_state(&self) -> (Weights, SacScalars) {
        let mut out = Weights::new();
        let moments = |prefix: &str, opt: &Adam, names: &[String], shapes: &Weights, out: &mut Weights| {
            for (i, name) in names.iter().enumerate() {
                let shape = shapes[name].shape.clone();
                for (kind, data) in [("m", &opt.m[i]), ("v", &opt.v[i])] {
                    out.insert(
                        format!("{prefix}.{kind}.{name}"),
                        proto::nets::Array { shape: shape.clone(), data: data.clone() },
                    );
                }
            }
        };
        let shapes = self.weights();
        moments("policy_opt", &self.policy_opt, &self.policy_names, &shapes, &mut out);
        moments("q_opt", &self.q_opt, &self.q_names, &shapes, &mut out);
        if let Some(px) = &self.pixels {
            moments("encoder_opt", &px.opt, &px.names, &shapes, &mut out);
        }
        for (kind, data) in [("m", &self.alpha_opt.m[0]), ("v", &self.alpha_opt.v[0])] {
            out.insert(format!("alpha_opt.{kind}.log_alpha"), proto::nets::Array { shape: vec![1], data: data.clone() });
        }
        (out, self.scalars())
    }

    pub fn scalars(&self) -> SacScalars {
        SacScalars {
            log_alpha: self.log_alpha,
            adam_steps: [self.policy_opt.step, self.q_opt.step, self.alpha_opt.step],
            encoder_adam_steps: self.pixels.as_ref().map_or(0, |p| p.opt.step),
            renorm_steps: self.renorm_steps,
        }
    }

    /// Puts back what [`Sac::weights`] and [`Sac::optimizer_state`] returned; every tensor
    /// must be there, with its shape, and finite.
    pub fn restore(&mut self, weights: &Weights, optimizer: &Weights, scalars: SacScalars) -> Result<(), NetError> {
        let policy = TanhGaussian::from_weights(&self.spec, weights, true)?;
        let q = Critics::from_weights(&self.spec, weights, QRole::Online, true)?;
        let q_target = match self.q_target {
            Some(_) => Some(Critics::from_weights(&self.spec, weights, QRole::Target, true)?),
            None => None,
        };
        let encoder_target = match &self.spec.encoder {
            Some(e) => Some(Encoder::from_weights_named(e, weights, proto::nets::conv::TARGET, true)?),
            None => None,
        };
        let moments = |prefix: &str, names: &[String], opt: &mut Adam| -> Result<(), NetError> {
            for (i, name) in names.iter().enumerate() {
                let shape = &weights[name].shape;
                opt.m[i] = proto::nets::io::take(optimizer, &format!("{prefix}.m.{name}"), shape, true)?.data.clone();
                opt.v[i] = proto::nets::io::take(optimizer, &format!("{prefix}.v.{name}"), shape, true)?.data.clone();
            }
            Ok(())
        };
        moments("policy_opt", &self.policy_names, &mut self.policy_opt)?;
        moments("q_opt", &self.q_names, &mut self.q_opt)?;
        if let (Some(px), Some(target)) = (self.pixels.as_mut(), encoder_target) {
            moments("encoder_opt", &px.names, &mut px.opt)?;
            px.opt.step = scalars.encoder_adam_steps;
            px.target = target;
            px.last = None;
        }
        self.alpha_opt.m[0] = proto::nets::io::take(optimizer, "alpha_opt.m.log_alpha", &[1], true)?.data.clone();
        self.alpha_opt.v[0] = proto::nets::io::take(optimizer, "alpha_opt.v.log_alpha", &[1], true)?.data.clone();
        [self.policy_opt.step, self.q_opt.step, self.alpha_opt.step] = scalars.adam_steps;
        self.log_alpha = scalars.log_alpha;
        self.renorm_steps = scalars.renorm_steps;
        (self.policy, self.q, self.q_target) = (policy, q, q_target);
        Ok(())
    }

    /// One critic step on `batch`: regress both Q networks onto the soft Bellman target.
    pub fn update_critic(&mut self, batch: &Batch, rng: &mut Rng64) -> Result<CriticStats, UpdateError> {
        kernel::on_pool(|| self.critic_step(batch, None, rng))
    }

    /// A critic step whose target also bootstraps from `proposals` (one action per next state,
    /// `len × act_dim`), where the target critics value them above the policy's sample: IBRL's
    /// bootstrap proposal (Hu et al. 2023), `max(Q'(s', a'), Q'(s', a_bc)) − α log π(a'|s')`
    /// with SAC's entropy term kept from the policy's own sample.
    pub fn update_critic_bootstrapped(
        &mut self,
        batch: &Batch,
        proposals: &[f32],
        rng: &mut Rng64,
    ) -> Result<CriticStats, UpdateError> {
        if proposals.len() != batch.len * self.spec.act_dim {
            return Err(UpdateError::Rejected {
                what: "critic",
                reason: format!(
                    "{} bootstrap proposal values for {} next states of {} action values",
                    proposals.len(),
                    batch.len,
                    self.spec.act_dim
                ),
            });
        }
        kernel::on_pool(|| self.critic_step(batch, Some(proposals), rng))
    }

    fn critic_step(&mut self, batch: &Batch, bootstrap: Option<&[f32]>, rng: &mut Rng64) -> Result<CriticStats, UpdateError> {
        let Some(q_target) = &self.q_target else { return self.crossq_step(batch, bootstrap, rng) };
        let b = batch.len;
        let eps = standard_normal(rng, b * self.spec.act_dim);
        // Pictures: the augmented batch through the encoder (kept for its backward pass), the
        // next pictures through it for the policy (detached) and through its target for Q.
        let (obs, next_policy, next_target, pass): CriticInputs<'_> = match (self.policy.encoder(), &self.pixels) {
            (Some(enc), Some(px)) => {
                let obs_img = self.images(&batch.obs, b, rng);
                let next_img = self.images(&batch.next_obs, b, rng);
                let pass = enc.forward(obs_img, b);
                let next_policy = enc.encode_images(&next_img, b);
                let next_target = px.target.encode_images(&next_img, b);
                proto::nets::pool::recycle(next_img);
                (Cow::Owned(pass.features.clone()), Cow::Owned(next_policy), Cow::Owned(next_target), Some(pass))
            }
            _ => (Cow::Borrowed(&batch.obs[..]), Cow::Borrowed(&batch.next_obs[..]), Cow::Borrowed(&batch.next_obs[..]), None),
        };
        let next = self.policy.forward_features(next_policy.into_owned(), b, eps);
        let pair = target_pair(self.q.count(), rng);
        let min_of = |passes: &[proto::nets::QPass], i: usize| passes[0].output()[i].min(passes[1].output()[i]);
        let qt = q_target.forward_some(&pair, &next_target, &next.action, b);
        let proposed = bootstrap.map(|p| q_target.forward_some(&pair, &next_target, p, b));
        let (alpha, gamma) = (self.alpha() as f32, self.hyper.gamma as f32);
        let target: Vec<f32> = (0..b)
            .map(|i| {
                let q_next = min_of(&qt, i);
                let q_next = proposed.as_ref().map_or(q_next, |p| q_next.max(min_of(p, i)));
                let soft_v = q_next - alpha * next.log_prob[i];
                batch.reward[i] + (1.0 - batch.done[i]) * gamma * soft_v
            })
            .collect();
        let mut grads = self.q.zeros_like();
        // Squared error of one critic against the target: its gradient, loss and Q sum.
        let regress = |q: &[f32]| {
            let (mut loss, mut q_sum) = (0.0f64, 0.0f64);
            let d: Vec<f32> = (0..b)
                .map(|i| {
                    let e = q[i] - target[i];
                    loss += (e as f64).powi(2);
                    q_sum += q[i] as f64;
                    2.0 * e / b as f32
                })
                .collect();
            (d, (loss, q_sum))
        };
        let (fits, d_obs) = match pass {
            None => (self.q.forward_backward(&obs, &batch.action, b, regress, &mut grads), None),
            Some(_) => {
                let (losses, d_obs) = self.q.forward_backward_obs(&obs, &batch.action, b, regress, &mut grads);
                (losses, Some(d_obs))
            }
        };
        // The networks' losses summed (CleanRL's qf1_loss + qf2_loss); the mean Q is q1's.
        let q_loss = (fits.iter().map(|f| f.0).sum::<f64>() / b as f64) as f32;
        let q_sum = fits.first().map_or(0.0, |f| f.1);
        if !q_loss.is_finite() {
            return Err(UpdateError::Rejected { what: "critic", reason: format!("loss is {q_loss}") });
        }
        // The encoder's gradient is checked with the critics' before either steps.
        let enc_grads = match (self.policy.encoder(), &pass, d_obs) {
            (Some(enc), Some(pass), Some(d_obs)) => {
                let mut g = enc.zeros_like();
                enc.backward(pass, &d_obs, &mut g);
                Some(g)
            }
            _ => None,
        };
        if let (Some(g), Some(px)) = (&enc_grads, &self.pixels)
            && let Some(i) = g.tensors().position(|t| t.iter().any(|x| x.is_nan() || x.abs() > G_MAX))
        {
            return Err(UpdateError::Rejected {
                what: "critic",
                reason: format!("gradient of {} is not finite or too large", px.names[i]),
            });
        }
        apply("critic", &self.q_names, self.q.tensors_mut(), grads.tensors(), &mut self.q_opt)?;
        if let (Some(g), Some(px), Some(enc)) = (enc_grads, self.pixels.as_mut(), self.policy.encoder_mut()) {
            apply("encoder", &px.names, enc.tensors_mut(), g.tensors(), &mut px.opt)?;
            px.last = pass.map(|mut p| LastFeatures {
                key: batch_key(batch, self.spec.obs_dim),
                features: std::mem::take(&mut p.features),
            });
        }
        Ok(CriticStats { q_loss, q_mean: (q_sum / b as f64) as f32 })
    }

    /// CrossQ's critic step (Bhatt et al. 2024): no targets; the observations with the batch's
    /// actions and the next observations with the policy's (and IBRL's proposals, when given)
    /// go through the online critics in one pass, so the batch statistics are taken over both
    /// distributions; the Bellman target reads the next rows' values, detached, and only the
    /// first rows are regressed. The running statistics move after the step.
    fn crossq_step(&mut self, batch: &Batch, bootstrap: Option<&[f32]>, rng: &mut Rng64) -> Result<CriticStats, UpdateError> {
        let (b, a) = (batch.len, self.spec.act_dim);
        let eps = standard_normal(rng, b * a);
        let next = self.policy.forward_features(batch.next_obs.clone(), b, eps);
        let blocks = 2 + usize::from(bootstrap.is_some());
        let mut obs = Vec::with_capacity(blocks * batch.obs.len());
        let mut act = Vec::with_capacity(blocks * b * a);
        obs.extend_from_slice(&batch.obs);
        obs.extend_from_slice(&batch.next_obs);
        act.extend_from_slice(&batch.action);
        act.extend_from_slice(&next.action);
        if let Some(p) = bootstrap {
            obs.extend_from_slice(&batch.next_obs);
            act.extend_from_slice(p);
        }
        let warmed_up = self.renorm_steps >= self.hyper.renorm_warmup;
        let passes = self.q.forward_train(&obs, &act, blocks * b, warmed_up.then_some((RENORM_R_MAX, RENORM_D_MAX)));
        let pair = target_pair(self.q.count(), rng);
        let min_at = |row: usize| passes[pair[0]].output()[row].min(passes[pair[1]].output()[row]);
        let (alpha, gamma) = (self.alpha() as f32, self.hyper.gamma as f32);
        let target: Vec<f32> = (0..b)
            .map(|i| {
                let q_next = min_at(b + i);
                let q_next = if bootstrap.is_some() { q_next.max(min_at(2 * b + i)) } else { q_next };
                batch.reward[i] + (1.0 - batch.done[i]) * gamma * (q_next - alpha * next.log_prob[i])
            })
            .collect();
        let (mut loss, mut q_sum) = (0.0f64, 0.0f64);
        let d: Vec<Vec<f32>> = passes
            .iter()
            .enumerate()
            .map(|(k, pass)| {
                let q = pass.output();
                let mut d = vec![0.0; blocks * b];
                for i in 0..b {
                    let e = q[i] - target[i];
                    loss += (e as f64).powi(2);
                    if k == 0 {
                        q_sum += q[i] as f64;
                    }
                    d[i] = 2.0 * e / b as f32;
                }
                d
            })
            .collect();
        let q_loss = (loss / b as f64) as f32;
        if !q_loss.is_finite() {
            return Err(UpdateError::Rejected { what: "critic", reason: format!("loss is {q_loss}") });
        }
        let mut grads = self.q.zeros_like();
        self.q.backward_params(&passes, &d, &mut grads);
        apply("critic", &self.q_names, self.q.tensors_mut(), grads.tensors(), &mut self.q_opt)?;
        self.q.track(&passes, RENORM_MOMENTUM);
        self.renorm_steps += 1;
        Ok(CriticStats { q_loss, q_mean: (q_sum / b as f64) as f32 })
    }

    /// One policy step (and, when auto-tuned, one temperature step) on `batch`.
    pub fn update_actor(&mut self, batch: &Batch, rng: &mut Rng64) -> Result<ActorStats, UpdateError> {
        kernel::on_pool(|| self.actor_step(batch, rng))
    }

    fn actor_step(&mut self, batch: &Batch, rng: &mut Rng64) -> Result<ActorStats, UpdateError> {
        let (b, a) = (batch.len, self.spec.act_dim);
        let eps = standard_normal(rng, b * a);
        // Pictures: the policy and critics read the encoder's features, detached: those the
        // critic step computed for this batch, else the batch encoded afresh.
        let cached =
            self.pixels.as_ref().and_then(|px| px.last.as_ref()).filter(|l| l.key == batch_key(batch, self.spec.obs_dim));
        let obs: Cow<[f32]> = match (self.policy.encoder(), cached) {
            (Some(_), Some(last)) => Cow::Borrowed(&last.features[..]),
            (Some(enc), None) => Cow::Owned(enc.encode_images(&self.images(&batch.obs, b, rng), b)),
            (None, _) => Cow::Borrowed(&batch.obs[..]),
        };
        let pi = self.policy.forward_features(obs.to_vec(), b, eps);
        let passes = self.q.forward(&obs, &pi.action, b);
        let value = proto::nets::critic_value(&passes, b);
        let alpha = self.alpha() as f32;
        let (mut loss, mut log_pi_sum) = (0.0f64, 0.0f64);
        let n = passes.len();
        let mut d = vec![vec![0.0; b]; n];
        for i in 0..b {
            loss += (alpha * pi.log_prob[i] - value[i]) as f64;
            log_pi_sum += pi.log_prob[i] as f64;
            if n == 2 {
                // d/dq of -mean(min(q1, q2)): the smaller one takes the gradient (ties: q1).
                let k = usize::from(passes[0].output()[i] > passes[1].output()[i]);
                d[k][i] = -1.0 / b as f32;
            } else {
                // Of -mean over the ensemble.
                d.iter_mut().for_each(|d| d[i] = -1.0 / (n * b) as f32);
            }
        }
        let policy_loss = (loss / b as f64) as f32;
        if !policy_loss.is_finite() {
            return Err(UpdateError::Rejected { what: "policy", reason: format!("loss is {policy_loss}") });
        }
        // Only the action gradient is wanted from the critics; their weight gradients are skipped.
        let d_action = self.q.action_grad(&passes, &d);
        let mut grads = self.policy.zeros_like();
        self.policy.backward(&pi, &d_action, alpha / b as f32, &mut grads);
        apply("policy", &self.policy_names, self.policy.tensors_mut(), grads.tensors(), &mut self.policy_opt)?;
        let mean_log_pi = log_pi_sum / b as f64;
        if self.hyper.alpha.is_none() {
            // CleanRL's loss -exp(log α)·(log π + H̄), but not its estimator: CleanRL draws log π
            // afresh from the policy after its step, this reuses the step's own sample (as SB3
            // does). One pass cheaper; the two differ by one policy step's change in log π.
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
        if let Some(t) = self.q_target.as_mut() {
            t.polyak(&self.q, self.hyper.tau as f32);
        }
        if let (Some(px), Some(enc)) = (self.pixels.as_mut(), self.policy.encoder()) {
            px.target.polyak(enc, self.hyper.encoder_tau as f32);
        }
    }

    /// Picture observations as the encoder's training input: channels first in [0, 1], each
    /// shifted by up to `shift` pixels (DrQ's augmentation).
    fn images(&self, obs: &[f32], b: usize, rng: &mut Rng64) -> Vec<f32> {
        let Some(enc) = self.policy.encoder() else { return obs.to_vec() };
        let mut img = pixels_to_input(enc.spec(), obs, b);
        if self.hyper.shift > 0 {
            crate::augment::random_shift(&mut img, enc.spec(), b, self.hyper.shift, rng);
        }
        img
    }

    /// `m` stochastic actions for one observation (`m × act_dim`): the candidate set.
    pub fn sample_candidates(&self, obs: &[f32], m: usize, rng: &mut Rng64) -> Vec<f32> {
        self.policy.sample_repeated(obs, m, rng)
    }

    /// One stochastic action for each of `n` observation rows (`n × act_dim`).
    pub fn sample_actions(&self, obs: Vec<f32>, n: usize, rng: &mut Rng64) -> Vec<f32> {
        self.policy.sample(obs, n, rng)
    }

    /// The critics' value ([`Critics::value`]: min(Q1, Q2), or an ensemble's mean) of `n`
    /// observation/action rows, from the online critics or the targets (CrossQ, which has
    /// none: the online ones).
    pub fn value(&self, obs: &[f32], action: &[f32], n: usize, target: bool) -> Vec<f32> {
        let encoder = match (target, &self.pixels) {
            (true, Some(px)) => Some(&px.target),
            _ => self.policy.encoder(),
        };
        let features: Cow<[f32]> = match encoder {
            Some(e) => Cow::Owned(e.encode(obs, n)),
            None => Cow::Borrowed(obs),
        };
        match (&self.q_target, target) {
            (Some(t), true) => t.value(&features, action, n),
            _ => self.q.value(&features, action, n),
        }
    }

    /// A stochastic action for one observation (exploration).
    pub fn sample_action(&self, obs: &[f32], rng: &mut Rng64) -> Vec<f32> {
        self.policy.sample(obs.to_vec(), 1, rng)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::stream;
    use candle_core::{Device, Tensor, Var};
    use proto::nets::{LogStdMode, oracle};

    fn small(mode: LogStdMode) -> Sac {
        let spec = NetSpec {
            obs_dim: 3,
            act_dim: 2,
            hidden: vec![16, 16],
            log_std: mode,
            action_low: vec![-1.0, -2.0],
            action_high: vec![1.0, 2.0],
            encoder: None,
            critic: Default::default(),
        };
        let hyper = SacHyper {
            gamma: 0.99,
            tau: 0.005,
            policy_lr: 3e-4,
            q_lr: 1e-3,
            alpha: None,
            alpha_init: 0.5,
            encoder_tau: 0.05,
            shift: 0,
            renorm_warmup: 100_000,
            adam_beta1: 0.9,
        };
        Sac::new(spec, hyper, &mut stream(3, 0)).unwrap()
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

    fn tensors(v: impl Iterator<Item = Vec<f32>>) -> Vec<Vec<f32>> {
        v.collect()
    }

    /// Gradients of candle's autograd on the oracle networks for the same losses, in the
    /// engine's tensor order, to hold the SAC losses and backward passes to.
    fn candle_grads(
        sac: &Sac,
        bt: &Batch,
        eps_next: &[f32],
        eps: &[f32],
        bootstrap: Option<&[f32]>,
    ) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
        let dev = Device::Cpu;
        let b = bt.len;
        let t = |v: &[f32], c: usize| Tensor::from_slice(v, (b, c), &dev).unwrap();
        let spec = &sac.spec;
        // Variables in the engine's order (names from the spec), so gradients line up.
        let vars = |w: &Weights, names: &[String]| -> (Vec<Var>, oracle::Weights) {
            let vs: Vec<Var> = names
                .iter()
                .map(|n| Var::from_tensor(&Tensor::from_slice(&w[n].data, w[n].shape.as_slice(), &dev).unwrap()).unwrap())
                .collect();
            (vs.clone(), names.iter().cloned().zip(vs.iter().map(|v| v.as_tensor().clone())).collect())
        };
        let all = sac.weights();
        let (pv, pw) = vars(&all, &sac.policy_names);
        let (qv, qw) = vars(&all, &sac.q_names);
        let tw = oracle::from_engine(&all).unwrap();
        let policy = oracle::Policy::load(spec, &pw).unwrap();
        let q = |w: &oracle::Weights, p: &str| oracle::QNet::load(spec, p, w).unwrap();
        let (q1, q2, q1t, q2t) = (q(&qw, "q1"), q(&qw, "q2"), q(&tw, "q1_target"), q(&tw, "q2_target"));
        let (obs, next_obs) = (t(&bt.obs, 3), t(&bt.next_obs, 3));
        let alpha = sac.alpha();
        // critic
        let next = policy.sample(&next_obs, &t(eps_next, 2)).unwrap();
        let min_t = |a: &Tensor| q1t.forward(&next_obs, a).unwrap().minimum(&q2t.forward(&next_obs, a).unwrap()).unwrap();
        let mut q_next = min_t(&next.action);
        if let Some(p) = bootstrap {
            q_next = q_next.maximum(&min_t(&t(p, 2))).unwrap();
        }
        let soft = (q_next - (next.log_prob * alpha).unwrap()).unwrap();
        let nd = (1.0 - t(&bt.done, 1)).unwrap();
        let target = (t(&bt.reward, 1) + (nd * soft).unwrap().affine(sac.hyper.gamma, 0.0).unwrap()).unwrap().detach();
        let act = t(&bt.action, 2);
        let l1 = q1.forward(&obs, &act).unwrap().sub(&target).unwrap().sqr().unwrap().mean_all().unwrap();
        let l2 = q2.forward(&obs, &act).unwrap().sub(&target).unwrap().sqr().unwrap().mean_all().unwrap();
        let g = (l1 + l2).unwrap().backward().unwrap();
        let grad = |g: &candle_core::backprop::GradStore, v: &Var| {
            g.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap()
        };
        let qg = tensors(qv.iter().map(|v| grad(&g, v)));
        // actor
        let pi = policy.sample(&obs, &t(eps, 2)).unwrap();
        let minq = q1.forward(&obs, &pi.action).unwrap().minimum(&q2.forward(&obs, &pi.action).unwrap()).unwrap();
        let loss = ((pi.log_prob * alpha).unwrap() - minq).unwrap().mean_all().unwrap();
        let g = loss.backward().unwrap();
        let pg = tensors(pv.iter().map(|v| grad(&g, v)));
        (qg, pg)
    }

    fn close(a: &[Vec<f32>], b: &[Vec<f32>], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: tensor count");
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
            let (want_q, want_p) = {
                let mut r = r1.clone();
                let e1 = standard_normal(&mut r, 64);
                let e2 = standard_normal(&mut r, 64);
                candle_grads(&sac, &bt, &e1, &e2, None)
            };
            let before_q = sac.q.clone();
            let before_p = sac.policy.clone();
            // With beta1 = 0 Adam's first moment is the gradient itself: read it from there.
            let recording = AdamConfig { lr: 1e-6, beta1: 0.0, beta2: 0.0, eps: 1e-30 };
            sac.q_opt = Adam::new(recording.clone(), &sizes(sac.q.tensors()));
            sac.policy_opt = Adam::new(recording, &sizes(sac.policy.tensors()));
            sac.update_critic(&bt, &mut r1).unwrap();
            // The actor step must see the critic as candle did: restore it.
            sac.q = before_q;
            sac.update_actor(&bt, &mut r1).unwrap();
            close(&sac.q_opt.m, &want_q, "critic");
            close(&sac.policy_opt.m, &want_p, "policy");
            assert_ne!(sac.policy, before_p);
        }
    }

    fn small_crossq(renorm_warmup: u64) -> Sac {
        let mut sac = small(LogStdMode::TanhRescale);
        let mut spec = sac.spec.clone();
        spec.critic = proto::nets::CriticSpec { renorm: true, hidden: vec![24, 20], ..Default::default() };
        let hyper = SacHyper { renorm_warmup, adam_beta1: 0.5, ..sac.hyper.clone() };
        sac = Sac::new(spec, hyper, &mut stream(3, 0)).unwrap();
        sac
    }

    /// CrossQ's critic loss (one joint pass of (s, a), (s′, π(s′)) and IBRL's (s′, a_bc), the
    /// target from its later rows, detached) and its policy loss (the critics by their running
    /// statistics), against candle's autograd on the oracle networks: in the warm-up (batch
    /// norm) and after it (renormalised, r and d clipped), with and without proposals.
    #[test]
    fn crossq_gradients_match_candle_autograd() {
        for (warmup, with_proposals) in [(10, false), (0, false), (0, true)] {
            let mut sac = small_crossq(warmup);
            assert!(sac.q_target.is_none() && !sac.weights().keys().any(|k| k.contains("_target")), "no targets");
            let mut rng = stream(9, 9);
            let bt = batch(&mut rng, 32);
            let proposals: Vec<f32> = standard_normal(&mut rng, 64).iter().map(|v| v.tanh()).collect();
            let bootstrap = with_proposals.then_some(&proposals[..]);
            let mut r1 = stream(5, 5);
            let (e1, e2) = {
                let mut r = r1.clone();
                (standard_normal(&mut r, 64), standard_normal(&mut r, 64))
            };
            let dev = Device::Cpu;
            let all = sac.weights();
            let vars: Vec<(String, Var)> = sac
                .q_names
                .iter()
                .chain(&sac.policy_names)
                .map(|n| {
                    (
                        n.clone(),
                        Var::from_tensor(&Tensor::from_slice(&all[n].data, all[n].shape.as_slice(), &dev).unwrap()).unwrap(),
                    )
                })
                .collect();
            let mut cw = oracle::from_engine(&all).unwrap();
            cw.extend(vars.iter().map(|(n, v)| (n.clone(), v.as_tensor().clone())));
            let policy = oracle::Policy::load(&sac.spec, &cw).unwrap();
            let qs: Vec<_> = ["q1", "q2"].iter().map(|p| oracle::QNet::load(&sac.spec, p, &cw).unwrap()).collect();
            let t = |v: &[f32], r: usize| Tensor::from_slice(v, (r, v.len() / r), &dev).unwrap();
            let b = bt.len;
            let next = policy.sample(&t(&bt.next_obs, b), &t(&e1, b)).unwrap();
            let mut obs = vec![t(&bt.obs, b), t(&bt.next_obs, b)];
            let mut act = vec![t(&bt.action, b), next.action.detach()];
            if let Some(p) = bootstrap {
                obs.push(t(&bt.next_obs, b));
                act.push(t(p, b));
            }
            let (obs, act) = (Tensor::cat(&obs, 0).unwrap(), Tensor::cat(&act, 0).unwrap());
            let clip = (warmup == 0).then_some((RENORM_R_MAX, RENORM_D_MAX));
            let out: Vec<Tensor> = qs.iter().map(|q| q.forward_with(&obs, &act, Some(clip)).unwrap()).collect();
            let rows = |q: &Tensor, block: usize| q.narrow(0, block * b, b).unwrap();
            let min_at = |block: usize| rows(&out[0], block).minimum(&rows(&out[1], block)).unwrap();
            let mut q_next = min_at(1);
            if bootstrap.is_some() {
                q_next = q_next.maximum(&min_at(2)).unwrap();
            }
            let soft = (q_next - (next.log_prob.detach() * sac.alpha()).unwrap()).unwrap();
            let nd = (1.0 - t(&bt.done, b)).unwrap();
            let target = (t(&bt.reward, b) + (nd * soft).unwrap().affine(sac.hyper.gamma, 0.0).unwrap()).unwrap().detach();
            let mut loss = Tensor::zeros((), candle_core::DType::F32, &dev).unwrap();
            for q in &out {
                loss = (loss + rows(q, 0).sub(&target).unwrap().sqr().unwrap().mean_all().unwrap()).unwrap();
            }
            let g = loss.backward().unwrap();
            let grad = |g: &candle_core::backprop::GradStore, v: &Var| {
                g.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
            };
            let nq = sac.q_names.len();
            let want_q: Vec<Vec<f32>> = vars[..nq].iter().map(|(_, v)| grad(&g, v)).collect();
            let pi = policy.sample(&t(&bt.obs, b), &t(&e2, b)).unwrap();
            let running: Vec<Tensor> = qs.iter().map(|q| q.forward_with(&t(&bt.obs, b), &pi.action, None).unwrap()).collect();
            let minq = running[0].minimum(&running[1]).unwrap();
            let ploss = ((pi.log_prob * sac.alpha()).unwrap() - minq).unwrap().mean_all().unwrap();
            let g = ploss.backward().unwrap();
            let want_p: Vec<Vec<f32>> = vars[nq..].iter().map(|(_, v)| grad(&g, v)).collect();

            let before_q = sac.q.clone();
            let recording = AdamConfig { lr: 1e-6, beta1: 0.0, beta2: 0.0, eps: 1e-30 };
            sac.q_opt = Adam::new(recording.clone(), &sizes(sac.q.tensors()));
            sac.policy_opt = Adam::new(recording, &sizes(sac.policy.tensors()));
            match bootstrap {
                Some(p) => sac.update_critic_bootstrapped(&bt, p, &mut r1).unwrap(),
                None => sac.update_critic(&bt, &mut r1).unwrap(),
            };
            assert_eq!(sac.scalars().renorm_steps, 1);
            let moved = sac.q.weights(&sac.spec, QRole::Online);
            assert_ne!(moved["q1.bn0.running_mean"], all["q1.bn0.running_mean"], "the running statistics move");
            sac.q = before_q;
            sac.update_actor(&bt, &mut r1).unwrap();
            close(&sac.q_opt.m, &want_q, &format!("crossq critic, warm-up {warmup}, proposals {with_proposals}"));
            close(&sac.policy_opt.m, &want_p, "crossq policy");
        }
    }

    /// IBRL's bootstrap: the target takes the better of the policy's next action and the
    /// proposal, and the critic's gradient follows candle's for that target.
    #[test]
    fn bootstrapped_critic_gradients_match_candle_autograd() {
        let mut sac = small(LogStdMode::TanhRescale);
        let mut rng = stream(9, 10);
        let bt = batch(&mut rng, 32);
        let proposals: Vec<f32> = standard_normal(&mut rng, 64).into_iter().map(|v| v.tanh()).collect();
        let mut r1 = stream(5, 6);
        let (want, plain) = {
            let mut r = r1.clone();
            let e1 = standard_normal(&mut r, 64);
            let e2 = standard_normal(&mut r, 64);
            (candle_grads(&sac, &bt, &e1, &e2, Some(&proposals)).0, candle_grads(&sac, &bt, &e1, &e2, None).0)
        };
        let recording = AdamConfig { lr: 1e-6, beta1: 0.0, beta2: 0.0, eps: 1e-30 };
        sac.q_opt = Adam::new(recording, &sizes(sac.q.tensors()));
        sac.update_critic_bootstrapped(&bt, &proposals, &mut r1).unwrap();
        close(&sac.q_opt.m, &want, "bootstrapped critic");
        assert!(want.iter().zip(&plain).any(|(a, b)| a != b), "the proposals changed the target somewhere");
        assert!(sac.update_critic_bootstrapped(&bt, &proposals[1..], &mut r1).is_err(), "one value short");
    }

    /// Pictures of 9×9×3 through a 2-layer encoder with 5 features.
    fn pixel_small() -> Sac {
        let mut sac = small(LogStdMode::TanhRescale);
        let enc = proto::nets::EncoderSpec { channels: 3, height: 9, width: 9, filters: 4, layers: 2, strided: 1, features: 5 };
        let spec = NetSpec { obs_dim: enc.input_len(), encoder: Some(enc), ..sac.spec.clone() };
        sac = Sac::new(spec, sac.hyper.clone(), &mut stream(3, 1)).unwrap();
        sac
    }

    fn pixel_batch(rng: &mut Rng64, b: usize, o: usize) -> Batch {
        let mut bt = batch(rng, b);
        let pixels = |rng: &mut Rng64| (0..b * o).map(|_| rng.random_range(0..=255u32) as f32).collect::<Vec<f32>>();
        use rand::Rng;
        bt.obs = pixels(rng);
        bt.next_obs = pixels(rng);
        bt
    }

    /// The critic step with an encoder in front: candle's autograd on the critic loss, with
    /// the encoder's features as its input, gives the critics' gradients and the loss's
    /// gradient at the features; the encoder's backward pass (itself held to candle in
    /// proto::nets) carries that to the encoder's weights. Our step must give all of them.
    #[test]
    fn pixel_critic_gradients_match_candle_through_the_encoder() {
        let proposals: Vec<f32> = standard_normal(&mut stream(4, 4), 32).iter().map(|v| v.tanh()).collect();
        let plain = pixel_critic_matches_candle(None);
        // IBRL's bootstrap on pictures: the target critics value the proposals at the next
        // pictures' target features.
        let bootstrapped = pixel_critic_matches_candle(Some(&proposals));
        assert_ne!(plain, bootstrapped, "the proposals changed the target somewhere");
    }

    /// The critics' gradients of one step, once held to candle's.
    fn pixel_critic_matches_candle(bootstrap: Option<&[f32]>) -> Vec<Vec<f32>> {
        let mut sac = pixel_small();
        let (b, o) = (16, sac.spec.obs_dim);
        let bt = pixel_batch(&mut stream(8, 8), b, o);
        let mut r1 = stream(5, 5);
        let eps_next = standard_normal(&mut r1.clone(), b * 2);
        let enc = sac.policy.encoder().unwrap().clone();
        let target = sac.pixels.as_ref().unwrap().target.clone();
        let img = pixels_to_input(enc.spec(), &bt.obs, b);
        let next_img = pixels_to_input(enc.spec(), &bt.next_obs, b);
        let pass = enc.forward(img.clone(), b);
        let (nf, nft) = (enc.encode_images(&next_img, b), target.encode_images(&next_img, b));

        let dev = Device::Cpu;
        let f = 5;
        let t = |v: &[f32], c: usize| Tensor::from_slice(v, (b, c), &dev).unwrap();
        let all = oracle::from_engine(&sac.weights()).unwrap();
        let spec = &sac.spec;
        let qv: Vec<Var> = sac
            .q_names
            .iter()
            .map(|n| {
                Var::from_tensor(&Tensor::from_slice(&sac.weights()[n].data, sac.weights()[n].shape.as_slice(), &dev).unwrap())
                    .unwrap()
            })
            .collect();
        let qw: oracle::Weights = sac.q_names.iter().cloned().zip(qv.iter().map(|v| v.as_tensor().clone())).collect();
        let policy = oracle::Policy::load(spec, &all).unwrap();
        let q = |w: &oracle::Weights, p: &str| oracle::QNet::load(spec, p, w).unwrap();
        let (q1, q2, q1t, q2t) = (q(&qw, "q1"), q(&qw, "q2"), q(&all, "q1_target"), q(&all, "q2_target"));
        let feats = Var::from_tensor(&t(&pass.features, f)).unwrap();
        let next = policy.sample(&t(&nf, f), &t(&eps_next, 2)).unwrap();
        let nft = t(&nft, f);
        let min_t = |a: &Tensor| q1t.forward(&nft, a).unwrap().minimum(&q2t.forward(&nft, a).unwrap()).unwrap();
        let mut q_next = min_t(&next.action);
        if let Some(p) = bootstrap {
            q_next = q_next.maximum(&min_t(&t(p, 2))).unwrap();
        }
        let soft = (q_next - (next.log_prob * sac.alpha()).unwrap()).unwrap();
        let nd = (1.0 - t(&bt.done, 1)).unwrap();
        let y = (t(&bt.reward, 1) + (nd * soft).unwrap().affine(sac.hyper.gamma, 0.0).unwrap()).unwrap().detach();
        let act = t(&bt.action, 2);
        let l1 = q1.forward(feats.as_tensor(), &act).unwrap().sub(&y).unwrap().sqr().unwrap().mean_all().unwrap();
        let l2 = q2.forward(feats.as_tensor(), &act).unwrap().sub(&y).unwrap().sqr().unwrap().mean_all().unwrap();
        let g = (l1 + l2).unwrap().backward().unwrap();
        let grad = |v: &Var| g.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let want_q = tensors(qv.iter().map(grad));
        let mut want_enc = enc.zeros_like();
        enc.backward(&pass, &grad(&feats), &mut want_enc);

        let recording = AdamConfig { lr: 1e-6, beta1: 0.0, beta2: 0.0, eps: 1e-30 };
        sac.q_opt = Adam::new(recording.clone(), &sizes(sac.q.tensors()));
        let px = sac.pixels.as_mut().unwrap();
        px.opt = Adam::new(recording, &sizes(enc.tensors()));
        match bootstrap {
            Some(p) => sac.update_critic_bootstrapped(&bt, p, &mut r1).unwrap(),
            None => sac.update_critic(&bt, &mut r1).unwrap(),
        };
        close(&sac.q_opt.m, &want_q, "critic");
        close(&sac.pixels.as_ref().unwrap().opt.m, &tensors(want_enc.tensors().cloned()), "encoder");
        assert_ne!(sac.policy.encoder(), Some(&enc), "the critic step trains the encoder");
        // The policy step reads the encoder but never moves it.
        let trained = sac.policy.encoder().cloned();
        sac.update_actor(&bt, &mut r1).unwrap();
        assert_eq!(sac.policy.encoder().cloned(), trained);
        want_q
    }

    /// DrQ-v2's schedule: a policy step on the critic step's batch reads that step's features
    /// (from the encoder before it moved), and draws no augmentation of its own; on any other
    /// batch it encodes the batch with the current encoder.
    #[test]
    fn policy_steps_reuse_the_critic_steps_features_of_the_same_batch_only() {
        let o = pixel_small().spec.obs_dim;
        let (bt, other) = (pixel_batch(&mut stream(6, 6), 8, o), pixel_batch(&mut stream(7, 7), 8, o));
        let run = |reuse: bool, actor_batch: &Batch| {
            let mut sac = pixel_small();
            let mut rng = stream(3, 3);
            sac.update_critic(&bt, &mut rng).unwrap();
            if !reuse {
                sac.pixels.as_mut().unwrap().last = None;
            }
            sac.update_actor(actor_batch, &mut rng).unwrap();
            sac.policy.weights(&sac.spec)
        };
        let (reused, encoded) = (run(true, &bt), run(false, &bt));
        assert_ne!(reused, encoded, "without the cache the policy step reads the moved encoder");
        // Same features as the critic step's: the pre-update encoder on the same augmented batch.
        let mut check = pixel_small();
        let before = check.policy.encoder().unwrap().clone();
        check.update_critic(&bt, &mut stream(3, 3)).unwrap();
        let last = &check.pixels.as_ref().unwrap().last.as_ref().unwrap().features;
        // The critic step's draws: its noise, then the shift of the batch's pictures.
        let mut r = stream(3, 3);
        let _ = standard_normal(&mut r, 8 * check.spec.act_dim);
        let img = check.images(&bt.obs, 8, &mut r);
        assert_eq!(last, &before.encode_images(&img, 8));
        // Another batch is encoded afresh: the cache is not read.
        assert_eq!(run(true, &other), run(false, &other));
    }

    #[test]
    fn pixel_state_round_trips_encoder_and_target_included() {
        let mut sac = pixel_small();
        let o = sac.spec.obs_dim;
        let mut rng = stream(4, 4);
        let bt = pixel_batch(&mut rng, 8, o);
        sac.update_critic(&bt, &mut rng).unwrap();
        sac.update_actor(&bt, &mut rng).unwrap();
        sac.update_targets();
        let (weights, (opt, scalars)) = (sac.weights(), sac.optimizer_state());
        assert!(weights.contains_key("encoder.conv0.weight") && weights.contains_key("encoder_target.ln.bias"));
        assert!(opt.contains_key("encoder_opt.v.encoder.fc.weight"));
        assert_eq!(scalars.encoder_adam_steps, 1);
        let mut fresh = pixel_small();
        fresh.restore(&weights, &opt, scalars).unwrap();
        assert_eq!((fresh.weights(), fresh.optimizer_state()), (weights.clone(), (opt.clone(), scalars)));
        // Acting: the same actions from the restored networks and the same noise.
        let a = sac.sample_actions(bt.obs.clone(), 8, &mut stream(1, 1));
        assert_eq!(fresh.sample_actions(bt.obs.clone(), 8, &mut stream(1, 1)), a);
        let mut partial = weights.clone();
        partial.remove("encoder_target.conv1.bias");
        let err = fresh.restore(&partial, &opt, scalars).unwrap_err().to_string();
        assert!(err.contains("encoder_target.conv1.bias"), "{err}");
    }

    #[test]
    fn non_finite_batches_are_rejected_and_weights_kept() {
        let mut sac = small(LogStdMode::TanhRescale);
        let mut rng = stream(2, 2);
        let mut bt = batch(&mut rng, 8);
        bt.reward[3] = f32::NAN;
        let before = sac.q.clone();
        let err = sac.update_critic(&bt, &mut rng).unwrap_err();
        assert!(matches!(err, UpdateError::Rejected { what: "critic", .. }), "{err}");
        assert_eq!(sac.q, before);
        assert_eq!(sac.q_opt.step, 0);
        bt.reward[3] = 0.0;
        bt.obs[0] = f32::INFINITY;
        let before = sac.policy.clone();
        assert!(sac.update_actor(&bt, &mut rng).is_err());
        assert_eq!(sac.policy, before);
    }

    #[test]
    fn optimizer_state_round_trips_and_refuses_what_is_missing() {
        let mut sac = small(LogStdMode::TanhRescale);
        let mut rng = stream(4, 4);
        let bt = batch(&mut rng, 8);
        sac.update_critic(&bt, &mut rng).unwrap();
        sac.update_actor(&bt, &mut rng).unwrap();
        let (weights, (opt, scalars)) = (sac.weights(), sac.optimizer_state());
        let mut fresh = small(LogStdMode::TanhRescale);
        fresh.restore(&weights, &opt, scalars).unwrap();
        assert_eq!((fresh.weights(), fresh.optimizer_state()), (weights.clone(), (opt.clone(), scalars)));
        let mut partial = opt.clone();
        partial.remove("q_opt.v.q2.fc1.bias");
        let err = fresh.restore(&weights, &partial, scalars).unwrap_err().to_string();
        assert!(err.contains("q_opt.v.q2.fc1.bias"), "{err}");
    }
}
