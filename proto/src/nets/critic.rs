//! The Q networks on `concat(obs, action)`, online or target: SAC's twin, or an ensemble
//! ([`super::CriticSpec`]).

use rand::Rng;

use super::io::Weights;
use super::kernel::join;
use super::layers::{Mlp, Statistics, Tape};
use super::{NetSpec, Result};

/// Which set of Q networks: the trained ones or their Polyak-averaged targets.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QRole {
    Online,
    Target,
}

impl QRole {
    /// The tensor-name prefixes of `count` networks: `q1` … or `q1_target` ….
    pub fn prefixes(self, count: usize) -> Vec<String> {
        let suffix = match self {
            QRole::Online => "",
            QRole::Target => "_target",
        };
        (1..=count).map(|k| format!("q{k}{suffix}")).collect()
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Critics {
    pub(crate) nets: Vec<Mlp>,
    obs_dim: usize,
}

/// Rows `[a_row | b_row]` for `batch` rows: the critic input `concat(obs, action)`.
pub(crate) fn concat_rows(a: &[f32], a_cols: usize, b: &[f32], b_cols: usize, batch: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(batch * (a_cols + b_cols));
    for r in 0..batch {
        out.extend_from_slice(&a[r * a_cols..(r + 1) * a_cols]);
        out.extend_from_slice(&b[r * b_cols..(r + 1) * b_cols]);
    }
    out
}

/// `f` on each of networks `ks`, split across the pool by halves ([`join`]): on layers this
/// small that beats splitting every matmul across threads.
fn each<T: Send>(ks: &[usize], f: &(impl Fn(usize) -> T + Sync)) -> Vec<T> {
    match ks {
        [] => Vec::new(),
        [k] => vec![f(*k)],
        _ => {
            let (a, b) = ks.split_at(ks.len() / 2);
            let (mut x, y) = join(|| each(a, f), || each(b, f));
            x.extend(y);
            x
        }
    }
}

/// As [`each`] over every network, with its gradient to add into: `f(k, net, grad)`.
fn each_mut<T: Send>(nets: &[Mlp], grads: &mut [Mlp], first: usize, f: &(impl Fn(usize, &Mlp, &mut Mlp) -> T + Sync)) -> Vec<T> {
    match (nets, grads) {
        ([one], [g]) => vec![f(first, one, g)],
        (nets, grads) if nets.len() == grads.len() && nets.len() > 1 => {
            let half = nets.len() / 2;
            let ((a, b), (ga, gb)) = (nets.split_at(half), grads.split_at_mut(half));
            let (mut x, y) = join(|| each_mut(a, ga, first, f), || each_mut(b, gb, first + half, f));
            x.extend(y);
            x
        }
        _ => Vec::new(),
    }
}

impl Critics {
    /// torch.nn.Linear's initialisation, `q1` then `q2` …, in [`NetSpec::parameters`] order.
    pub fn init(spec: &NetSpec, rng: &mut impl Rng) -> Result<Self> {
        let mut w = Weights::new();
        for prefix in QRole::Online.prefixes(spec.critic.count) {
            w.extend(super::init_weights(spec, &prefix, rng));
            w.extend(super::init_statistics(spec, &prefix));
        }
        Self::from_weights(spec, &w, QRole::Online, false)
    }

    /// The networks named `role`'s prefixes in `weights`. `check_finite` as for the policy.
    pub fn from_weights(spec: &NetSpec, weights: &Weights, role: QRole, check_finite: bool) -> Result<Self> {
        spec.validate()?;
        let nets = role
            .prefixes(spec.critic.count)
            .iter()
            .map(|prefix| {
                Ok(Mlp {
                    layers: super::linears(spec, prefix, weights, check_finite)?,
                    relu_last: false,
                    norms: super::norms(spec, prefix, weights, check_finite)?,
                    renorms: super::renorms(spec, prefix, weights, check_finite)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self { nets, obs_dim: spec.features() })
    }

    /// How many Q networks.
    pub fn count(&self) -> usize {
        self.nets.len()
    }

    /// Every tensor by name, with `role`'s prefixes (running statistics included).
    pub fn weights(&self, spec: &NetSpec, role: QRole) -> Weights {
        let mut w = Weights::new();
        for (net, prefix) in self.nets.iter().zip(role.prefixes(self.nets.len())) {
            w.extend(super::named(spec, &prefix, net.tensors()));
            w.extend(super::named_statistics(spec, &prefix, net.statistics()));
        }
        w
    }

    /// Every network on `batch` rows, batch renormalisation by the batch's own statistics
    /// (corrected by `clip`, see [`Statistics::Batch`]): CrossQ's training pass. The running
    /// statistics move only by [`Critics::track`].
    pub fn forward_train(&self, obs: &[f32], action: &[f32], batch: usize, clip: Option<(f32, f32)>) -> Vec<QPass> {
        let all: Vec<usize> = (0..self.nets.len()).collect();
        let stats = Statistics::Batch { clip };
        each(&all, &|k| self.forward_one_with(&self.nets[k], obs, action, batch, stats))
    }

    /// Moves the running statistics towards those of the training passes `passes`.
    pub fn track(&mut self, passes: &[QPass], momentum: f32) {
        for (net, pass) in self.nets.iter_mut().zip(passes) {
            net.track(&pass.tape, momentum);
        }
    }

    pub fn zeros_like(&self) -> Self {
        Self { nets: self.nets.iter().map(Mlp::zeros_like).collect(), obs_dim: self.obs_dim }
    }

    /// Every network on `batch` rows.
    pub fn forward(&self, obs: &[f32], action: &[f32], batch: usize) -> Vec<QPass> {
        let all: Vec<usize> = (0..self.nets.len()).collect();
        self.forward_some(&all, obs, action, batch)
    }

    /// Networks `which` only (the target's random pair of an ensemble); an index past the
    /// last network is skipped.
    pub fn forward_some(&self, which: &[usize], obs: &[f32], action: &[f32], batch: usize) -> Vec<QPass> {
        let which: Vec<usize> = which.iter().copied().filter(|&k| k < self.nets.len()).collect();
        each(&which, &|k| self.forward_one(&self.nets[k], obs, action, batch))
    }

    fn forward_one(&self, net: &Mlp, obs: &[f32], action: &[f32], batch: usize) -> QPass {
        self.forward_one_with(net, obs, action, batch, Statistics::Running)
    }

    fn forward_one_with(&self, net: &Mlp, obs: &[f32], action: &[f32], batch: usize, stats: Statistics) -> QPass {
        let o = self.obs_dim;
        let input = concat_rows(obs, o, action, net.input_dim() - o, batch);
        let mut tape = Tape::default();
        net.forward_with(input, batch, &mut tape, stats);
        QPass { tape, batch }
    }

    /// The value the policy maximises, per row: `min(Q1, Q2)` for the twin, the ensemble's mean
    /// for more (REDQ's and RLPD's policy objective). What the actors' critic-scored choices
    /// and the clustering buffer's q-valuations read. The networks one after the other.
    pub fn value(&self, obs: &[f32], action: &[f32], n: usize) -> Vec<f32> {
        let passes: Vec<QPass> = self.nets.iter().map(|net| self.forward_one(net, obs, action, n)).collect();
        value_of(&passes, n)
    }

    /// Each network's pass and backward pass: `loss_grad` turns one network's outputs into the
    /// gradient of its loss (and whatever else it reports), and the weight gradients are added
    /// into `grads`. For losses where the networks do not interact (a regression onto fixed
    /// targets), one fork instead of two.
    pub fn forward_backward<T: Send>(
        &self,
        obs: &[f32],
        action: &[f32],
        batch: usize,
        loss_grad: impl Fn(&[f32]) -> (Vec<f32>, T) + Sync,
        grads: &mut Critics,
    ) -> Vec<T> {
        self.fit(obs, action, batch, loss_grad, grads, false).0
    }

    /// As [`Critics::forward_backward`], and also the gradient of every loss with respect to
    /// `obs` (`batch × obs_dim`, the networks' summed): what trains an encoder in front.
    pub fn forward_backward_obs<T: Send>(
        &self,
        obs: &[f32],
        action: &[f32],
        batch: usize,
        loss_grad: impl Fn(&[f32]) -> (Vec<f32>, T) + Sync,
        grads: &mut Critics,
    ) -> (Vec<T>, Vec<f32>) {
        let (out, d_obs) = self.fit(obs, action, batch, loss_grad, grads, true);
        (out, d_obs.unwrap_or_default())
    }

    /// Every network forward and backward; the obs gradient only when `want_obs` (it costs
    /// the first layer's input-gradient matmul).
    fn fit<T: Send>(
        &self,
        obs: &[f32],
        action: &[f32],
        batch: usize,
        loss_grad: impl Fn(&[f32]) -> (Vec<f32>, T) + Sync,
        grads: &mut Critics,
        want_obs: bool,
    ) -> (Vec<T>, Option<Vec<f32>>) {
        let one = |_: usize, net: &Mlp, g: &mut Mlp| {
            let pass = self.forward_one(net, obs, action, batch);
            let (d, out) = loss_grad(pass.output());
            let dx = net.backward(&pass.tape, d, batch, Some(g), want_obs);
            (out, dx)
        };
        let results = each_mut(&self.nets, &mut grads.nets, 0, &one);
        let (width, o) = (self.nets[0].input_dim(), self.obs_dim);
        let mut d_obs = want_obs.then(|| vec![0.0; batch * o]);
        let mut outs = Vec::with_capacity(results.len());
        for (out, dx) in results {
            if let (Some(d), Some(dx)) = (d_obs.as_mut(), dx) {
                for r in 0..batch {
                    d[r * o..(r + 1) * o].iter_mut().zip(&dx[r * width..r * width + o]).for_each(|(d, v)| *d += v);
                }
            }
            outs.push(out);
        }
        (outs, d_obs)
    }

    /// Adds into `grads` the weight gradients of `Σ_k Σ d_k·Q_k` (`d_k`: one per row), the
    /// networks side by side.
    pub fn backward_params(&self, passes: &[QPass], d: &[Vec<f32>], grads: &mut Critics) {
        let b = passes[0].batch;
        each_mut(&self.nets, &mut grads.nets, 0, &|k, net, g| {
            net.backward(&passes[k].tape, d[k].clone(), b, Some(g), false);
        });
    }

    /// The gradient of `Σ_k Σ d_k·Q_k` with respect to the action (`batch × act_dim`); the
    /// networks' own weight gradients are not computed.
    pub fn action_grad(&self, passes: &[QPass], d: &[Vec<f32>]) -> Vec<f32> {
        let b = passes[0].batch;
        let all: Vec<usize> = (0..self.nets.len()).collect();
        let dxs = each(&all, &|k| self.nets[k].backward(&passes[k].tape, d[k].clone(), b, None, true).unwrap_or_default());
        let (width, o) = (self.nets[0].input_dim(), self.obs_dim);
        let a = width - o;
        let mut out = vec![0.0; b * a];
        for dx in &dxs {
            for r in 0..b {
                out[r * a..(r + 1) * a].iter_mut().zip(&dx[r * width + o..(r + 1) * width]).for_each(|(d, v)| *d += v);
            }
        }
        out
    }

    /// `self ← (1 - tau)·self + tau·online`.
    pub fn polyak(&mut self, online: &Critics, tau: f32) {
        for (t, o) in self.tensors_mut().zip(online.tensors()) {
            for (t, o) in t.iter_mut().zip(o) {
                *t = (1.0 - tau) * *t + tau * o;
            }
        }
    }

    /// `q1`'s tensors, then `q2`'s, ….
    pub fn tensors(&self) -> impl Iterator<Item = &Vec<f32>> {
        self.nets.iter().flat_map(Mlp::tensors)
    }

    pub fn tensors_mut(&mut self) -> impl Iterator<Item = &mut Vec<f32>> {
        self.nets.iter_mut().flat_map(Mlp::tensors_mut)
    }
}

/// [`Critics::value`] from the networks' passes over the same `n` rows.
pub fn value_of(passes: &[QPass], n: usize) -> Vec<f32> {
    match passes {
        [a, b] => a.output().iter().zip(b.output()).map(|(a, b)| a.min(*b)).collect(),
        _ => (0..n).map(|i| passes.iter().map(|p| p.output()[i]).sum::<f32>() / passes.len() as f32).collect(),
    }
}

/// One Q network's pass over a batch.
pub struct QPass {
    tape: Tape,
    batch: usize,
}

impl QPass {
    /// `batch` values.
    pub fn output(&self) -> &[f32] {
        self.tape.output()
    }
}
