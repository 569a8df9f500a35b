//! Layers that own their parameters, with forward passes that record what their hand-written
//! backward passes need. A network's gradient is a network of the same shape ([`Mlp::zeros_like`]).

use super::kernel::{View, matmul};

/// `y = x·Wᵀ + b` with `W` as `[out, in]` (torch.nn.Linear's layout).
#[derive(Clone, Debug, PartialEq)]
pub struct Linear {
    pub(crate) inp: usize,
    pub(crate) out: usize,
    pub(crate) weight: Vec<f32>,
    pub(crate) bias: Vec<f32>,
}

impl Linear {
    /// `None` unless `weight` holds `out × inp` values and `bias` `out`.
    pub(crate) fn new(inp: usize, out: usize, weight: Vec<f32>, bias: Vec<f32>) -> Option<Self> {
        (weight.len() == inp * out && bias.len() == out).then_some(Self { inp, out, weight, bias })
    }

    pub(crate) fn zeros_like(&self) -> Self {
        Self { inp: self.inp, out: self.out, weight: vec![0.0; self.weight.len()], bias: vec![0.0; self.out] }
    }

    /// `batch × out` from `x` (`batch × inp`).
    pub(crate) fn forward(&self, x: &[f32], batch: usize) -> Vec<f32> {
        let mut y = Vec::with_capacity(batch * self.out);
        for _ in 0..batch {
            y.extend_from_slice(&self.bias);
        }
        matmul(&mut y, View::rows(x, batch, self.inp), View::transposed(&self.weight, self.out, self.inp), true);
        y
    }

    /// `grad.weight [+]= dᵀ·x` and `grad.bias += Σ d` for the output gradient `d`; `accumulate`
    /// false overwrites the weight gradient (the bias one always adds into what is there).
    pub(crate) fn add_param_grads(&self, x: &[f32], d: &[f32], batch: usize, grad: &mut Linear, accumulate: bool) {
        matmul(&mut grad.weight, View::transposed(d, batch, self.out), View::rows(x, batch, self.inp), accumulate);
        for row in d.chunks_exact(self.out) {
            for (acc, v) in grad.bias.iter_mut().zip(row) {
                *acc += v;
            }
        }
    }

    /// `dst [+]= d·W`: the input gradient (`batch × inp`).
    pub(crate) fn input_grad(&self, d: &[f32], batch: usize, dst: &mut [f32], accumulate: bool) {
        matmul(dst, View::rows(d, batch, self.out), View::rows(&self.weight, self.out, self.inp), accumulate);
    }

    pub(crate) fn tensors(&self) -> [&Vec<f32>; 2] {
        [&self.weight, &self.bias]
    }

    pub(crate) fn tensors_mut(&mut self) -> [&mut Vec<f32>; 2] {
        [&mut self.weight, &mut self.bias]
    }
}

/// Layer norm over each row's `dim` values, with a learned scale and shift (torch's
/// `nn.LayerNorm`, ε 1e-5): what RLPD and SimbaV2 put after a critic's hidden layers.
#[derive(Clone, Debug, PartialEq)]
pub struct LayerNorm {
    pub(crate) weight: Vec<f32>,
    pub(crate) bias: Vec<f32>,
}

const LN_EPS: f32 = 1e-5;

impl LayerNorm {
    pub(crate) fn new(weight: Vec<f32>, bias: Vec<f32>) -> Option<Self> {
        (weight.len() == bias.len()).then_some(Self { weight, bias })
    }

    fn zeros_like(&self) -> Self {
        Self { weight: vec![0.0; self.weight.len()], bias: vec![0.0; self.bias.len()] }
    }

    /// Normalises `y` in place; returns the normalised values before the affine part and 1/σ
    /// per row, for the backward pass. Written as whole-row passes that vectorise (a push per
    /// value and a serial sum made it cost a tenth of a 256-wide layer's matmul).
    fn forward(&self, y: &mut [f32]) -> (Vec<f32>, Vec<f32>) {
        let f = self.weight.len();
        let mut xhat = vec![0.0; y.len()];
        let mut rstd = vec![0.0; y.len() / f];
        let mut sq = vec![0.0; f];
        for ((row, xrow), r) in y.chunks_exact_mut(f).zip(xhat.chunks_exact_mut(f)).zip(&mut rstd) {
            let mean = super::direct::sum(row) / f as f32;
            xrow.iter_mut().zip(row.iter()).for_each(|(x, v)| *x = v - mean);
            sq.iter_mut().zip(xrow.iter()).for_each(|(s, c)| *s = c * c);
            *r = 1.0 / (super::direct::sum(&sq) / f as f32 + LN_EPS).sqrt();
            let rr = *r;
            for (((v, x), w), b) in row.iter_mut().zip(xrow.iter_mut()).zip(&self.weight).zip(&self.bias) {
                *x *= rr;
                *v = *x * w + b;
            }
        }
        (xhat, rstd)
    }

    /// The gradient at the input from `d` at the output (in place), adding the scale's and
    /// shift's into `grad`.
    fn backward(&self, xhat: &[f32], rstd: &[f32], d: &mut [f32], grad: Option<&mut LayerNorm>) {
        let f = self.weight.len();
        if let Some(g) = grad {
            for (drow, xrow) in d.chunks_exact(f).zip(xhat.chunks_exact(f)) {
                g.weight.iter_mut().zip(drow).zip(xrow).for_each(|((g, d), x)| *g += d * x);
                g.bias.iter_mut().zip(drow).for_each(|(g, d)| *g += d);
            }
        }
        let mut dxh = vec![0.0; f];
        let mut prod = vec![0.0; f];
        for ((drow, xrow), r) in d.chunks_exact_mut(f).zip(xhat.chunks_exact(f)).zip(rstd) {
            dxh.iter_mut().zip(drow.iter()).zip(&self.weight).for_each(|((o, d), w)| *o = d * w);
            prod.iter_mut().zip(&dxh).zip(xrow).for_each(|((p, d), x)| *p = d * x);
            let mean_d = super::direct::sum(&dxh) / f as f32;
            let mean_dx = super::direct::sum(&prod) / f as f32;
            for ((o, d), x) in drow.iter_mut().zip(&dxh).zip(xrow) {
                *o = r * (d - mean_d - x * mean_dx);
            }
        }
    }

    pub(crate) fn tensors(&self) -> [&Vec<f32>; 2] {
        [&self.weight, &self.bias]
    }

    pub(crate) fn tensors_mut(&mut self) -> [&mut Vec<f32>; 2] {
        [&mut self.weight, &mut self.bias]
    }
}

/// Layer inputs and outputs kept for the backward pass; `acts[0]` is the network input.
#[derive(Default)]
pub struct Tape {
    pub(crate) acts: Vec<Vec<f32>>,
    /// Per normed layer: layer norm's normalised values and 1/σ per row.
    norms: Vec<(Vec<f32>, Vec<f32>)>,
}

impl Tape {
    pub fn output(&self) -> &[f32] {
        self.acts.last().map_or(&[], |v| v.as_slice())
    }
}

/// Linear layers with ReLU between them; `relu_last`: after the last one too (a trunk), or a
/// linear output (a Q head). With `norms` (one per hidden layer, or none), layer norm sits
/// between each hidden layer and its ReLU.
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    pub(crate) layers: Vec<Linear>,
    pub(crate) relu_last: bool,
    pub(crate) norms: Vec<LayerNorm>,
}

impl Mlp {
    fn relu_at(&self, layer: usize) -> bool {
        layer + 1 < self.layers.len() || self.relu_last
    }

    pub(crate) fn input_dim(&self) -> usize {
        self.layers.first().map_or(0, |l| l.inp)
    }

    pub(crate) fn output_dim(&self) -> usize {
        self.layers.last().map_or(0, |l| l.out)
    }

    pub(crate) fn zeros_like(&self) -> Self {
        Self {
            layers: self.layers.iter().map(Linear::zeros_like).collect(),
            relu_last: self.relu_last,
            norms: self.norms.iter().map(LayerNorm::zeros_like).collect(),
        }
    }

    /// Runs `x` (`batch × input_dim`) through the network, recording activations in `tape`.
    pub(crate) fn forward(&self, x: Vec<f32>, batch: usize, tape: &mut Tape) {
        tape.acts.clear();
        tape.norms.clear();
        tape.acts.push(x);
        for (l, layer) in self.layers.iter().enumerate() {
            let mut y = layer.forward(&tape.acts[l], batch);
            if let Some(norm) = self.norms.get(l) {
                tape.norms.push(norm.forward(&mut y));
            }
            if self.relu_at(l) {
                y.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            tape.acts.push(y);
        }
    }

    /// Back-propagates `d` (`batch × output_dim`) through the recorded pass. Adds weight
    /// gradients into `grads` when given; returns the input gradient when `want_input`.
    pub(crate) fn backward(
        &self,
        tape: &Tape,
        mut d: Vec<f32>,
        batch: usize,
        mut grads: Option<&mut Mlp>,
        want_input: bool,
    ) -> Option<Vec<f32>> {
        for (l, layer) in self.layers.iter().enumerate().rev() {
            if self.relu_at(l) {
                for (g, &a) in d.iter_mut().zip(&tape.acts[l + 1]) {
                    *g = if a > 0.0 { *g } else { 0.0 };
                }
            }
            if let (Some(norm), Some((xhat, rstd))) = (self.norms.get(l), tape.norms.get(l)) {
                norm.backward(xhat, rstd, &mut d, grads.as_deref_mut().map(|g| &mut g.norms[l]));
            }
            if let Some(g) = grads.as_deref_mut() {
                layer.add_param_grads(&tape.acts[l], &d, batch, &mut g.layers[l], true);
            }
            if l == 0 && !want_input {
                return None;
            }
            let mut dx = vec![0.0; batch * layer.inp];
            layer.input_grad(&d, batch, &mut dx, false);
            d = dx;
        }
        Some(d)
    }

    /// `[w0, b0, (ln0 w, ln0 b,) w1, b1, …]`, the order of [`super::NetSpec::parameters`].
    pub(crate) fn tensors(&self) -> impl Iterator<Item = &Vec<f32>> {
        let norms = &self.norms;
        self.layers
            .iter()
            .enumerate()
            .flat_map(move |(l, layer)| layer.tensors().into_iter().chain(norms.get(l).into_iter().flat_map(LayerNorm::tensors)))
    }

    pub(crate) fn tensors_mut(&mut self) -> impl Iterator<Item = &mut Vec<f32>> {
        let mut norms = self.norms.iter_mut();
        self.layers.iter_mut().flat_map(move |layer| {
            let norm = norms.next();
            layer.tensors_mut().into_iter().chain(norm.into_iter().flat_map(LayerNorm::tensors_mut))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backward_matches_finite_differences() {
        let mut seed = 1u32;
        let mut r = || {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (seed >> 8) as f32 / (1 << 24) as f32 - 0.5
        };
        let w0: Vec<f32> = (0..15).map(|_| r()).collect();
        // Positive first-layer biases keep every unit away from ReLU's kink, where a finite
        // difference is meaningless; the masking is covered by the candle comparisons.
        let b0: Vec<f32> = (0..5).map(|_| r() + 1.0).collect();
        let w1: Vec<f32> = (0..10).map(|_| r()).collect();
        let b1: Vec<f32> = (0..2).map(|_| r()).collect();
        let mut mlp = Mlp {
            layers: vec![Linear::new(3, 5, w0, b0).unwrap(), Linear::new(5, 2, w1, b1).unwrap()],
            relu_last: false,
            norms: vec![],
        };
        let x: Vec<f32> = (0..12).map(|_| r()).collect();
        // loss = sum(out * c) for fixed c
        let c: Vec<f32> = (0..8).map(|_| r()).collect();
        let loss = |mlp: &Mlp, x: &[f32]| -> f64 {
            let mut tape = Tape::default();
            mlp.forward(x.to_vec(), 4, &mut tape);
            tape.output().iter().zip(&c).map(|(a, b)| (*a as f64) * (*b as f64)).sum()
        };
        let mut tape = Tape::default();
        mlp.forward(x.clone(), 4, &mut tape);
        let mut grads = mlp.zeros_like();
        let dx = mlp.backward(&tape, c.clone(), 4, Some(&mut grads), true).unwrap();
        let grad_at = |g: &Mlp, t: usize, i: usize| g.tensors().nth(t).unwrap()[i];
        let h = 1e-3f32;
        for (t, i) in [(0usize, 4usize), (1, 2), (2, 7), (3, 1)] {
            let orig = mlp.tensors().nth(t).unwrap()[i];
            mlp.tensors_mut().nth(t).unwrap()[i] = orig + h;
            let up = loss(&mlp, &x);
            mlp.tensors_mut().nth(t).unwrap()[i] = orig - h;
            let down = loss(&mlp, &x);
            mlp.tensors_mut().nth(t).unwrap()[i] = orig;
            let fd = (up - down) / (2.0 * h as f64);
            let g = grad_at(&grads, t, i);
            assert!((fd - g as f64).abs() < 1e-3, "tensor {t}[{i}]: {fd} vs {g}");
        }
        let mut xp = x.clone();
        xp[5] += h;
        let mut xm = x.clone();
        xm[5] -= h;
        let fd = (loss(&mlp, &xp) - loss(&mlp, &xm)) / (2.0 * h as f64);
        assert!((fd - dx[5] as f64).abs() < 1e-3, "input grad {fd} vs {}", dx[5]);
    }
}
