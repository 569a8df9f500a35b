//! The image encoder of pixel observations (SAC-AE / DrQ's architecture): 3×3 convolutions, the
//! first with stride 2, ReLU after each, then a linear layer, layer norm and tanh. Layouts are
//! PyTorch's (`[batch, channels, height, width]` inputs, `[out, in, k, k]` kernels), so weight
//! files load there too. Convolutions run as im2col + the same gemm as every other layer.

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::io::{Array, Weights, take};
use rayon::prelude::*;

use super::kernel::{View, matmul, serial};
use super::layers::Linear;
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
    /// Output features (DrQ: 50).
    pub features: usize,
}

const KERNEL: usize = 3;
/// Images per parallel piece of a convolution: a matmul wide enough for gemm, and pieces
/// enough to share among the cores.
const CHUNK: usize = 8;
/// Tensor-name prefixes of the encoder and of its target copy.
pub const ONLINE: &str = "encoder";
pub const TARGET: &str = "encoder_target";
const LN_EPS: f32 = 1e-5;

impl EncoderSpec {
    /// `(height, width)` after convolution `layer` (0-based).
    fn spatial(&self, layer: usize) -> (usize, usize) {
        let (mut h, mut w) = (self.height, self.width);
        for l in 0..=layer {
            let s = if l == 0 { 2 } else { 1 };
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
            let s = if l == 0 { 2 } else { 1 };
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
    let mut out = vec![0.0; batch * c * hw];
    for (img, dst) in obs.chunks_exact(c * hw).take(batch).zip(out.chunks_exact_mut(c * hw)) {
        for (p, px) in img.chunks_exact(c).enumerate() {
            for (ch, v) in px.iter().enumerate() {
                dst[ch * hw + p] = v * (1.0 / 255.0);
            }
        }
    }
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

    /// The patches of `images` as columns, image after image: `[cin·k·k, images·oh·ow]`.
    fn im2col(&self, x: &[f32], images: usize, h: usize, w: usize, cols: &mut Vec<f32>) {
        let (oh, ow) = self.out_hw(h, w);
        let (n, width) = (oh * ow, images * oh * ow);
        cols.clear();
        cols.resize(self.patch() * width, 0.0);
        for (i, img) in x.chunks_exact(self.cin * h * w).take(images).enumerate() {
            for c in 0..self.cin {
                let plane = &img[c * h * w..(c + 1) * h * w];
                for ki in 0..KERNEL {
                    for kj in 0..KERNEL {
                        let row = ((c * KERNEL + ki) * KERNEL + kj) * width + i * n;
                        let dst = &mut cols[row..row + n];
                        for oy in 0..oh {
                            let src = &plane[(oy * self.stride + ki) * w + kj..];
                            let out = &mut dst[oy * ow..(oy + 1) * ow];
                            if self.stride == 1 {
                                out.copy_from_slice(&src[..ow]);
                            } else {
                                out.iter_mut().enumerate().for_each(|(ox, v)| *v = src[ox * self.stride]);
                            }
                        }
                    }
                }
            }
        }
    }

    /// `batch` images `[cin, h, w]` → `[cout, oh, ow]` each. Chunks of images run in parallel,
    /// each as one matmul over its images' patches (a matmul per image is too small to use the
    /// cores, and the columns are not kept: the backward pass rebuilds them, which costs less
    /// than holding ~0.7 GB for a 256-batch of 64×64 pictures).
    fn forward(&self, x: &[f32], batch: usize, h: usize, w: usize) -> Vec<f32> {
        if self.stride == 1 {
            return self.forward_s1(x, batch, h, w);
        }
        let (oh, ow) = self.out_hw(h, w);
        let (n, p, img_in) = (oh * ow, self.patch(), self.cin * h * w);
        let mut y = vec![0.0; batch * self.cout * n];
        y.par_chunks_mut(CHUNK * self.cout * n).zip(x[..batch * img_in].par_chunks(CHUNK * img_in)).for_each(|(yc, xc)| {
            serial(|| {
                let images = xc.len() / img_in;
                let mut cols = Vec::new();
                self.im2col(xc, images, h, w, &mut cols);
                let mut out = vec![0.0; self.cout * images * n];
                matmul(&mut out, View::rows(&self.weight, self.cout, p), View::rows(&cols, p, images * n), false);
                for i in 0..images {
                    for co in 0..self.cout {
                        let src = &out[co * images * n + i * n..][..n];
                        let b = self.bias[co];
                        yc[(i * self.cout + co) * n..][..n].iter_mut().zip(src).for_each(|(d, s)| *d = s + b);
                    }
                }
            })
        });
        y
    }

    /// Adds the parameter gradients of output gradient `d` into `grad`, for the `batch` images
    /// `x` the forward pass read; returns the input gradient when `want_input`.
    #[allow(clippy::too_many_arguments)]
    fn backward(
        &self,
        x: &[f32],
        batch: usize,
        d: &[f32],
        h: usize,
        w: usize,
        grad: &mut Conv2d,
        want_input: bool,
    ) -> Option<Vec<f32>> {
        if self.stride == 1 {
            return self.backward_s1(x, batch, d, h, w, grad, want_input);
        }
        let (oh, ow) = self.out_hw(h, w);
        let (n, p, img_in, img_out) = (oh * ow, self.patch(), self.cin * h * w, self.cout * oh * ow);
        let work = |c: usize, dxc: Option<&mut [f32]>| -> (Vec<f32>, Vec<f32>) {
            serial(|| {
                let (first, images) = (c * CHUNK, CHUNK.min(batch - c * CHUNK));
                let width = images * n;
                let mut cols = Vec::new();
                self.im2col(&x[first * img_in..(first + images) * img_in], images, h, w, &mut cols);
                // The output gradient as `[cout, images·n]`, the layout of the columns.
                let mut dy = vec![0.0; self.cout * width];
                let mut db = vec![0.0; self.cout];
                for i in 0..images {
                    for co in 0..self.cout {
                        let src = &d[(first + i) * img_out + co * n..][..n];
                        dy[co * width + i * n..][..n].copy_from_slice(src);
                        db[co] += src.iter().sum::<f32>();
                    }
                }
                let mut dw = vec![0.0; self.cout * p];
                matmul(&mut dw, View::rows(&dy, self.cout, width), View::transposed(&cols, p, width), false);
                if let Some(dxc) = dxc {
                    // The columns' gradient, then col2im: every patch value goes back where
                    // im2col took it from.
                    let mut dcols = cols;
                    matmul(&mut dcols, View::transposed(&self.weight, self.cout, p), View::rows(&dy, self.cout, width), false);
                    for (i, img) in dxc.chunks_exact_mut(img_in).enumerate() {
                        for c in 0..self.cin {
                            for ki in 0..KERNEL {
                                for kj in 0..KERNEL {
                                    let row = &dcols[((c * KERNEL + ki) * KERNEL + kj) * width + i * n..][..n];
                                    for oy in 0..oh {
                                        let base = c * h * w + (oy * self.stride + ki) * w + kj;
                                        for (ox, v) in row[oy * ow..(oy + 1) * ow].iter().enumerate() {
                                            img[base + ox * self.stride] += v;
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
                (dw, db)
            })
        };
        by_chunks(batch, img_in, want_input, grad, &work)
    }

    /// The `[cout × cin]` kernel slice at tap `(ki, kj)`.
    fn tap(&self, ki: usize, kj: usize) -> View<'_> {
        View { data: &self.weight[ki * KERNEL + kj..], rows: self.cout, cols: self.cin, rs: self.cin * 9, cs: 9 }
    }

    /// The `[cin × cout]` slice at tap `(2 - ki, 2 - kj)`: the kernel of the input gradient
    /// (a full correlation of the output gradient with the flipped, transposed kernel).
    fn tap_flipped(&self, ki: usize, kj: usize) -> View<'_> {
        let t = (KERNEL - 1 - ki) * KERNEL + (KERNEL - 1 - kj);
        View { data: &self.weight[t..], rows: self.cin, cols: self.cout, rs: 9, cs: self.cin * 9 }
    }

    /// Stride 1 without im2col: 9 matmuls per chunk of images, one per kernel tap, on the
    /// chunk's channels laid out channel-major (see [`correlate`]).
    fn forward_s1(&self, x: &[f32], batch: usize, h: usize, w: usize) -> Vec<f32> {
        let (oh, ow) = self.out_hw(h, w);
        let (hw, img_in, img_out) = (h * w, self.cin * h * w, self.cout * oh * ow);
        let mut y = vec![0.0; batch * img_out];
        y.par_chunks_mut(CHUNK * img_out).zip(x[..batch * img_in].par_chunks(CHUNK * img_in)).for_each(|(yc, xc)| {
            serial(|| {
                let images = xc.len() / img_in;
                let xt = channel_major(xc, images, self.cin, hw);
                let (len, n) = (images * hw, images * hw - 2 * w - 2);
                let mut wide = vec![0.0; self.cout * n];
                correlate(&xt, self.cin, len, w, n, &|ki, kj| self.tap(ki, kj), &mut wide);
                for i in 0..images {
                    for co in 0..self.cout {
                        let b = self.bias[co];
                        for oy in 0..oh {
                            let src = &wide[co * n + i * hw + oy * w..][..ow];
                            let dst = &mut yc[i * img_out + (co * oh + oy) * ow..][..ow];
                            dst.iter_mut().zip(src).for_each(|(d, s)| *d = s + b);
                        }
                    }
                }
            })
        });
        y
    }

    #[allow(clippy::too_many_arguments)]
    fn backward_s1(
        &self,
        x: &[f32],
        batch: usize,
        d: &[f32],
        h: usize,
        w: usize,
        grad: &mut Conv2d,
        want_input: bool,
    ) -> Option<Vec<f32>> {
        let (oh, ow) = self.out_hw(h, w);
        let (hw, img_in, img_out) = (h * w, self.cin * h * w, self.cout * oh * ow);
        // The output gradient padded by 2 on every side, for the full correlation.
        let (hp, wp) = (h + 2, w + 2);
        let work = |c: usize, dxc: Option<&mut [f32]>| -> (Vec<f32>, Vec<f32>) {
            serial(|| {
                let (first, images) = (c * CHUNK, CHUNK.min(batch - c * CHUNK));
                let xt = channel_major(&x[first * img_in..(first + images) * img_in], images, self.cin, hw);
                let (len, n) = (images * hw, images * hw - 2 * w - 2);
                // The output gradient on the input's grid, channel-major, zero where the wide
                // grid has no output.
                let mut dyw = vec![0.0; self.cout * len];
                let mut db = vec![0.0; self.cout];
                for i in 0..images {
                    for co in 0..self.cout {
                        for oy in 0..oh {
                            let src = &d[(first + i) * img_out + (co * oh + oy) * ow..][..ow];
                            dyw[co * len + i * hw + oy * w..][..ow].copy_from_slice(src);
                            db[co] += src.iter().sum::<f32>();
                        }
                    }
                }
                // dW at tap (ki, kj) = dY · X(shifted)ᵀ, into `[tap][cout][cin]`, then laid out
                // as the kernel is.
                let mut taps = vec![0.0; 9 * self.cout * self.cin];
                for ki in 0..KERNEL {
                    for kj in 0..KERNEL {
                        let t = ki * KERNEL + kj;
                        let a = View { data: &dyw, rows: self.cout, cols: n, rs: len, cs: 1 };
                        let b = View { data: &xt[ki * w + kj..], rows: n, cols: self.cin, rs: 1, cs: len };
                        matmul(&mut taps[t * self.cout * self.cin..(t + 1) * self.cout * self.cin], a, b, false);
                    }
                }
                let mut dw = vec![0.0; self.weight.len()];
                for (t, tap) in taps.chunks_exact(self.cout * self.cin).enumerate() {
                    for (k, v) in tap.iter().enumerate() {
                        dw[k * 9 + t] = *v;
                    }
                }
                if let Some(dxc) = dxc {
                    let plen = images * hp * wp;
                    let mut dyp = vec![0.0; self.cout * plen];
                    for i in 0..images {
                        for co in 0..self.cout {
                            for oy in 0..oh {
                                let src = &d[(first + i) * img_out + (co * oh + oy) * ow..][..ow];
                                dyp[co * plen + i * hp * wp + (oy + 2) * wp + 2..][..ow].copy_from_slice(src);
                            }
                        }
                    }
                    let n2 = plen - 2 * wp - 2;
                    let mut wide = vec![0.0; self.cin * n2];
                    correlate(&dyp, self.cout, plen, wp, n2, &|ki, kj| self.tap_flipped(ki, kj), &mut wide);
                    for i in 0..images {
                        for c in 0..self.cin {
                            for y in 0..h {
                                let src = &wide[c * n2 + i * hp * wp + y * wp..][..w];
                                dxc[i * img_in + (c * h + y) * w..][..w].copy_from_slice(src);
                            }
                        }
                    }
                }
                (dw, db)
            })
        };
        by_chunks(batch, img_in, want_input, grad, &work)
    }
}

/// One chunk's backward pass: chunk index and, when wanted, its images' input gradient to
/// write; returns the chunk's weight and bias gradients.
type ChunkWork<'a> = dyn Fn(usize, Option<&mut [f32]>) -> (Vec<f32>, Vec<f32>) + Sync + 'a;

/// Runs a convolution's backward `work` over the batch's chunks in parallel (each writing its
/// images' input gradient, when wanted), then adds the chunks' weight and bias gradients into
/// `grad` in chunk order: the same bits whatever the thread count.
fn by_chunks(batch: usize, img_in: usize, want_input: bool, grad: &mut Conv2d, work: &ChunkWork<'_>) -> Option<Vec<f32>> {
    let mut dx = vec![0.0; if want_input { batch * img_in } else { 0 }];
    let partials: Vec<(Vec<f32>, Vec<f32>)> = if want_input {
        dx.par_chunks_mut(CHUNK * img_in).enumerate().map(|(c, dxc)| work(c, Some(dxc))).collect()
    } else {
        (0..batch.div_ceil(CHUNK)).into_par_iter().map(|c| work(c, None)).collect()
    };
    for (dw, db) in &partials {
        grad.weight.iter_mut().zip(dw).for_each(|(g, v)| *g += v);
        grad.bias.iter_mut().zip(db).for_each(|(g, v)| *g += v);
    }
    want_input.then_some(dx)
}

/// `images` images of `channels × hw` values → `channels × (images·hw)`: each channel's planes
/// back to back, so one matmul can read a channel across the whole chunk.
fn channel_major(x: &[f32], images: usize, channels: usize, hw: usize) -> Vec<f32> {
    let mut out = vec![0.0; channels * images * hw];
    for i in 0..images {
        for c in 0..channels {
            out[(c * images + i) * hw..][..hw].copy_from_slice(&x[(i * channels + c) * hw..][..hw]);
        }
    }
    out
}

/// The 3×3 stride-1 correlation of `k` channel-major rows of `len` values (planes of width `w`
/// back to back) with the kernel taps `tap(ki, kj)` (`m × k` each), on the "wide" grid: output
/// `t` reads inputs `t + ki·w + kj`, for `t < n`. Outputs whose window runs off the right edge
/// of a row or into the next plane are computed and thrown away by the caller; `n` stops
/// where the last plane's windows end, so every read stays inside `x`.
fn correlate<'w>(x: &[f32], k: usize, len: usize, w: usize, n: usize, tap: &dyn Fn(usize, usize) -> View<'w>, out: &mut [f32]) {
    for ki in 0..KERNEL {
        for kj in 0..KERNEL {
            let b = View { data: &x[ki * w + kj..], rows: k, cols: n, rs: len, cs: 1 };
            matmul(out, tap(ki, kj), b, ki + kj > 0);
        }
    }
}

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
            let stride = if l == 0 { 2 } else { 1 };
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
        self.forward(&pixels_to_input(&self.spec, obs, batch), batch).features
    }

    /// `batch` images (`[channels, height, width]` each, scaled to [0, 1]: what
    /// [`pixels_to_input`] makes of an observation) → features.
    pub fn forward(&self, images: &[f32], batch: usize) -> EncoderPass {
        let (mut h, mut w) = (self.spec.height, self.spec.width);
        let input = images[..batch * self.spec.channels * h * w].to_vec();
        let mut acts: Vec<Vec<f32>> = Vec::with_capacity(self.convs.len());
        for conv in &self.convs {
            let x = acts.last().unwrap_or(&input);
            let mut y = conv.forward(x, batch, h, w);
            y.iter_mut().for_each(|v| *v = v.max(0.0));
            (h, w) = conv.out_hw(h, w);
            acts.push(y);
        }
        let z = self.fc.forward(acts.last().unwrap_or(&input), batch);
        let f = self.spec.features;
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
        EncoderPass { input, acts, xhat, rstd, features, batch }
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
        let mut dx = vec![0.0; b * self.fc.inp];
        self.fc.input_grad(&dz, b, &mut dx, false);
        for l in (0..self.convs.len()).rev() {
            // ReLU after every convolution.
            for (g, &a) in dx.iter_mut().zip(&pass.acts[l]) {
                if a <= 0.0 {
                    *g = 0.0;
                }
            }
            let (h, w) = if l == 0 { (self.spec.height, self.spec.width) } else { self.spec.spatial(l - 1) };
            let (conv, gconv) = (&self.convs[l], &mut grads.convs[l]);
            let x = if l == 0 { &pass.input } else { &pass.acts[l - 1] };
            match conv.backward(x, b, &dx, h, w, gconv, l > 0) {
                Some(next) => dx = next,
                None => break,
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
    use candle_core::{Device, Tensor, Var};

    use super::*;

    /// The input gradient, which the encoder itself never needs from its first (strided) layer,
    /// so the encoder test cannot cover col2im at stride 2.
    #[test]
    fn convolution_gradients_match_candle_at_both_strides() {
        for stride in [1, 2] {
            // 9×11: candle's conv2d backward gets the input shape wrong where (size - 3) is odd at
            // stride 2, so the comparison stays on sizes it handles.
            // 11 images: two parallel chunks, the second partial.
            let (cin, cout, h, w, b) = (2, 3, 9, 11, 11);
            let v =
                |n: usize, s: usize| -> Vec<f32> { (0..n).map(|i| (((i * 31 + s * 17) % 23) as f32 - 11.0) / 13.0).collect() };
            let conv = Conv2d { cin, cout, stride, weight: v(cout * cin * 9, 1), bias: v(cout, 2) };
            let x = v(b * cin * h * w, 3);
            let y = conv.forward(&x, b, h, w);
            let d = v(y.len(), 4);
            let mut g = Conv2d { weight: vec![0.0; conv.weight.len()], bias: vec![0.0; cout], ..conv.clone() };
            let dx = conv.backward(&x, b, &d, h, w, &mut g, true).unwrap();

            let dev = Device::Cpu;
            let xv = Var::from_tensor(&Tensor::from_slice(&x, (b, cin, h, w), &dev).unwrap()).unwrap();
            let wv = Var::from_tensor(&Tensor::from_slice(&conv.weight, (cout, cin, 3, 3), &dev).unwrap()).unwrap();
            let bv = Var::from_tensor(&Tensor::from_slice(&conv.bias, (1, cout, 1, 1), &dev).unwrap()).unwrap();
            let yc = xv.as_tensor().conv2d(wv.as_tensor(), 0, stride, 1, 1).unwrap().broadcast_add(bv.as_tensor()).unwrap();
            let dt = Tensor::from_slice(&d, yc.dims(), &dev).unwrap();
            let grads = (yc.clone() * dt).unwrap().sum_all().unwrap().backward().unwrap();
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for (what, ours, theirs) in [
                ("output", y.clone(), flat(&yc)),
                ("input gradient", dx.clone(), flat(grads.get(xv.as_tensor()).unwrap())),
                ("weight gradient", g.weight.clone(), flat(grads.get(wv.as_tensor()).unwrap())),
                ("bias gradient", g.bias.clone(), flat(grads.get(bv.as_tensor()).unwrap())),
            ] {
                assert_eq!(ours.len(), theirs.len(), "stride {stride} {what}");
                for (k, (a, c)) in ours.iter().zip(&theirs).enumerate() {
                    assert!((a - c).abs() <= 1e-4 * (1.0 + c.abs()), "stride {stride} {what}[{k}]: {a} vs candle {c}");
                }
            }
        }
    }
}
