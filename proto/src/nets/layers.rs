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

/// Batch renormalisation (Ioffe 2017) of a layer's input, with a learned scale and shift:
/// CrossQ's critic layer (Bhatt et al. 2024). `mean` and `var` are the running statistics:
/// not trained, but part of the network, since the policy step and the actors' critic-scored
/// choices read the critic through them.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchRenorm {
    pub(crate) weight: Vec<f32>,
    pub(crate) bias: Vec<f32>,
    pub(crate) mean: Vec<f32>,
    pub(crate) var: Vec<f32>,
}

/// CrossQ's (and sb3-contrib's) ε: larger than batch norm's usual 1e-5, which matters for
/// features that are nearly constant over a batch (a critic's action inputs early on).
pub const RENORM_EPS: f32 = 1e-3;

/// Which statistics batch renormalisation normalises by.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum Statistics {
    /// The running ones (evaluation; CrossQ's policy step).
    #[default]
    Running,
    /// The batch's own, differentiated through, corrected towards the running ones by
    /// `r ∈ [1/r_max, r_max]` and `d ∈ [−d_max, d_max]` when `clip` is given (after the
    /// warm-up; before it, plain batch norm).
    Batch { clip: Option<(f32, f32)> },
}

/// One renormalisation's record for the backward pass: the 1/σ that scaled the input, and in
/// batch mode what batch norm's gradient needs.
pub(crate) struct RenormRecord {
    rstd: Vec<f32>,
    batch: Option<BatchRecord>,
}

struct BatchRecord {
    /// `(x − μ_B)/σ_B`; per feature r and d, and the batch's mean and (biased) variance.
    xhat: Vec<f32>,
    r: Vec<f32>,
    d: Vec<f32>,
    mean: Vec<f32>,
    var: Vec<f32>,
}

impl BatchRenorm {
    pub(crate) fn new(weight: Vec<f32>, bias: Vec<f32>, mean: Vec<f32>, var: Vec<f32>) -> Option<Self> {
        let f = weight.len();
        (bias.len() == f && mean.len() == f && var.len() == f).then_some(Self { weight, bias, mean, var })
    }

    fn zeros_like(&self) -> Self {
        let z = vec![0.0; self.weight.len()];
        Self { weight: z.clone(), bias: z.clone(), mean: z.clone(), var: z }
    }

    /// `x` (`rows × features`) normalised and scaled, and its record. Each pass is a whole-row
    /// loop over features with the per-feature factors folded in beforehand, so it vectorises
    /// (a pass per operation, with copies between, cost as much as a 256-wide layer's matmul).
    fn forward(&self, x: &[f32], stats: Statistics) -> (Vec<f32>, RenormRecord) {
        let f = self.weight.len();
        let rows = x.len() / f.max(1);
        let running_rstd: Vec<f32> = self.var.iter().map(|v| 1.0 / (v + RENORM_EPS).sqrt()).collect();
        let mut y = vec![0.0f32; x.len()];
        match stats {
            Statistics::Running => {
                // y = x·a + c with a = γ/σ_run, c = β − μ_run·a.
                let a: Vec<f32> = self.weight.iter().zip(&running_rstd).map(|(w, s)| w * s).collect();
                let c: Vec<f32> = self.bias.iter().zip(&a).zip(&self.mean).map(|((b, a), m)| b - m * a).collect();
                for (yr, xr) in y.chunks_exact_mut(f).zip(x.chunks_exact(f)) {
                    for (((y, x), a), c) in yr.iter_mut().zip(xr).zip(&a).zip(&c) {
                        *y = x * a + c;
                    }
                }
                (y, RenormRecord { rstd: running_rstd, batch: None })
            }
            Statistics::Batch { clip } => {
                let n = rows.max(1) as f32;
                let mut mean = vec![0.0f32; f];
                for xr in x.chunks_exact(f) {
                    mean.iter_mut().zip(xr).for_each(|(m, v)| *m += v);
                }
                mean.iter_mut().for_each(|m| *m /= n);
                let mut xhat = vec![0.0f32; x.len()];
                let mut var = vec![0.0f32; f];
                for (hr, xr) in xhat.chunks_exact_mut(f).zip(x.chunks_exact(f)) {
                    for (((h, x), m), v) in hr.iter_mut().zip(xr).zip(&mean).zip(&mut var) {
                        *h = x - m;
                        *v += *h * *h;
                    }
                }
                var.iter_mut().for_each(|v| *v /= n);
                let rstd: Vec<f32> = var.iter().map(|v| 1.0 / (v + RENORM_EPS).sqrt()).collect();
                let (mut r, mut d) = (vec![1.0f32; f], vec![0.0f32; f]);
                if let Some((r_max, d_max)) = clip {
                    for k in 0..f {
                        // σ_B / σ_run and (μ_B − μ_run) / σ_run, held constant in the gradient.
                        r[k] = (running_rstd[k] / rstd[k]).clamp(1.0 / r_max, r_max);
                        d[k] = ((mean[k] - self.mean[k]) * running_rstd[k]).clamp(-d_max, d_max);
                    }
                }
                // y = x̂·γr + (γd + β).
                let a: Vec<f32> = self.weight.iter().zip(&r).map(|(w, r)| w * r).collect();
                let c: Vec<f32> = self.weight.iter().zip(&d).zip(&self.bias).map(|((w, d), b)| w * d + b).collect();
                for (hr, yr) in xhat.chunks_exact_mut(f).zip(y.chunks_exact_mut(f)) {
                    for ((((h, y), s), a), c) in hr.iter_mut().zip(yr.iter_mut()).zip(&rstd).zip(&a).zip(&c) {
                        *h *= s;
                        *y = *h * a + c;
                    }
                }
                (y, RenormRecord { rstd, batch: Some(BatchRecord { xhat, r, d, mean, var }) })
            }
        }
    }

    /// The gradient at the input `x` from `dy` at the output, adding the scale's and shift's
    /// into `grad`. In batch mode the gradient runs through the batch's statistics (batch
    /// norm's), with r and d constants; in running mode it is a per-feature scale.
    fn backward(&self, rec: &RenormRecord, x: &[f32], dy: &[f32], grad: Option<&mut BatchRenorm>) -> Vec<f32> {
        let f = self.weight.len();
        let rows = dy.len() / f.max(1);
        let mut dx = vec![0.0f32; dy.len()];
        match &rec.batch {
            None => {
                if let Some(g) = grad {
                    for (dr, xr) in dy.chunks_exact(f).zip(x.chunks_exact(f)) {
                        for ((((gw, gb), d), x), (m, s)) in
                            g.weight.iter_mut().zip(g.bias.iter_mut()).zip(dr).zip(xr).zip(self.mean.iter().zip(&rec.rstd))
                        {
                            *gw += d * (x - m) * s;
                            *gb += d;
                        }
                    }
                }
                let a: Vec<f32> = self.weight.iter().zip(&rec.rstd).map(|(w, s)| w * s).collect();
                for (o, dr) in dx.chunks_exact_mut(f).zip(dy.chunks_exact(f)) {
                    o.iter_mut().zip(dr).zip(&a).for_each(|((o, d), a)| *o = d * a);
                }
            }
            Some(b) => {
                let a: Vec<f32> = self.weight.iter().zip(&b.r).map(|(w, r)| w * r).collect();
                // Σ over rows of g = dy·γr and of g·x̂, with the affine part's gradients.
                let (mut mg, mut mgx) = (vec![0.0f32; f], vec![0.0f32; f]);
                let (mut gw, mut gb) = (vec![0.0f32; f], vec![0.0f32; f]);
                for (dr, hr) in dy.chunks_exact(f).zip(b.xhat.chunks_exact(f)) {
                    for ((((((m, mx), gw), gb), d), h), (a, (r, dd))) in mg
                        .iter_mut()
                        .zip(&mut mgx)
                        .zip(&mut gw)
                        .zip(&mut gb)
                        .zip(dr)
                        .zip(hr)
                        .zip(a.iter().zip(b.r.iter().zip(&b.d)))
                    {
                        let g = d * a;
                        *m += g;
                        *mx += g * h;
                        *gw += d * (h * r + dd);
                        *gb += d;
                    }
                }
                if let Some(g) = grad {
                    g.weight.iter_mut().zip(&gw).for_each(|(g, v)| *g += v);
                    g.bias.iter_mut().zip(&gb).for_each(|(g, v)| *g += v);
                }
                let n = rows.max(1) as f32;
                mg.iter_mut().for_each(|m| *m /= n);
                mgx.iter_mut().for_each(|m| *m /= n);
                for ((o, dr), hr) in dx.chunks_exact_mut(f).zip(dy.chunks_exact(f)).zip(b.xhat.chunks_exact(f)) {
                    for (((((o, d), h), a), (m, mx)), s) in
                        o.iter_mut().zip(dr).zip(hr).zip(&a).zip(mg.iter().zip(&mgx)).zip(&rec.rstd)
                    {
                        *o = s * (d * a - m - h * mx);
                    }
                }
            }
        }
        dx
    }

    /// `running ← (1 − momentum)·running + momentum·batch`, from a batch-mode record.
    fn track(&mut self, rec: &RenormRecord, momentum: f32) {
        if let Some(b) = &rec.batch {
            self.mean.iter_mut().zip(&b.mean).for_each(|(m, v)| *m += momentum * (v - *m));
            self.var.iter_mut().zip(&b.var).for_each(|(m, v)| *m += momentum * (v - *m));
        }
    }

    pub(crate) fn tensors(&self) -> [&Vec<f32>; 2] {
        [&self.weight, &self.bias]
    }

    pub(crate) fn tensors_mut(&mut self) -> [&mut Vec<f32>; 2] {
        [&mut self.weight, &mut self.bias]
    }

    pub(crate) fn statistics(&self) -> [&Vec<f32>; 2] {
        [&self.mean, &self.var]
    }
}

/// Layer inputs and outputs kept for the backward pass; `acts[0]` is the network input.
#[derive(Default)]
pub struct Tape {
    pub(crate) acts: Vec<Vec<f32>>,
    /// Per normed layer: layer norm's normalised values and 1/σ per row.
    norms: Vec<(Vec<f32>, Vec<f32>)>,
    /// Per renormalised layer: what its linear layer read, and the renormalisation's record.
    renorms: Vec<(Vec<f32>, RenormRecord)>,
}

impl Tape {
    pub fn output(&self) -> &[f32] {
        self.acts.last().map_or(&[], |v| v.as_slice())
    }
}

/// Linear layers with ReLU between them; `relu_last`: after the last one too (a trunk), or a
/// linear output (a Q head). With `norms` (one per hidden layer, or none), layer norm sits
/// between each hidden layer and its ReLU; with `renorms` (one per layer, or none), batch
/// renormalisation sits in front of every linear layer (CrossQ's critic).
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    pub(crate) layers: Vec<Linear>,
    pub(crate) relu_last: bool,
    pub(crate) norms: Vec<LayerNorm>,
    pub(crate) renorms: Vec<BatchRenorm>,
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
            renorms: self.renorms.iter().map(BatchRenorm::zeros_like).collect(),
        }
    }

    /// Runs `x` (`batch × input_dim`) through the network, recording activations in `tape`;
    /// batch renormalisation, if any, by its running statistics.
    pub(crate) fn forward(&self, x: Vec<f32>, batch: usize, tape: &mut Tape) {
        self.forward_with(x, batch, tape, Statistics::Running);
    }

    /// As [`Mlp::forward`], batch renormalisation by `stats`.
    pub(crate) fn forward_with(&self, x: Vec<f32>, batch: usize, tape: &mut Tape, stats: Statistics) {
        tape.acts.clear();
        tape.norms.clear();
        tape.renorms.clear();
        tape.acts.push(x);
        for (l, layer) in self.layers.iter().enumerate() {
            let mut y = match self.renorms.get(l) {
                Some(bn) => {
                    let (input, rec) = bn.forward(&tape.acts[l], stats);
                    let y = layer.forward(&input, batch);
                    tape.renorms.push((input, rec));
                    y
                }
                None => layer.forward(&tape.acts[l], batch),
            };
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
            let renorm = self.renorms.get(l).zip(tape.renorms.get(l));
            if let Some(g) = grads.as_deref_mut() {
                let input = renorm.map_or(&tape.acts[l], |(_, (input, _))| input);
                layer.add_param_grads(input, &d, batch, &mut g.layers[l], true);
            }
            if l == 0 && !want_input && renorm.is_none() {
                return None;
            }
            let mut dx = vec![0.0; batch * layer.inp];
            layer.input_grad(&d, batch, &mut dx, false);
            if let Some((bn, (_, rec))) = renorm {
                dx = bn.backward(rec, &tape.acts[l], &dx, grads.as_deref_mut().map(|g| &mut g.renorms[l]));
            }
            d = dx;
            if l == 0 && !want_input {
                return None;
            }
        }
        Some(d)
    }

    /// Moves every batch renormalisation's running statistics towards the batch statistics
    /// `tape` recorded (a pass by [`Statistics::Batch`]).
    pub(crate) fn track(&mut self, tape: &Tape, momentum: f32) {
        for (bn, (_, rec)) in self.renorms.iter_mut().zip(&tape.renorms) {
            bn.track(rec, momentum);
        }
    }

    /// The running statistics, `[mean0, var0, mean1, var1, …]` (not trained).
    pub(crate) fn statistics(&self) -> impl Iterator<Item = &Vec<f32>> {
        self.renorms.iter().flat_map(BatchRenorm::statistics)
    }

    /// `[(bn0 w, bn0 b,) w0, b0, (ln0 w, ln0 b,) (bn1 …) w1, b1, …]`, the order of
    /// [`super::NetSpec::parameters`]: the trained tensors only.
    pub(crate) fn tensors(&self) -> impl Iterator<Item = &Vec<f32>> {
        let (norms, renorms) = (&self.norms, &self.renorms);
        self.layers.iter().enumerate().flat_map(move |(l, layer)| {
            let bn = renorms.get(l).into_iter().flat_map(BatchRenorm::tensors);
            bn.chain(layer.tensors()).chain(norms.get(l).into_iter().flat_map(LayerNorm::tensors))
        })
    }

    pub(crate) fn tensors_mut(&mut self) -> impl Iterator<Item = &mut Vec<f32>> {
        let mut norms = self.norms.iter_mut();
        let mut renorms = self.renorms.iter_mut();
        self.layers.iter_mut().flat_map(move |layer| {
            let (norm, bn) = (norms.next(), renorms.next());
            let bn = bn.into_iter().flat_map(BatchRenorm::tensors_mut);
            bn.chain(layer.tensors_mut()).chain(norm.into_iter().flat_map(LayerNorm::tensors_mut))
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
            renorms: vec![],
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
