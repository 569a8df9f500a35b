//! The image encoder of pixel observations (SAC-AE / DrQ's architecture): 3×3 convolutions, the
//! first with stride 2 (or the first few: a lighter encoder), ReLU after each, then a linear
//! layer, layer norm and tanh. Layouts are PyTorch's (`[batch, channels, height, width]` inputs,
//! `[out, in, k, k]` kernels), so weight files load there too. Every convolution runs on
//! [`super::lanes`]'s kernels where those apply (filters a multiple of 8, AVX2); elsewhere the
//! stride-1 ones on the direct kernels of [`super::direct`] and the strided ones on im2col + gemm.

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::io::{Array, Weights, take};
use rayon::prelude::*;

use super::direct::{GradAcc, Grid, Packed, correlate, sum, weight_grad};
use super::kernel::{View, matmul, serial};
use super::lanes::{self, Lanes, Layout, OutLayout, Padded, Stride};
use super::layers::Linear;
use super::pool::{buffer, recycle};
use super::winograd::{self, Then, Wino};
use super::{NetError, Result};

/// The shapes of an encoder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EncoderSpec {
    /// Input channels (3 per stacked RGB frame).
    pub channels: usize,
    pub height: usize,
    pub width: usize,
    /// Filters of every convolution (DrQ: 32).
    pub filters: usize,
    /// Convolutions (DrQ: 4).
    pub layers: usize,
    /// The first this many convolutions have stride 2, the rest stride 1 (DrQ: 1; 2 is the
    /// lighter encoder of issue 30: at 64×64 a quarter of DrQ's convolution work and a fifth of
    /// its linear layer). Files from before it have DrQ's.
    #[serde(default = "one")]
    pub strided: usize,
    /// Output features (DrQ: 50).
    pub features: usize,
}

const KERNEL: usize = 3;

fn one() -> usize {
    1
}
/// Tensor-name prefixes of the encoder and of its target copy.
pub const ONLINE: &str = "encoder";
pub const TARGET: &str = "encoder_target";
const LN_EPS: f32 = 1e-5;

impl EncoderSpec {
    /// Convolution `layer`'s stride.
    pub fn stride(&self, layer: usize) -> usize {
        if layer < self.strided { 2 } else { 1 }
    }

    /// `(height, width)` after convolution `layer` (0-based).
    fn spatial(&self, layer: usize) -> (usize, usize) {
        let (mut h, mut w) = (self.height, self.width);
        for l in 0..=layer {
            let s = self.stride(l);
            h = (h.saturating_sub(KERNEL)) / s + 1;
            w = (w.saturating_sub(KERNEL)) / s + 1;
        }
        (h, w)
    }

    /// Values per image after the last convolution.
    pub fn flat(&self) -> usize {
        let (h, w) = self.spatial(self.layers - 1);
        self.filters * h * w
    }

    pub fn validate(&self) -> Result<()> {
        let sizes = [self.channels, self.height, self.width, self.filters, self.layers, self.features];
        if sizes.contains(&0) {
            return Err(NetError::Spec(format!("encoder sizes must all be at least 1, got {self:?}")));
        }
        if !(1..=self.layers).contains(&self.strided) {
            return Err(NetError::Spec(format!(
                "encoder strided convolutions must be 1 to its {} layers, got {}",
                self.layers, self.strided
            )));
        }
        // Bounds well above any real encoder, so that a spec from a file or the network cannot
        // overflow the shape arithmetic or ask for an absurd allocation before its tensors are
        // checked.
        let limits = [("channels", self.channels, 64), ("height", self.height, 2048), ("width", self.width, 2048)];
        let limits = limits.into_iter().chain([
            ("filters", self.filters, 1024),
            ("layers", self.layers, 16),
            ("features", self.features, 4096),
        ]);
        for (name, v, max) in limits {
            if v > max {
                return Err(NetError::Spec(format!("encoder {name} {v} is above {max}")));
            }
        }
        // Each convolution needs a full kernel's worth of input.
        let (mut h, mut w) = (self.height, self.width);
        for l in 0..self.layers {
            if h < KERNEL || w < KERNEL {
                return Err(NetError::Spec(format!("a {}×{} image is too small for convolution {l}", self.height, self.width)));
            }
            let s = self.stride(l);
            (h, w) = ((h - KERNEL) / s + 1, (w - KERNEL) / s + 1);
        }
        Ok(())
    }

    /// Values of one observation: a `height × width × channels` picture.
    pub fn input_len(&self) -> usize {
        self.channels * self.height * self.width
    }

    /// `(name, shape, fan_in)` of every parameter, in the order [`Encoder::tensors`] gives them.
    pub fn parameters(&self) -> Vec<(String, Vec<usize>, usize)> {
        self.parameters_named(ONLINE)
    }

    /// As [`EncoderSpec::parameters`], under `prefix` (`encoder`, or `encoder_target` for the
    /// critics' Polyak-averaged copy).
    pub fn parameters_named(&self, prefix: &str) -> Vec<(String, Vec<usize>, usize)> {
        let mut out = Vec::new();
        let mut cin = self.channels;
        for i in 0..self.layers {
            let fan_in = cin * KERNEL * KERNEL;
            out.push((format!("{prefix}.conv{i}.weight"), vec![self.filters, cin, KERNEL, KERNEL], fan_in));
            out.push((format!("{prefix}.conv{i}.bias"), vec![self.filters], fan_in));
            cin = self.filters;
        }
        out.push((format!("{prefix}.fc.weight"), vec![self.features, self.flat()], self.flat()));
        out.push((format!("{prefix}.fc.bias"), vec![self.features], self.flat()));
        out.push((format!("{prefix}.ln.weight"), vec![self.features], 0));
        out.push((format!("{prefix}.ln.bias"), vec![self.features], 0));
        out
    }
}

/// Whether `v` can be a picture's value: a whole number in 0–255, which a byte holds exactly
/// (replays and the clusterer keep pictures as bytes, and refuse anything else).
pub fn is_pixel(v: f32) -> bool {
    (0.0..=255.0).contains(&v) && v.fract() == 0.0
}

/// The encoder's input from `batch` picture observations as envs give them — rows of
/// `height × width × channels` values in 0–255, channels last (the lane-change camera, the SVL
/// Simulator's) — as PyTorch lays images out: channels first, scaled to [0, 1].
pub fn pixels_to_input(spec: &EncoderSpec, obs: &[f32], batch: usize) -> Vec<f32> {
    let (c, hw) = (spec.channels, spec.height * spec.width);
    // A pooled buffer keeps old values: the pictures `obs` holds are written below, the rest of
    // the batch (none, from any caller today) is zeroed rather than left stale or panicking.
    let mut out = buffer(batch * c * hw);
    out[(obs.len() / (c * hw)).min(batch) * c * hw..].fill(0.0);
    out.par_chunks_exact_mut(c * hw).zip(obs.par_chunks_exact(c * hw)).take(batch).for_each(|(dst, img)| {
        for (p, px) in img.chunks_exact(c).enumerate() {
            for (ch, v) in px.iter().enumerate() {
                dst[ch * hw + p] = v * (1.0 / 255.0);
            }
        }
    });
    out
}

/// A 3×3 convolution without padding.
#[derive(Clone, Debug, PartialEq)]
struct Conv2d {
    cin: usize,
    cout: usize,
    stride: usize,
    /// `[cout, cin·k·k]`
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl Conv2d {
    fn patch(&self) -> usize {
        self.cin * KERNEL * KERNEL
    }

    fn out_hw(&self, h: usize, w: usize) -> (usize, usize) {
        ((h - KERNEL) / self.stride + 1, (w - KERNEL) / self.stride + 1)
    }

    /// The patches of `images` as columns, image after image: `[cin·k·k, images·oh·ow]` into
    /// `b.cols` (every value overwritten, so the buffer is only sized, never cleared).
    fn im2col(&self, x: &[f32], images: usize, h: usize, w: usize, b: &mut Cols) {
        let (oh, ow) = self.out_hw(h, w);
        let (n, width) = (oh * ow, images * oh * ow);
        b.cols.resize(self.patch() * width, 0.0);
        let half = w.div_ceil(2);
        for (i, img) in x.chunks_exact(self.cin * h * w).take(images).enumerate() {
            for c in 0..self.cin {
                let plane = &img[c * h * w..(c + 1) * h * w];
                // Stride 2 reads every other column: each plane's rows are split once into
                // their even and odd columns, so that every tap's row is one contiguous copy (a
                // gather per tap was a fifth of a lighter encoder's update).
                if self.stride == 2 {
                    split_columns(plane, w, &mut b.split);
                }
                for ki in 0..KERNEL {
                    for kj in 0..KERNEL {
                        let at = ((c * KERNEL + ki) * KERNEL + kj) * width + i * n;
                        for (oy, out) in b.cols[at..at + n].chunks_exact_mut(ow).enumerate() {
                            let y = oy * self.stride + ki;
                            // Strides are 1 or 2 ([`EncoderSpec::stride`]); with 2, column
                            // 2·ox + kj is at even ox, odd ox, even ox + 1 of the split row.
                            let src = match self.stride {
                                1 => &plane[y * w + kj..][..ow],
                                _ => &b.split[y * w + [0, half, 0][kj] + kj / 2..][..ow],
                            };
                            out.copy_from_slice(src);
                        }
                    }
                }
            }
        }
    }

    /// A strided layer on a chunk of `images` (`[cin, h, w]` each) → `out` (`[cout, oh, ow]`
    /// each, after ReLU): im2col and one matmul. The first has 3 input channels and a twentieth
    /// of DrQ's work, too few channels for the direct kernels to pay; a strided layer after it
    /// reads a quarter of the positions the direct kernels are laid out for (measured: over the
    /// four phases of its input, the direct kernels were 4 % slower, commit 7b42340a).
    fn forward_im2col(&self, x: &[f32], images: usize, h: usize, w: usize, b: &mut Cols, out: &mut [f32]) {
        let (oh, ow) = self.out_hw(h, w);
        let (n, p) = (oh * ow, self.patch());
        self.im2col(x, images, h, w, b);
        // Overwritten by the matmul: sized, not cleared.
        b.prod.resize(self.cout * images * n, 0.0);
        matmul(&mut b.prod, View::rows(&self.weight, self.cout, p), View::rows(&b.cols, p, images * n), false);
        for i in 0..images {
            for co in 0..self.cout {
                let (src, bias) = (&b.prod[co * images * n + i * n..][..n], self.bias[co]);
                out[(i * self.cout + co) * n..][..n].iter_mut().zip(src).for_each(|(d, s)| *d = (s + bias).max(0.0));
            }
        }
    }

    /// The weight and bias gradients of [`Conv2d::forward_im2col`] on the same chunk, for the
    /// output gradient `dy` (`[cout, oh, ow]` per image), added into `dw`, `db`; with `dx`, also
    /// the input gradient (`[cin, h, w]` per image, overwritten).
    #[allow(clippy::too_many_arguments)]
    fn backward_im2col(
        &self,
        x: &[f32],
        images: usize,
        h: usize,
        w: usize,
        dy: &[f32],
        b: &mut Cols,
        dw: &mut [f32],
        db: &mut [f32],
        dx: Option<&mut [f32]>,
    ) {
        let (oh, ow) = self.out_hw(h, w);
        let (n, p, width) = (oh * ow, self.patch(), images * oh * ow);
        self.im2col(x, images, h, w, b);
        // The output gradient as `[cout, images·n]`, the layout of the columns (every value
        // written below).
        b.prod.resize(self.cout * width, 0.0);
        for i in 0..images {
            for co in 0..self.cout {
                let src = &dy[(i * self.cout + co) * n..][..n];
                b.prod[co * width + i * n..][..n].copy_from_slice(src);
                db[co] += sum(src);
            }
        }
        let d = &b.prod;
        matmul(dw, View::rows(d, self.cout, width), View::transposed(&b.cols, p, width), true);
        let Some(dx) = dx else { return };
        // The columns' gradient, then each back to the pixel it was read from (col2im). With
        // stride 2, into the split layout of [`Conv2d::im2col`] (each tap's row one contiguous
        // add), interleaved back once per plane.
        matmul(&mut b.cols, View::transposed(&self.weight, self.cout, p), View::rows(d, self.cout, width), false);
        let half = w.div_ceil(2);
        for (i, img) in dx.chunks_exact_mut(self.cin * h * w).take(images).enumerate() {
            for c in 0..self.cin {
                let plane = &mut img[c * h * w..(c + 1) * h * w];
                let acc: &mut [f32] = match self.stride {
                    1 => plane,
                    _ => {
                        b.split.resize(h * w, 0.0);
                        &mut b.split[..h * w]
                    }
                };
                acc.fill(0.0);
                for ki in 0..KERNEL {
                    for kj in 0..KERNEL {
                        let row = ((c * KERNEL + ki) * KERNEL + kj) * width + i * n;
                        let src = &b.cols[row..row + n];
                        for (oy, part) in src.chunks_exact(ow).enumerate() {
                            let y = oy * self.stride + ki;
                            let at = match self.stride {
                                1 => y * w + kj,
                                _ => y * w + [0, half, 0][kj] + kj / 2,
                            };
                            acc[at..][..ow].iter_mut().zip(part).for_each(|(d, v)| *d += v);
                        }
                    }
                }
                if self.stride == 2 {
                    merge_columns(&b.split, w, plane);
                }
            }
        }
    }
}

/// Buffers of the im2col layers, kept per thread: the columns, one plane split into its rows'
/// even and odd columns, and the matmul's `[cout, images·n]` product.
#[derive(Default)]
struct Cols {
    cols: Vec<f32>,
    split: Vec<f32>,
    prod: Vec<f32>,
}

/// Each `w`-wide row of `plane` as its even columns, then its odd ones, into `dst`.
fn split_columns(plane: &[f32], w: usize, dst: &mut Vec<f32>) {
    let half = w.div_ceil(2);
    dst.resize(plane.len(), 0.0);
    for (row, out) in plane.chunks_exact(w).zip(dst.chunks_exact_mut(w)) {
        let (even, odd) = out.split_at_mut(half);
        for ((e, o), pair) in even.iter_mut().zip(odd.iter_mut()).zip(row.chunks_exact(2)) {
            (*e, *o) = (pair[0], pair[1]);
        }
        if w % 2 == 1 {
            even[half - 1] = row[w - 1];
        }
    }
}

/// The inverse of [`split_columns`]: `split`'s rows interleaved back into `plane`.
fn merge_columns(split: &[f32], w: usize, plane: &mut [f32]) {
    let half = w.div_ceil(2);
    for (row, out) in split.chunks_exact(w).zip(plane.chunks_exact_mut(w)) {
        let (even, odd) = row.split_at(half);
        for ((pair, &e), &o) in out.chunks_exact_mut(2).zip(even).zip(odd) {
            (pair[0], pair[1]) = (e, o);
        }
        if w % 2 == 1 {
            out[w - 1] = even[half - 1];
        }
    }
}

/// Images per parallel piece of the encoder: each piece runs its images through every layer,
/// so a piece's working set stays in the core's cache, and pieces enough to share the cores.
/// Fixed, so that the sums come out the same whatever the thread count.
const CHUNK: usize = 8;

/// Where layer `l` reads and writes: its input's and output's size, and values per image.
#[derive(Clone, Copy, Debug)]
struct Geo {
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    img_in: usize,
    img_out: usize,
}

/// The output gradient of a stride-1 layer in the two layouts its backward pass reads: on its
/// input's wide grid (zero past the output's columns) for the weight gradient, and padded by
/// 2 on every side for the input gradient.
#[derive(Default)]
struct GradForms {
    wide: Vec<f32>,
    wplane: usize,
    wpitch: usize,
    padded: Vec<f32>,
    pplane: usize,
    ppitch: usize,
}

impl GradForms {
    /// For a layer of `cout` channels over `g`. Zeroed when the shape changes; otherwise kept,
    /// since every image writes the same positions and the ones between (the wide grid's extra
    /// columns, the padding) stay zero.
    fn reset(&mut self, cout: usize, g: Geo) {
        let wplane = Grid::compact(g.h, g.w).wide_len().next_multiple_of(8);
        let (ppitch, pplane) = (g.ow + 4, (g.oh + 4) * (g.ow + 4));
        if (self.wplane, self.wpitch, self.ppitch, self.pplane) == (wplane, g.w, ppitch, pplane)
            && self.wide.len() == cout * wplane
            && self.padded.len() == cout * pplane
        {
            return;
        }
        (self.wplane, self.wpitch, self.ppitch, self.pplane) = (wplane, g.w, ppitch, pplane);
        for (buf, len) in [(&mut self.wide, cout * wplane), (&mut self.padded, cout * pplane)] {
            buf.clear();
            buf.resize(len, 0.0);
        }
    }

    /// Output gradient values of channel `c`, row `y`, from column `x`.
    fn put(&mut self, c: usize, y: usize, x: usize, g: &[f32]) {
        self.wide[c * self.wplane + y * self.wpitch + x..][..g.len()].copy_from_slice(g);
        self.padded[c * self.pplane + (y + 2) * self.ppitch + x + 2..][..g.len()].copy_from_slice(g);
    }

    fn padded_grid(&self, g: Geo) -> Grid {
        Grid::compact(g.oh + 4, g.ow + 4)
    }
}

/// Buffers a worker thread keeps between chunks and calls, so that a pass does not fault in
/// fresh pages for every chunk.
#[derive(Default)]
struct Scratch {
    cols: Cols,
    /// Activations of one chunk, per layer, when the pass keeps none.
    acts: Vec<Vec<f32>>,
    /// Per layer, so that each keeps its shape between images.
    forms: Vec<GradForms>,
    /// Weight-gradient sums of the stride-1 layers.
    accs: Vec<GradAcc>,
    /// The output gradient of the last strided layer, then of each one below it, for the
    /// chunk's images.
    dy: Vec<f32>,
    dx: Vec<f32>,
    masked: Vec<f32>,
    /// The lane kernels' output gradients and weight-gradient sums, per strided layer.
    pads: Vec<Padded>,
    dwt: Vec<Vec<f32>>,
    /// The Winograd layers' weight-gradient sums, in its transform domain.
    du: Vec<Vec<f32>>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

fn with_scratch<R>(f: impl FnOnce(&mut Scratch) -> R) -> R {
    let mut s = SCRATCH.with(|c| c.take());
    let out = f(&mut s);
    SCRATCH.with(|c| c.replace(s));
    out
}

/// `dst = g` where the ReLU output `a` is positive, else 0.
fn relu_grad(dst: &mut Vec<f32>, g: &[f32], a: &[f32]) {
    dst.clear();
    dst.extend(g.iter().zip(a).map(|(&g, &a)| if a > 0.0 { g } else { 0.0 }));
}

/// Per chunk of images: each layer's weight and bias gradient.
type ChunkGrads = Vec<(Vec<f32>, Vec<f32>)>;

/// What a pass keeps for the backward pass.
pub struct EncoderPass {
    /// The first convolution's input (the later ones read `acts`), and every convolution's
    /// output after ReLU.
    input: Vec<f32>,
    acts: Vec<Vec<f32>>,
    /// Layer norm's normalised input and 1/σ per row.
    xhat: Vec<f32>,
    rstd: Vec<f32>,
    /// `batch × features`, in (-1, 1).
    pub features: Vec<f32>,
    batch: usize,
}

impl Drop for EncoderPass {
    fn drop(&mut self) {
        recycle(std::mem::take(&mut self.input));
        self.acts.drain(..).for_each(recycle);
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Encoder {
    spec: EncoderSpec,
    convs: Vec<Conv2d>,
    fc: Linear,
    ln_weight: Vec<f32>,
    ln_bias: Vec<f32>,
}

impl Encoder {
    /// torch's default initialisation (uniform ±1/√fan_in; layer norm 1 and 0).
    pub fn init(spec: &EncoderSpec, rng: &mut impl Rng) -> Result<Self> {
        spec.validate()?;
        let mut w = Weights::new();
        for (name, shape, fan_in) in spec.parameters() {
            let n: usize = shape.iter().product();
            let data = match name.as_str() {
                "encoder.ln.weight" => vec![1.0; n],
                "encoder.ln.bias" => vec![0.0; n],
                _ => {
                    let bound = 1.0 / (fan_in as f64).sqrt();
                    (0..n).map(|_| rng.random_range(-bound..bound) as f32).collect()
                }
            };
            w.insert(name, Array { shape, data });
        }
        Self::from_weights(spec, &w, false)
    }

    pub fn from_weights(spec: &EncoderSpec, weights: &Weights, check_finite: bool) -> Result<Self> {
        Self::from_weights_named(spec, weights, ONLINE, check_finite)
    }

    /// The encoder whose tensors carry `prefix` in `weights`.
    pub fn from_weights_named(spec: &EncoderSpec, weights: &Weights, prefix: &str, check_finite: bool) -> Result<Self> {
        spec.validate()?;
        let params = spec.parameters_named(prefix);
        let get = |i: usize| -> Result<Vec<f32>> { Ok(take(weights, &params[i].0, &params[i].1, check_finite)?.data.clone()) };
        let mut convs = Vec::with_capacity(spec.layers);
        let mut cin = spec.channels;
        for l in 0..spec.layers {
            let stride = spec.stride(l);
            convs.push(Conv2d { cin, cout: spec.filters, stride, weight: get(2 * l)?, bias: get(2 * l + 1)? });
            cin = spec.filters;
        }
        let k = 2 * spec.layers;
        let fc = Linear::new(spec.flat(), spec.features, get(k)?, get(k + 1)?)
            .ok_or_else(|| NetError::Spec("encoder.fc does not fit its shape".into()))?;
        Ok(Self { spec: spec.clone(), convs, fc, ln_weight: get(k + 2)?, ln_bias: get(k + 3)? })
    }

    pub fn spec(&self) -> &EncoderSpec {
        &self.spec
    }

    /// Every tensor by its name in [`EncoderSpec::parameters`].
    pub fn weights(&self) -> Weights {
        self.weights_named(ONLINE)
    }

    /// Every tensor by its name in [`EncoderSpec::parameters_named`]`(prefix)`.
    pub fn weights_named(&self, prefix: &str) -> Weights {
        self.spec
            .parameters_named(prefix)
            .into_iter()
            .zip(self.tensors())
            .map(|((name, shape, _), data)| (name, Array { shape, data: data.clone() }))
            .collect()
    }

    pub fn zeros_like(&self) -> Self {
        let mut z = self.clone();
        z.tensors_mut().for_each(|t| t.iter_mut().for_each(|v| *v = 0.0));
        z
    }

    /// `self ← (1 - tau)·self + tau·online`.
    pub fn polyak(&mut self, online: &Encoder, tau: f32) {
        for (t, o) in self.tensors_mut().zip(online.tensors()) {
            for (t, o) in t.iter_mut().zip(o) {
                *t = (1.0 - tau) * *t + tau * o;
            }
        }
    }

    /// Features of `batch` observations as envs give them (pixels: see [`pixels_to_input`]).
    pub fn encode(&self, obs: &[f32], batch: usize) -> Vec<f32> {
        let images = pixels_to_input(&self.spec, obs, batch);
        let features = self.encode_images(&images, batch);
        recycle(images);
        features
    }

    /// Features of `batch` images (as [`Encoder::forward`] takes them), keeping nothing for a
    /// backward pass.
    pub fn encode_images(&self, images: &[f32], batch: usize) -> Vec<f32> {
        self.run(images, batch, false).3
    }

    /// `batch` images (`[channels, height, width]` each, scaled to [0, 1]: what
    /// [`pixels_to_input`] makes of an observation) → features, and what the backward pass needs.
    pub fn forward(&self, images: Vec<f32>, batch: usize) -> EncoderPass {
        let (acts, xhat, rstd, features) = self.run(&images, batch, true);
        EncoderPass { input: images, acts, xhat, rstd, features, batch }
    }

    fn geometry(&self) -> Vec<Geo> {
        let (mut h, mut w) = (self.spec.height, self.spec.width);
        self.convs
            .iter()
            .map(|c| {
                let (oh, ow) = c.out_hw(h, w);
                let g = Geo { h, w, oh, ow, img_in: c.cin * h * w, img_out: c.cout * oh * ow };
                (h, w) = (oh, ow);
                g
            })
            .collect()
    }

    /// Every layer's kernel for [`lanes`]'s lane kernels, where they run: AVX2 and whole
    /// vectors of filters. They beat im2col + gemm and the direct kernels' tiles on whole update
    /// pairs of both encoders (Zen 3, docs/benchmarks.md: −11 % the lighter one's, −9 % DrQ's),
    /// so every layer runs on them; elsewhere the encoder stays on im2col and the direct kernels.
    /// The outputs of every layer but the last are then channels-last, and the last one's the
    /// channel planes the linear layer reads.
    fn lanes(&self) -> Option<Vec<Lanes>> {
        let ok = self.convs.iter().enumerate().all(|(l, c)| lanes::available(c.cout, (l > 0).then_some(c.cin)));
        ok.then(|| {
            // `EncoderSpec::validate` allows strides of 1 and 2 only.
            let stride = |c: &Conv2d| Stride::of(c.stride).unwrap_or_else(|| unreachable!("a layer of stride {}", c.stride));
            self.convs.iter().map(|c| Lanes::new(&c.weight, c.cout, c.cin, stride(c))).collect()
        })
    }

    /// Per layer, its kernel for [`winograd`]'s F(2×2, 3×3) where that runs: the stride-1
    /// layers on the lane kernels past the first (their inputs and output gradients are
    /// channels-last), their weight gradients too. With 16 multiplies for every 36 they beat
    /// the lane kernels on whole update pairs (docs/benchmarks.md "Winograd"). `grad`: the
    /// input gradient's kernel, else the forward's.
    fn winograd(&self, lanes: Option<&[Lanes]>, grad: bool) -> Vec<Option<Wino>> {
        #[cfg(test)]
        let lanes = lanes.filter(|_| !tests::LANES_ONLY.get());
        let on = |l: usize, c: &Conv2d| lanes.is_some() && l > 0 && c.stride == 1 && winograd::available(c.cin, c.cout);
        self.convs
            .iter()
            .enumerate()
            .map(|(l, c)| {
                on(l, c).then(|| match grad {
                    false => Wino::forward(&c.weight, c.cout, c.cin),
                    true => Wino::input_grad(&c.weight, c.cout, c.cin),
                })
            })
            .collect()
    }

    /// Every convolution's output after ReLU (when `keep`, else none), layer norm's normalised
    /// input and 1/σ per row, and the features.
    fn run(&self, images: &[f32], batch: usize, keep: bool) -> (Vec<Vec<f32>>, Vec<f32>, Vec<f32>, Vec<f32>) {
        let geo = self.geometry();
        let lanes = self.lanes();
        let winos = self.winograd(lanes.as_deref(), false);
        // The layers before the direct kernels' (all of them on the lane kernels), and the
        // direct kernels' packed weights, `packed[l - n_lead]` for layer `l`.
        let n_lead = lanes.as_ref().map_or(self.spec.strided, Vec::len);
        let packed: Vec<Packed> = self.convs[n_lead..].iter().map(|c| Packed::forward(&c.weight, c.cout, c.cin)).collect();
        let f = self.spec.features;
        let chunks = batch.div_ceil(CHUNK);
        // The last layer's output is always held for the whole batch: the linear layer after it
        // runs as one matmul over the batch (per chunk its 8 rows are too few for gemm).
        let last = geo.len() - 1;
        // Every value of every kept activation is written below.
        let mut acts: Vec<Vec<f32>> =
            geo.iter().enumerate().map(|(l, g)| buffer(if keep || l == last { batch * g.img_out } else { 0 })).collect();
        let mut kept: Vec<Vec<&mut [f32]>> = (0..chunks).map(|_| Vec::new()).collect();
        for (a, g) in acts.iter_mut().zip(&geo) {
            for (c, piece) in a.chunks_mut(CHUNK * g.img_out).enumerate() {
                kept[c].push(piece);
            }
        }
        kept.into_par_iter().enumerate().for_each(|(c, mut kept)| {
            serial(|| {
                with_scratch(|s| {
                    let (first, n) = (c * CHUNK, CHUNK.min(batch - c * CHUNK));
                    // Without `keep`, every layer but the last writes this thread's buffers.
                    let mut outs: Vec<&mut [f32]> = match keep {
                        true => std::mem::take(&mut kept),
                        false => {
                            s.acts.resize_with(last, Vec::new);
                            for (a, g) in s.acts.iter_mut().zip(&geo) {
                                a.resize(n * g.img_out, 0.0);
                            }
                            // The last layer's piece is always held (a spec has a layer).
                            let top = kept.pop();
                            s.acts.iter_mut().map(|a| a.as_mut_slice()).chain(top).collect()
                        }
                    };
                    let x = &images[first * geo[0].img_in..(first + n) * geo[0].img_in];
                    if let Some(lanes) = &lanes {
                        for (l, (k, conv)) in lanes.iter().zip(&self.convs).enumerate() {
                            let g = geo[l];
                            let (prev, rest) = outs.split_at_mut(l);
                            let (input, lin) = match l {
                                0 => (x, Layout::planes(g.h, g.w)),
                                _ => (&prev[l - 1][..], Layout::channels_last(g.w, conv.cin)),
                            };
                            // The last layer feeds the linear layer's planes.
                            let layout = if l + 1 == n_lead { OutLayout::Planes } else { OutLayout::ChannelsLast };
                            for i in 0..n {
                                let (xi, yi) = (&input[i * g.img_in..][..g.img_in], &mut rest[0][i * g.img_out..][..g.img_out]);
                                match &winos[l] {
                                    Some(wk) => {
                                        winograd::correlate(wk, xi, lin.y, g.oh, g.ow, Then::BiasRelu(&conv.bias), yi, layout)
                                    }
                                    None => lanes::forward(k, &conv.bias, xi, lin, g.h, g.w, yi, layout),
                                }
                            }
                        }
                    } else {
                        self.convs[0].forward_im2col(x, n, geo[0].h, geo[0].w, &mut s.cols, &mut outs[0][..]);
                        for l in 1..self.spec.strided {
                            let (prev, rest) = outs.split_at_mut(l);
                            self.convs[l].forward_im2col(&prev[l - 1][..], n, geo[l].h, geo[l].w, &mut s.cols, &mut rest[0][..]);
                        }
                    }
                    for l in n_lead..geo.len() {
                        let (g, conv, k) = (geo[l], &self.convs[l], &packed[l - n_lead]);
                        let (prev, rest) = outs.split_at_mut(l);
                        let (prev, out) = (&prev[l - 1], &mut rest[0]);
                        for i in 0..n {
                            let yi = &mut out[i * g.img_out..][..g.img_out];
                            let on = g.oh * g.ow;
                            correlate(&prev[i * g.img_in..][..g.img_in], Grid::compact(g.h, g.w), k, |o, oy, ox, v| {
                                let b = conv.bias[o];
                                let dst = &mut yi[o * on + oy * g.ow + ox..][..v.len()];
                                dst.iter_mut().zip(v).for_each(|(d, s)| *d = (s + b).max(0.0));
                            });
                        }
                    }
                })
            })
        });
        let z = self.fc.forward(&acts[last], batch);
        if !keep {
            acts.drain(..).for_each(recycle);
        }
        let (mut xhat, mut rstd, mut features) =
            (Vec::with_capacity(z.len()), Vec::with_capacity(batch), Vec::with_capacity(z.len()));
        for row in z.chunks_exact(f) {
            let mean = row.iter().sum::<f32>() / f as f32;
            let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / f as f32;
            let r = 1.0 / (var + LN_EPS).sqrt();
            rstd.push(r);
            for (j, v) in row.iter().enumerate() {
                let xh = (v - mean) * r;
                xhat.push(xh);
                features.push((xh * self.ln_weight[j] + self.ln_bias[j]).tanh());
            }
        }
        (acts, xhat, rstd, features)
    }

    /// Adds into `grads` the gradient of `Σ d·features` over `pass`'s batch.
    pub fn backward(&self, pass: &EncoderPass, d: &[f32], grads: &mut Encoder) {
        let (f, b) = (self.spec.features, pass.batch);
        // Through tanh and layer norm's affine part.
        let mut dz = vec![0.0; b * f];
        for r in 0..b {
            let (mut mean_dxh, mut mean_dxh_xh) = (0.0f32, 0.0f32);
            let mut dxh = vec![0.0; f];
            for j in 0..f {
                let k = r * f + j;
                let t = pass.features[k];
                let dpre = d[k] * (1.0 - t * t);
                grads.ln_weight[j] += dpre * pass.xhat[k];
                grads.ln_bias[j] += dpre;
                dxh[j] = dpre * self.ln_weight[j];
                mean_dxh += dxh[j];
                mean_dxh_xh += dxh[j] * pass.xhat[k];
            }
            (mean_dxh, mean_dxh_xh) = (mean_dxh / f as f32, mean_dxh_xh / f as f32);
            for j in 0..f {
                let k = r * f + j;
                dz[k] = pass.rstd[r] * (dxh[j] - mean_dxh - pass.xhat[k] * mean_dxh_xh);
            }
        }
        let last = pass.acts.last().map_or(&[][..], |v| v.as_slice());
        self.fc.add_param_grads(last, &dz, b, &mut grads.fc, true);
        let geo = self.geometry();
        let lanes = self.lanes();
        let winos = self.winograd(lanes.as_deref(), true);
        // As in the forward pass: `flipped[l - n_lead]` for layer `l` on the direct kernels.
        let n_lead = lanes.as_ref().map_or(self.spec.strided, Vec::len);
        let flipped: Vec<Packed> = self.convs[n_lead..].iter().map(|c| Packed::flipped(&c.weight, c.cout, c.cin)).collect();
        let mut dfc = vec![0.0; b * self.fc.inp];
        self.fc.input_grad(&dz, b, &mut dfc, false);
        let partials: Vec<ChunkGrads> = (0..b.div_ceil(CHUNK))
            .into_par_iter()
            .map(|c| {
                serial(|| with_scratch(|s| self.chunk_backward(pass, &dfc, &geo, (&flipped, lanes.as_deref(), &winos), c, s)))
            })
            .collect();
        // In chunk order: the same bits whatever the thread count.
        for chunk in &partials {
            for ((dw, db), g) in chunk.iter().zip(&mut grads.convs) {
                g.weight.iter_mut().zip(dw).for_each(|(g, v)| *g += v);
                g.bias.iter_mut().zip(db).for_each(|(g, v)| *g += v);
            }
        }
    }

    /// The convolutions' gradients from chunk `c` of the batch: image by image down the layers
    /// on the direct kernels, the stride-1 layers past the lane kernels' (each layer's input
    /// gradient, through the ReLU before it, written straight into the layouts the layer below
    /// reads), then the layers before them on the chunk, last first. `dfc`: the gradient at the
    /// linear layer's input, for the whole batch.
    fn chunk_backward(
        &self,
        pass: &EncoderPass,
        dfc: &[f32],
        geo: &[Geo],
        (flipped, lanes, winos): (&[Packed], Option<&[Lanes]>, &[Option<Wino>]),
        c: usize,
        s: &mut Scratch,
    ) -> ChunkGrads {
        let (first, n) = (c * CHUNK, CHUNK.min(pass.batch - c * CHUNK));
        let layers = geo.len();
        let n_lead = lanes.map_or(self.spec.strided, <[Lanes]>::len);
        let mut out: ChunkGrads = self.convs.iter().map(|c| (vec![0.0; c.weight.len()], vec![0.0; c.cout])).collect();
        let mut accs = std::mem::take(&mut s.accs);
        accs.resize_with(layers, GradAcc::default);
        for (l, (acc, conv)) in accs.iter_mut().zip(&self.convs).enumerate() {
            acc.reset(conv.cout, if l >= n_lead { conv.cin } else { 0 });
        }
        let top = geo[layers - 1];
        // The output gradient of the last layer before the direct kernels'; every value is
        // written below before it is read.
        let gs = geo[n_lead - 1];
        s.dy.resize(n * gs.img_out, 0.0);
        let act = |l: usize, i: usize| &pass.acts[l][(first + i) * geo[l].img_out..][..geo[l].img_out];
        for i in 0..n {
            relu_grad(&mut s.masked, &dfc[(first + i) * top.img_out..][..top.img_out], act(layers - 1, i));
            if layers == n_lead {
                s.dy[i * top.img_out..][..top.img_out].copy_from_slice(&s.masked);
                continue;
            }
            s.forms.resize_with(layers, GradForms::default);
            let cur = &mut s.forms[layers - 1];
            cur.reset(self.convs[layers - 1].cout, top);
            let on = top.oh * top.ow;
            for (ch, plane) in s.masked.chunks_exact(on).enumerate() {
                for (y, row) in plane.chunks_exact(top.ow).enumerate() {
                    cur.put(ch, y, 0, row);
                    out[layers - 1].1[ch] += sum(row);
                }
            }
            for l in (n_lead..layers).rev() {
                let (lower, upper) = s.forms.split_at_mut(l);
                let (cur, below) = (&upper[0], &mut lower[l - 1]);
                let g = geo[l];
                weight_grad(&cur.wide, cur.wplane, act(l - 1, i), Grid::compact(g.h, g.w), &mut accs[l]);
                let k = &flipped[l - n_lead];
                let below_act = act(l - 1, i);
                let gp = cur.padded_grid(g);
                if l == n_lead {
                    let dy = &mut s.dy[i * gs.img_out..][..gs.img_out];
                    correlate(&cur.padded, gp, k, |ch, y, x, v| {
                        let at = (ch * g.h + y) * g.w + x;
                        for ((d, v), a) in dy[at..at + v.len()].iter_mut().zip(v).zip(&below_act[at..]) {
                            *d = if *a > 0.0 { *v } else { 0.0 };
                        }
                    });
                } else {
                    below.reset(self.convs[l - 1].cout, geo[l - 1]);
                    let db = &mut out[l - 1].1;
                    let mut run = Vec::with_capacity(g.w);
                    correlate(&cur.padded, gp, k, |ch, y, x, v| {
                        let at = (ch * g.h + y) * g.w + x;
                        relu_grad(&mut run, v, &below_act[at..at + v.len()]);
                        below.put(ch, y, x, &run);
                        db[ch] += sum(&run);
                    });
                }
            }
        }
        for (l, acc) in accs.iter().enumerate().skip(n_lead) {
            acc.finish(&mut out[l].0);
        }
        s.accs = accs;
        if let Some(lanes) = lanes {
            self.lanes_backward(pass, geo, (lanes, winos), (first, n), s, &mut out);
            return out;
        }
        for l in (0..n_lead).rev() {
            let g = geo[l];
            let x = match l {
                0 => &pass.input[first * g.img_in..(first + n) * g.img_in],
                _ => &pass.acts[l - 1][first * g.img_in..(first + n) * g.img_in],
            };
            let (dw, db) = &mut out[l];
            if l == 0 {
                self.convs[0].backward_im2col(x, n, g.h, g.w, &s.dy, &mut s.cols, dw, db, None);
                break;
            }
            s.dx.resize(n * g.img_in, 0.0);
            self.convs[l].backward_im2col(x, n, g.h, g.w, &s.dy, &mut s.cols, dw, db, Some(&mut s.dx));
            // Through the ReLU of the layer below: its output is this layer's input.
            relu_grad(&mut s.dy, &s.dx, x);
        }
        out
    }

    /// Every layer's gradients on [`lanes`]'s lane kernels, image by image from the top
    /// layer's output gradient in `s.dy` (channel planes), into `out`.
    fn lanes_backward(
        &self,
        pass: &EncoderPass,
        geo: &[Geo],
        (lanes, winos): (&[Lanes], &[Option<Wino>]),
        (first, n): (usize, usize),
        s: &mut Scratch,
        out: &mut ChunkGrads,
    ) {
        let top = lanes.len() - 1;
        s.pads.resize_with(lanes.len(), Padded::default);
        s.dwt.resize_with(lanes.len(), Vec::new);
        s.du.resize_with(lanes.len(), Vec::new);
        for (l, c) in self.convs.iter().enumerate() {
            // The Winograd layers sum theirs in its transform domain.
            let (on, off) = match winos[l] {
                None => (&mut s.dwt[l], &mut s.du[l]),
                Some(_) => (&mut s.du[l], &mut s.dwt[l]),
            };
            on.clear();
            on.resize(if winos[l].is_some() { 16 * c.cin * c.cout } else { c.weight.len() }, 0.0);
            off.clear();
        }
        for i in 0..n {
            let g = geo[top];
            s.pads[top].reset(g.oh, g.ow, self.convs[top].cout, lanes[top].stride);
            s.pads[top].fill_from_planes(&s.dy[i * g.img_out..][..g.img_out], &mut out[top].1);
            for l in (0..=top).rev() {
                let (g, conv) = (geo[l], &self.convs[l]);
                let (x, lin) = match l {
                    0 => (&pass.input[(first + i) * g.img_in..][..g.img_in], Layout::planes(g.h, g.w)),
                    _ => (&pass.acts[l - 1][(first + i) * g.img_in..][..g.img_in], Layout::channels_last(g.w, conv.cin)),
                };
                match winos[l] {
                    Some(_) => {
                        let (dy, pitch, first) = s.pads[l].bordered(g.oh, g.ow, conv.cout);
                        winograd::weight_grad((conv.cin, conv.cout), x, lin.y, (g.oh, g.ow), dy, (first, pitch), &mut s.du[l]);
                    }
                    None => lanes::weight_grad(&lanes[l], x, lin, g.h, g.w, &s.pads[l], &mut s.dwt[l]),
                }
                if l == 0 {
                    break;
                }
                s.dx.resize(g.img_in, 0.0);
                match &winos[l] {
                    Some(wk) => {
                        let (dy, pitch, _) = s.pads[l].bordered(g.oh, g.ow, conv.cout);
                        winograd::correlate(wk, dy, pitch, g.h, g.w, Then::Store, &mut s.dx, OutLayout::ChannelsLast);
                    }
                    None => lanes::input_grad(&lanes[l], &s.pads[l], g.h, g.w, &mut s.dx),
                }
                // Through the ReLU of the layer below (its channels-last output is `x`) into its
                // padded output gradient, summing its bias gradient on the way.
                let (below, db) = (&mut s.pads[l - 1], &mut out[l - 1].1);
                below.reset(g.h, g.w, conv.cin, lanes[l - 1].stride);
                for (p, (dx, a)) in s.dx.chunks_exact(conv.cin).zip(x.chunks_exact(conv.cin)).enumerate() {
                    let dst = below.at(p / g.w, p % g.w);
                    for (((d, &v), &a), b) in dst.iter_mut().zip(dx).zip(a).zip(db.iter_mut()) {
                        *d = if a > 0.0 { v } else { 0.0 };
                        *b += *d;
                    }
                }
            }
        }
        for (l, c) in self.convs.iter().enumerate() {
            match winos[l] {
                Some(_) => winograd::add_weight_grad(&s.du[l], c.cin, c.cout, &mut out[l].0),
                None => lanes::add_weight_grad(&s.dwt[l], c.cout, &mut out[l].0),
            }
        }
    }

    /// In [`EncoderSpec::parameters`] order.
    pub fn tensors(&self) -> impl Iterator<Item = &Vec<f32>> {
        self.convs.iter().flat_map(|c| [&c.weight, &c.bias]).chain(self.fc.tensors()).chain([&self.ln_weight, &self.ln_bias])
    }

    pub fn tensors_mut(&mut self) -> impl Iterator<Item = &mut Vec<f32>> {
        self.convs
            .iter_mut()
            .flat_map(|c| [&mut c.weight, &mut c.bias])
            .chain(self.fc.tensors_mut())
            .chain([&mut self.ln_weight, &mut self.ln_bias])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    thread_local! {
        /// Set, the encoder runs no layer on Winograd's kernels: the lane kernels' results to
        /// hold them to, and their speed beside them.
        pub(super) static LANES_ONLY: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
    }

    /// A forward and backward pass of `enc` on `batch` images: the features and every gradient.
    fn pass(enc: &Encoder, batch: usize) -> (Vec<f32>, Vec<f32>) {
        let spec = &enc.spec;
        let obs: Vec<f32> = (0..batch * spec.input_len()).map(|i| ((i * 37) % 256) as f32).collect();
        let d: Vec<f32> = (0..batch * spec.features).map(|i| ((i % 7) as f32 - 3.0) / 10.0).collect();
        let pass = enc.forward(pixels_to_input(spec, &obs, batch), batch);
        let mut grads = enc.zeros_like();
        enc.backward(&pass, &d, &mut grads);
        let features = pass.features.clone();
        (features, grads.tensors().flatten().copied().collect())
    }

    /// DrQ's encoder at its size (64×64, 32 filters: 29×29, 27×27 and 25×25 stride-1 layers,
    /// odd sides) and the lighter one (13×13, 11×11), on Winograd's kernels against the lane
    /// kernels alone: the same features and gradients to rounding (the candle tests hold the
    /// lane kernels, and Winograd's at 8 filters, to autograd).
    #[test]
    fn winograd_layers_give_the_lane_kernels_results() {
        for strided in [1, 2] {
            let spec = EncoderSpec { channels: 3, height: 64, width: 64, filters: 32, layers: 4, strided, features: 50 };
            let enc = Encoder::init(&spec, &mut rand_pcg::Pcg64::seed_from_u64(3)).expect("spec");
            assert!(
                enc.winograd(enc.lanes().as_deref(), false).iter().skip(strided).all(Option::is_some),
                "stride-1 layers on Winograd"
            );
            let wino = pass(&enc, 10);
            LANES_ONLY.set(true);
            let lanes = pass(&enc, 10);
            LANES_ONLY.set(false);
            for (what, a, b) in [("features", &wino.0, &lanes.0), ("gradients", &wino.1, &lanes.1)] {
                let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                for (i, (x, y)) in a.iter().zip(b.iter()).enumerate() {
                    assert!(
                        (x - y).abs() <= 1e-4 * scale,
                        "strided {strided}, {what}[{i}]: {x} on Winograd, {y} on the lanes (largest {scale})"
                    );
                }
            }
        }
    }

    /// `cargo test --release -p proto conv::tests::encoder_speed -- --ignored --nocapture`: a
    /// forward and backward pass of 32 images on Winograd's kernels and on the lane kernels
    /// alone, interleaved in one process (a noisy host hits both alike), for both encoders.
    #[test]
    #[ignore]
    fn encoder_speed() {
        for strided in [1, 2] {
            let spec = EncoderSpec { channels: 3, height: 64, width: 64, filters: 32, layers: 4, strided, features: 50 };
            let enc = Encoder::init(&spec, &mut rand_pcg::Pcg64::seed_from_u64(3)).expect("spec");
            let (mut on, mut off) = (Vec::new(), Vec::new());
            for round in 0..6 {
                for lanes_only in [round % 2 == 0, round % 2 == 1] {
                    LANES_ONLY.set(lanes_only);
                    let t = std::time::Instant::now();
                    std::hint::black_box(pass(&enc, 32));
                    let ms = t.elapsed().as_secs_f64() * 1e3;
                    if lanes_only { off.push(ms) } else { on.push(ms) }
                }
            }
            LANES_ONLY.set(false);
            let med = |v: &mut Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v[v.len() / 2]
            };
            println!(
                "strided {strided}: Winograd {on:.1?} ms, lanes {off:.1?} ms; medians {:.1} / {:.1}",
                med(&mut on),
                med(&mut off)
            );
        }
    }

    /// Pooled buffers keep whatever the last pass left in them: a pass after the pool's buffers
    /// (one of every size a pass asks for among them) were filled with NaN gives the same bits
    /// as one before —
    /// features kept and not, and every gradient — on the lane kernels (8 filters) and on
    /// im2col (5).
    #[test]
    fn stale_pooled_buffers_change_nothing() {
        for filters in [8, 5] {
            let spec = EncoderSpec { channels: 3, height: 64, width: 64, filters, layers: 4, strided: 2, features: 6 };
            let enc = Encoder::init(&spec, &mut rand_pcg::Pcg64::seed_from_u64(2)).expect("spec");
            let batch = 40;
            let obs: Vec<f32> = (0..batch * spec.input_len()).map(|i| ((i * 37) % 256) as f32).collect();
            let d: Vec<f32> = (0..batch * spec.features).map(|i| ((i % 7) as f32 - 3.0) / 10.0).collect();
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let run = || {
                let images = pixels_to_input(&spec, &obs, batch);
                let plain = enc.encode_images(&images, batch);
                let pass = enc.forward(images, batch);
                assert_eq!(bits(&plain), bits(&pass.features), "{filters} filters: features without and with a backward pass");
                let mut grads = enc.zeros_like();
                enc.backward(&pass, &d, &mut grads);
                (bits(&pass.features), grads.tensors().flat_map(|t| bits(t)).collect::<Vec<_>>())
            };
            let before = run();
            for g in enc.geometry() {
                recycle(vec![0.0; batch * g.img_in]);
                recycle(vec![0.0; batch * g.img_out]);
            }
            crate::nets::pool::poison();
            assert!(before.0.iter().all(|&b| f32::from_bits(b).is_finite()), "{filters} filters: finite features");
            assert_eq!(run(), before, "{filters} filters: a pass on stale pooled buffers");
        }
    }

    /// Splitting a plane's columns and merging them back is the identity, for even and odd widths.
    #[test]
    fn split_columns_then_merge_is_the_identity() {
        for (h, w) in [(3, 6), (4, 7), (1, 1)] {
            let plane: Vec<f32> = (0..h * w).map(|v| v as f32).collect();
            let mut split = Vec::new();
            split_columns(&plane, w, &mut split);
            assert_eq!(split[..w.div_ceil(2)], (0..w).step_by(2).map(|v| v as f32).collect::<Vec<_>>()[..]);
            let mut back = vec![f32::NAN; h * w];
            merge_columns(&split, w, &mut back);
            assert_eq!(back, plane, "{h}×{w}");
        }
    }
}

#[cfg(test)]
mod speed {
    use super::*;
    use rand::SeedableRng;
    use std::time::Instant;

    fn gflops(macs: f64, reps: usize, t: Instant) -> f64 {
        2.0 * macs * reps as f64 / t.elapsed().as_secs_f64() / 1e9
    }

    /// `cargo test --release -p proto conv::speed -- --ignored --nocapture`: GFLOP/s of each
    /// strided layer on im2col, of every layer on the lane kernels, and of the whole encoder at
    /// issue 30's pick (the lighter encoder, 64×64,
    /// batch 128), one thread.
    #[test]
    #[ignore]
    fn layers_at_the_picks_sizes() {
        let spec = EncoderSpec { channels: 3, height: 64, width: 64, filters: 32, layers: 4, strided: 2, features: 50 };
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let enc = Encoder::init(&spec, &mut rng).expect("spec");
        let geo = enc.geometry();
        let reps = 40;
        let mut b = Cols::default();
        for l in 0..spec.strided {
            let (g, c) = (geo[l], &enc.convs[l]);
            let x: Vec<f32> = (0..CHUNK * g.img_in).map(|i| (i % 13) as f32 * 0.05).collect();
            let mut y = vec![0.0; CHUNK * g.img_out];
            let macs = (CHUNK * g.oh * g.ow * c.cout * c.patch()) as f64;
            c.forward_im2col(&x, CHUNK, g.h, g.w, &mut b, &mut y);
            let t = Instant::now();
            for _ in 0..reps {
                c.forward_im2col(&x, CHUNK, g.h, g.w, &mut b, &mut y);
            }
            println!("layer {l} forward: {:.1} GFLOP/s", gflops(macs, reps, t));
            let t = Instant::now();
            for _ in 0..reps {
                c.im2col(&x, CHUNK, g.h, g.w, &mut b);
            }
            println!("layer {l} im2col alone: {:.2} ms a chunk", t.elapsed().as_secs_f64() * 1e3 / reps as f64);
            let (mut dw, mut db, mut dx) = (vec![0.0; c.weight.len()], vec![0.0; c.cout], vec![0.0; CHUNK * g.img_in]);
            let t = Instant::now();
            for _ in 0..reps {
                c.backward_im2col(&x, CHUNK, g.h, g.w, &y, &mut b, &mut dw, &mut db, (l > 0).then_some(&mut dx[..]));
            }
            let passes = if l > 0 { 2.0 } else { 1.0 };
            println!("layer {l} backward: {:.1} GFLOP/s", gflops(passes * macs, reps, t));
        }
        // Every layer on the lane kernels (each writes channels-last but the last, and the next
        // one reads it).
        let lanes = enc.lanes().expect("this suite's CPUs have AVX2");
        for l in 0..spec.layers {
            let (g, c) = (geo[l], &enc.convs[l]);
            let lin = if l == 0 { Layout::planes(g.h, g.w) } else { Layout::channels_last(g.w, c.cin) };
            let x: Vec<f32> = (0..g.img_in).map(|i| (i % 13) as f32 * 0.05).collect();
            let mut y = vec![0.0; g.img_out];
            let macs = (CHUNK * g.oh * g.ow * c.cout * c.patch()) as f64;
            let t = Instant::now();
            for _ in 0..reps * CHUNK {
                let layout = if l + 1 == spec.layers { OutLayout::Planes } else { OutLayout::ChannelsLast };
                lanes::forward(&lanes[l], &c.bias, &x, lin, g.h, g.w, &mut y, layout);
            }
            println!("layer {l} forward, lanes: {:.1} GFLOP/s", gflops(macs, reps, t));
            let mut pad = Padded::default();
            pad.reset(g.oh, g.ow, c.cout, lanes[l].stride);
            let mut db = vec![0.0; c.cout];
            pad.fill_from_planes(&y, &mut db);
            let (mut dwt, mut dx) = (vec![0.0; c.weight.len()], vec![0.0; g.img_in]);
            let t = Instant::now();
            for _ in 0..reps * CHUNK {
                lanes::weight_grad(&lanes[l], &x, lin, g.h, g.w, &pad, &mut dwt);
            }
            println!("layer {l} weight gradient, lanes: {:.1} GFLOP/s", gflops(macs, reps, t));
            if l > 0 {
                let t = Instant::now();
                for _ in 0..reps * CHUNK {
                    lanes::input_grad(&lanes[l], &pad, g.h, g.w, &mut dx);
                }
                println!("layer {l} input gradient, lanes: {:.1} GFLOP/s", gflops(macs, reps, t));
            }
        }
        let batch = 128;
        let images: Vec<f32> = (0..batch * spec.input_len()).map(|i| (i % 251) as f32 / 255.0).collect();
        let macs: f64 =
            geo.iter().zip(&enc.convs).map(|(g, c)| (g.oh * g.ow * c.cout * c.patch()) as f64).sum::<f64>() * batch as f64;
        let first = (geo[0].oh * geo[0].ow * enc.convs[0].cout * enc.convs[0].patch() * batch) as f64;
        let reps = 5;
        let t = Instant::now();
        for _ in 0..reps {
            std::hint::black_box(enc.encode_images(&images, batch));
        }
        println!("encoder forward, nothing kept: {:.1} GFLOP/s", gflops(macs, reps, t));
        let mut grads = enc.zeros_like();
        let d = vec![0.01; batch * spec.features];
        let (mut tf, mut tb) = (0.0, 0.0);
        for _ in 0..reps {
            let t = Instant::now();
            let pass = enc.forward(images.clone(), batch);
            tf += t.elapsed().as_secs_f64();
            let t = Instant::now();
            enc.backward(&pass, &d, &mut grads);
            tb += t.elapsed().as_secs_f64();
        }
        println!("encoder forward, kept: {:.1} GFLOP/s", 2.0 * macs * reps as f64 / tf / 1e9);
        println!("encoder backward: {:.1} GFLOP/s", 2.0 * (2.0 * macs - first) * reps as f64 / tb / 1e9);
    }
}
