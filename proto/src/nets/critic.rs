//! The twin Q networks on `concat(obs, action)`, online or target.

use rand::Rng;

use super::io::Weights;
use super::kernel::join;
use super::layers::{Mlp, Tape};
use super::{NetSpec, Result};

/// Which pair of Q networks: the trained ones or their Polyak-averaged targets.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QRole {
    Online,
    Target,
}

impl QRole {
    /// The tensor-name prefixes of the two networks.
    pub fn prefixes(self) -> [&'static str; 2] {
        match self {
            QRole::Online => ["q1", "q2"],
            QRole::Target => ["q1_target", "q2_target"],
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct TwinQ {
    pub(crate) q1: Mlp,
    pub(crate) q2: Mlp,
    obs_dim: usize,
}

/// Rows `[a_row | b_row]` for `batch` rows: the critic input `concat(obs, action)`.
fn concat_rows(a: &[f32], a_cols: usize, b: &[f32], b_cols: usize, batch: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(batch * (a_cols + b_cols));
    for r in 0..batch {
        out.extend_from_slice(&a[r * a_cols..(r + 1) * a_cols]);
        out.extend_from_slice(&b[r * b_cols..(r + 1) * b_cols]);
    }
    out
}

impl TwinQ {
    /// torch.nn.Linear's initialisation, `q1` then `q2`, in [`NetSpec::parameters`] order.
    pub fn init(spec: &NetSpec, rng: &mut impl Rng) -> Result<Self> {
        let mut w = super::init_weights(spec, "q1", rng);
        w.extend(super::init_weights(spec, "q2", rng));
        Self::from_weights(spec, &w, QRole::Online, false)
    }

    /// The pair named `role`'s prefixes in `weights`. `check_finite` as for the policy.
    pub fn from_weights(spec: &NetSpec, weights: &Weights, role: QRole, check_finite: bool) -> Result<Self> {
        spec.validate()?;
        let [p1, p2] = role.prefixes();
        let mlp = |prefix| -> Result<Mlp> {
            Ok(Mlp { layers: super::linears(spec, prefix, weights, check_finite)?, relu_last: false })
        };
        Ok(Self { q1: mlp(p1)?, q2: mlp(p2)?, obs_dim: spec.features() })
    }

    /// Every tensor by name, with `role`'s prefixes.
    pub fn weights(&self, spec: &NetSpec, role: QRole) -> Weights {
        let [p1, p2] = role.prefixes();
        let mut w = super::named(spec, p1, self.q1.tensors());
        w.extend(super::named(spec, p2, self.q2.tensors()));
        w
    }

    pub fn zeros_like(&self) -> Self {
        Self { q1: self.q1.zeros_like(), q2: self.q2.zeros_like(), obs_dim: self.obs_dim }
    }

    /// Both networks on `batch` rows, each on its own core ([`join`]): on layers this small that
    /// beats splitting every matmul across threads.
    pub fn forward(&self, obs: &[f32], action: &[f32], batch: usize) -> (QPass, QPass) {
        let (a, b) = join(|| self.forward_one(&self.q1, obs, action, batch), || self.forward_one(&self.q2, obs, action, batch));
        (a, b)
    }

    fn forward_one(&self, net: &Mlp, obs: &[f32], action: &[f32], batch: usize) -> QPass {
        let o = self.obs_dim;
        let input = concat_rows(obs, o, action, net.input_dim() - o, batch);
        let mut tape = Tape::default();
        net.forward(input, batch, &mut tape);
        QPass { tape, batch }
    }

    /// `min(Q1, Q2)` of `n` rows, the two networks one after the other.
    pub fn q_min(&self, obs: &[f32], action: &[f32], n: usize) -> Vec<f32> {
        let q1 = self.forward_one(&self.q1, obs, action, n);
        let q2 = self.forward_one(&self.q2, obs, action, n);
        q1.output().iter().zip(q2.output()).map(|(a, b)| a.min(*b)).collect()
    }

    /// Each network's pass and backward pass on its own core: `loss_grad` turns one network's
    /// outputs into the gradient of its loss (and whatever else it reports), and the weight
    /// gradients are added into `grads`. For losses where the networks do not interact (a
    /// regression onto fixed targets), one fork instead of two.
    pub fn forward_backward<T: Send>(
        &self,
        obs: &[f32],
        action: &[f32],
        batch: usize,
        loss_grad: impl Fn(&[f32]) -> (Vec<f32>, T) + Sync,
        grads: &mut TwinQ,
    ) -> (T, T) {
        self.fit(obs, action, batch, loss_grad, grads, false).0
    }

    /// As [`TwinQ::forward_backward`], and also the gradient of both losses with respect to
    /// `obs` (`batch × obs_dim`, the two networks' summed): what trains an encoder in front.
    pub fn forward_backward_obs<T: Send>(
        &self,
        obs: &[f32],
        action: &[f32],
        batch: usize,
        loss_grad: impl Fn(&[f32]) -> (Vec<f32>, T) + Sync,
        grads: &mut TwinQ,
    ) -> ((T, T), Vec<f32>) {
        let (out, d_obs) = self.fit(obs, action, batch, loss_grad, grads, true);
        (out, d_obs.unwrap_or_default())
    }

    /// Both networks forward and backward; the obs gradient only when `want_obs` (it costs
    /// the first layer's input-gradient matmul).
    fn fit<T: Send>(
        &self,
        obs: &[f32],
        action: &[f32],
        batch: usize,
        loss_grad: impl Fn(&[f32]) -> (Vec<f32>, T) + Sync,
        grads: &mut TwinQ,
        want_obs: bool,
    ) -> ((T, T), Option<Vec<f32>>) {
        let one = |net: &Mlp, g: &mut Mlp| {
            let pass = self.forward_one(net, obs, action, batch);
            let (d, out) = loss_grad(pass.output());
            let dx = net.backward(&pass.tape, d, batch, Some(g), want_obs);
            (out, dx)
        };
        let (g1, g2) = (&mut grads.q1, &mut grads.q2);
        let ((o1, dx1), (o2, dx2)) = join(|| one(&self.q1, g1), || one(&self.q2, g2));
        let d_obs = match (dx1, dx2) {
            (Some(dx1), Some(dx2)) if want_obs => {
                let (width, o) = (self.q1.input_dim(), self.obs_dim);
                let mut d = Vec::with_capacity(batch * o);
                for r in 0..batch {
                    d.extend((0..o).map(|j| dx1[r * width + j] + dx2[r * width + j]));
                }
                Some(d)
            }
            _ => None,
        };
        ((o1, o2), d_obs)
    }

    /// Adds into `grads` the weight gradients of `Σ d1·Q1 + Σ d2·Q2` (`d`: one per row), the
    /// two networks side by side.
    pub fn backward_params(&self, passes: (&QPass, &QPass), d: (Vec<f32>, Vec<f32>), grads: &mut TwinQ) {
        let (g1, g2) = (&mut grads.q1, &mut grads.q2);
        let b = passes.0.batch;
        join(
            || self.q1.backward(&passes.0.tape, d.0, b, Some(g1), false),
            || self.q2.backward(&passes.1.tape, d.1, b, Some(g2), false),
        );
    }

    /// The gradient of `Σ d1·Q1 + Σ d2·Q2` with respect to the action (`batch × act_dim`); the
    /// networks' own weight gradients are not computed.
    pub fn action_grad(&self, passes: (&QPass, &QPass), d: (Vec<f32>, Vec<f32>)) -> Vec<f32> {
        let b = passes.0.batch;
        let (dx1, dx2) = join(
            || self.q1.backward(&passes.0.tape, d.0, b, None, true).unwrap_or_default(),
            || self.q2.backward(&passes.1.tape, d.1, b, None, true).unwrap_or_default(),
        );
        let (width, o) = (self.q1.input_dim(), self.obs_dim);
        let a = width - o;
        let mut out = Vec::with_capacity(b * a);
        for r in 0..b {
            for j in 0..a {
                let col = r * width + o + j;
                out.push(dx1[col] + dx2[col]);
            }
        }
        out
    }

    /// `self ← (1 - tau)·self + tau·online`.
    pub fn polyak(&mut self, online: &TwinQ, tau: f32) {
        for (t, o) in self.tensors_mut().zip(online.tensors()) {
            for (t, o) in t.iter_mut().zip(o) {
                *t = (1.0 - tau) * *t + tau * o;
            }
        }
    }

    /// `q1`'s tensors, then `q2`'s.
    pub fn tensors(&self) -> impl Iterator<Item = &Vec<f32>> {
        self.q1.tensors().chain(self.q2.tensors())
    }

    pub fn tensors_mut(&mut self) -> impl Iterator<Item = &mut Vec<f32>> {
        self.q1.tensors_mut().chain(self.q2.tensors_mut())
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
