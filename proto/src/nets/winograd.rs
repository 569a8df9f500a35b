//! Winograd's F(2×2, 3×3) for the encoder's stride-1 convolutions (issue 30 item 1).
//!
//! The direct kernels ([`super::direct`]) already run at 60–70 % of the machine's matmul
//! ceiling, so the rest of the speed has to come from doing less work: Winograd's minimal
//! filtering computes each 2×2 block of outputs from a 4×4 block of inputs with 16 products per
//! channel pair instead of 36 (Lavin & Gray 2016; cuDNN and oneDNN both have it). Per
//! image, the input's 4×4 blocks are transformed (`V = Bᵀ d B`), each of the 16 positions is
//! then one matmul `M[ξ] = U[ξ] · V[ξ]` over the channels (`U = G g Gᵀ`, the kernel's
//! transform), and `Y = Aᵀ M A` gives the outputs. The matmuls run on the direct kernels' tile
//! with a single tap. The weight gradient is the same algebra run backwards:
//! `dU[ξ] = Σ_blocks (A dY Aᵀ)[ξ] · V[ξ]ᵀ`, `dg = Gᵀ dU G`, exact for the blocks' sums.
//! Rounding differs from the direct sums (the transforms add and halve), within what the
//! candle comparisons allow.
//!
//! Blocks that cross the output's last row or column read zeros past the input and their extra
//! outputs are never stored (forward) or carry a zero gradient (backward).

use std::cell::RefCell;

use super::direct::Grid;
#[cfg(target_arch = "x86_64")]
use super::direct::{CO, CO512, LANES, LANES512, avx2, avx512};

/// Output channels a transformed kernel and the products are padded to: either tile's.
const PAD: usize = 4;
/// Lanes the weight-gradient sums are kept in: a 16-lane vector, or two 8-lane ones.
const WL: usize = 16;

/// `G` of F(2×2, 3×3): the kernel's transform `U = G g Gᵀ`.
const G: [[f32; 3]; 4] = [[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0.0, 0.0, 1.0]];

/// A 3×3 kernel transformed: `U[ξ][o][i]`, `[16][cout rounded up to PAD][cin]`, zeros past `cout`.
#[derive(Clone, Debug)]
pub(crate) struct Kernel {
    data: Vec<f32>,
    cout: usize,
    cin: usize,
}

impl Kernel {
    /// From PyTorch's `[cout, cin, 3, 3]`.
    pub fn forward(w: &[f32], cout: usize, cin: usize) -> Self {
        Self::from_taps(cout, cin, |o, i, t| w[(o * cin + i) * 9 + t])
    }

    /// The input gradient's kernel: `cin` outputs over `cout` inputs, `W'[i][o][t] = W[o][i][8 − t]`
    /// (the transpose, flipped in both directions).
    pub fn flipped(w: &[f32], cout: usize, cin: usize) -> Self {
        Self::from_taps(cin, cout, |i, o, t| w[(o * cin + i) * 9 + 8 - t])
    }

    fn from_taps(cout: usize, cin: usize, tap: impl Fn(usize, usize, usize) -> f32) -> Self {
        let pad = cout.next_multiple_of(PAD);
        let mut data = vec![0.0; 16 * pad * cin];
        for o in 0..cout {
            for i in 0..cin {
                // G g (4×3), then (G g) Gᵀ (4×4).
                let mut gg = [[0.0f32; 3]; 4];
                for (r, row) in gg.iter_mut().enumerate() {
                    for (b, v) in row.iter_mut().enumerate() {
                        *v = (0..3).map(|a| G[r][a] * tap(o, i, 3 * a + b)).sum();
                    }
                }
                for r in 0..4 {
                    for c in 0..4 {
                        let u: f32 = (0..3).map(|b| gg[r][b] * G[c][b]).sum();
                        data[((4 * r + c) * pad + o) * cin + i] = u;
                    }
                }
            }
        }
        Self { data, cout, cin }
    }

    fn pad(&self) -> usize {
        self.cout.next_multiple_of(PAD)
    }
}

/// The 2×2 blocks that cover an output of `oh × ow`: `ty` rows of `tx`. Block `(by, bx)` is at
/// `by · w + bx` with `w = tx + 1`: one unused block a row, so that every transform step is one
/// run over all `n = ty · w` blocks rather than a run of `tx` ≈ 15 a row (too short to fill
/// vectors; it cost as much as the products). Each position's values are `stride` apart (`n`
/// rounded up to [`WL`]; zeros past `n`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Blocks {
    ty: usize,
    tx: usize,
    w: usize,
    n: usize,
    stride: usize,
}

impl Blocks {
    fn of(oh: usize, ow: usize) -> Self {
        let (ty, tx) = (oh.div_ceil(2), ow.div_ceil(2));
        let n = ty * (tx + 1);
        Self { ty, tx, w: tx + 1, n, stride: n.next_multiple_of(WL) }
    }
}

/// A thread's buffers, kept between calls (a call per image and layer).
#[derive(Default)]
struct Scratch {
    /// The input's transform, `[16][channels][stride]`.
    v: Vec<f32>,
    /// The products, or the output gradient's transform: `[16][channels][stride]`.
    m: Vec<f32>,
    /// One row of input split into even and odd columns, and every row's transform.
    line: Vec<f32>,
    rows: Vec<f32>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::default();
}

fn with_scratch<R>(f: impl FnOnce(&mut Scratch) -> R) -> R {
    let mut s = SCRATCH.with(|c| c.take());
    let out = f(&mut s);
    SCRATCH.with(|c| c.replace(s));
    out
}

/// `fn $name(args)` that runs `$body` compiled for AVX-512 or AVX2 where the CPU has them: the
/// transforms are elementwise loops that the compiler vectorises only as wide as it is allowed
/// to (the baseline x86-64 target has 4 lanes). Only adds and subtracts: the same bits on every
/// path.
macro_rules! multiversion {
    (fn $name:ident($($arg:ident: $ty:ty),* $(,)?) => $body:ident) => {
        fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                fn wide($($arg: $ty),*) {
                    $body($($arg),*)
                }
                #[target_feature(enable = "avx2,fma")]
                fn narrow($($arg: $ty),*) {
                    $body($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: AVX-512F was detected.
                    return unsafe { wide($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: AVX2 and FMA were detected.
                    return unsafe { narrow($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}

/// `buf` as `[16][channels][b.stride]` with `live` of the channels written next: the rest, and
/// every channel's positions past `b.n`, zero.
fn shape(buf: &mut Vec<f32>, channels: usize, live: usize, b: Blocks) {
    buf.resize(16 * channels * b.stride, 0.0);
    for xi in 0..16 {
        for c in 0..channels {
            let row = &mut buf[(xi * channels + c) * b.stride..][..b.stride];
            let from = if c < live { b.n } else { 0 };
            row[from..].fill(0.0);
        }
    }
}

/// `out[k] = f(a[k], b[k])`: one loop the compiler vectorises.
#[inline(always)]
fn map2(out: &mut [f32], a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) {
    for ((o, &a), &b) in out.iter_mut().zip(a).zip(b) {
        *o = f(a, b);
    }
}

/// Row `y` of plane `p` (`cols` valid values) into `line` as even columns then odd ones,
/// `tx + 1` of each, zeros past the plane's rows and columns.
#[inline(always)]
fn split_row(p: &[f32], g: Grid, y: usize, tx: usize, line: &mut [f32]) {
    let (even, odd) = line[..2 * tx + 2].split_at_mut(tx + 1);
    if y >= g.rows {
        even.fill(0.0);
        odd.fill(0.0);
        return;
    }
    let row = &p[y * g.pitch..][..g.cols];
    let pairs = row.chunks_exact(2);
    let whole = pairs.len().min(tx + 1);
    let tail = pairs.remainder();
    for ((e, o), pair) in even.iter_mut().zip(odd.iter_mut()).zip(pairs).take(whole) {
        (*e, *o) = (pair[0], pair[1]);
    }
    even[whole..].fill(0.0);
    odd[whole..].fill(0.0);
    if whole < tx + 1 {
        if let Some(&v) = tail.first() {
            even[whole] = v;
        }
    }
}

/// `out[k] = f(a[k], b[k], c[k])`.
#[inline(always)]
fn map3(out: &mut [f32], a: &[f32], b: &[f32], c: &[f32], f: impl Fn(f32, f32, f32) -> f32) {
    for (((o, &a), &b), &c) in out.iter_mut().zip(a).zip(b).zip(c) {
        *o = f(a, b, c);
    }
}

multiversion!(fn transform_input(x: &[f32], g: Grid, cin: usize, channels: usize, b: Blocks, s: &mut Scratch) => transform_input_at);

/// `V = Bᵀ d B` of every 4×4 input block of `cin` planes laid out as `g`, into `v`
/// (`[16][channels][b.stride]`). `Bᵀ` = [[1, 0, −1, 0], [0, 1, 1, 0], [0, −1, 1, 0], [0, 1, 0, −1]].
///
/// Each plane is split once into its rows' even and odd columns, the even rows and the odd ones
/// apart (`[row parity][column parity][ty + 1][w]`). Then along x, `e[k] − e[k + 1]` and so on
/// are single runs over a row parity's blocks, and along y, block row `by` reads even row `by`,
/// odd row `by`, even and odd row `by + 1`: runs over all blocks again, shifted by `w`.
#[inline(always)]
fn transform_input_at(x: &[f32], g: Grid, cin: usize, channels: usize, b: Blocks, s: &mut Scratch) {
    shape(&mut s.v, channels, cin, b);
    let (w, n) = (b.w, b.n);
    let half = (b.ty + 1) * w;
    s.line.resize(2 * w, 0.0);
    s.rows.resize(4 * (half + 1) + 8 * half, 0.0);
    let (split, xs) = s.rows.split_at_mut(4 * (half + 1));
    for c in 0..cin {
        let p = &x[c * g.plane..];
        for y in 0..2 * b.ty + 2 {
            split_row(p, g, y, b.tx, &mut s.line);
            let (e, o) = s.line.split_at(w);
            let at = |col: usize| (2 * (y % 2) + col) * (half + 1) + (y / 2) * w;
            split[at(0)..][..w].copy_from_slice(e);
            split[at(1)..][..w].copy_from_slice(o);
        }
        for par in 0..2 {
            let (e, o) = split[2 * par * (half + 1)..][..2 * (half + 1)].split_at_mut(half + 1);
            // Read by each parity's last block only, whose outputs are never used.
            (e[half], o[half]) = (0.0, 0.0);
            let at = |col: usize| (2 * col + par) * half;
            map2(&mut xs[at(0)..][..half], &e[..half], &e[1..], |a, b| a - b);
            map2(&mut xs[at(1)..][..half], &o[..half], &e[1..], |a, b| a + b);
            map2(&mut xs[at(2)..][..half], &e[1..], &o[..half], |a, b| a - b);
            map2(&mut xs[at(3)..][..half], &o[..half], &o[1..], |a, b| a - b);
        }
        for col in 0..4 {
            let (even, odd) = xs[2 * col * half..][..2 * half].split_at(half);
            let (d0, d1, d2, d3) = (&even[..n], &odd[..n], &even[w..][..n], &odd[w..][..n]);
            let at = |r: usize| ((4 * r + col) * channels + c) * b.stride;
            map2(&mut s.v[at(0)..][..n], d0, d2, |a, b| a - b);
            map2(&mut s.v[at(1)..][..n], d1, d2, |a, b| a + b);
            map2(&mut s.v[at(2)..][..n], d2, d1, |a, b| a - b);
            map2(&mut s.v[at(3)..][..n], d1, d3, |a, b| a - b);
        }
    }
}

/// `M[ξ] = U[ξ] · V[ξ]` for the 16 positions: `[pad][cin]` by `[cin][n]` into `s.m`.
fn products(k: &Kernel, b: Blocks, s: &mut Scratch) {
    let pad = k.pad();
    s.m.resize(16 * pad * b.stride, 0.0);
    for xi in 0..16 {
        let u = &k.data[xi * pad * k.cin..][..pad * k.cin];
        let v = &s.v[xi * k.cin * b.stride..][..k.cin * b.stride];
        let m = &mut s.m[xi * pad * b.stride..][..pad * b.stride];
        matmul_rows(u, pad, k.cin, v, b, m);
    }
}

/// `m[o][t] = Σ_i u[o][i] · v[i][t]` for `t < b.n`, each row `b.stride` apart.
fn matmul_rows(u: &[f32], rows: usize, cin: usize, v: &[f32], b: Blocks, m: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        macro_rules! run {
            ($co:expr, $l:expr, $tile:path) => {{
                for from in (0..b.n).step_by($l) {
                    // The last tile ends at `n`, overlapping the one before.
                    let t0 = from.min(b.n - $l);
                    for cb in (0..rows).step_by($co) {
                        // SAFETY: the feature was detected; the tile reads `v` at `i · stride +
                        // t0 + lane` < cin · stride (t0 + lanes ≤ n ≤ stride) and `u` at
                        // `(cb + j) · cin + i` for j < $co, and writes `m` at `(cb + j) · stride +
                        // t0 + lane`: inside, since `rows` is a multiple of PAD, which both
                        // tiles' channel counts divide, and `m` holds `rows · stride`.
                        unsafe {
                            assert!(m.len() >= rows * b.stride);
                            $tile(
                                v.as_ptr().add(t0),
                                b.stride,
                                [0],
                                cin,
                                u.as_ptr().add(cb * cin),
                                m.as_mut_ptr().add(cb * b.stride + t0),
                                b.stride,
                            )
                        };
                    }
                }
                return;
            }};
        }
        if b.n >= LANES512 && std::arch::is_x86_feature_detected!("avx512f") {
            run!(CO512, LANES512, avx512::tile::<1>);
        }
        if b.n >= LANES && std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            run!(CO, LANES, avx2::tile::<1>);
        }
    }
    for o in 0..rows {
        let out = &mut m[o * b.stride..][..b.n];
        out.fill(0.0);
        for i in 0..cin {
            let (w, vi) = (u[o * cin + i], &v[i * b.stride..][..b.n]);
            out.iter_mut().zip(vi).for_each(|(d, x)| *d += w * x);
        }
    }
}

multiversion!(fn output(cout: usize, pad: usize, oh: usize, ow: usize, b: Blocks, s: &mut Scratch) => output_at);

/// `Y = Aᵀ M A` of every block's products, `Aᵀ` = [[1, 1, 1, 0], [0, 1, −1, −1]], into `s.line`
/// as `[cout][oh][ow]`: every step elementwise over the blocks (runs of `n`) but the last, which
/// lays each block's 2×2 into the output rows.
#[inline(always)]
fn output_at(cout: usize, pad: usize, oh: usize, ow: usize, b: Blocks, s: &mut Scratch) {
    let (tx, w, n) = (b.tx, b.w, b.n);
    s.rows.resize(12 * n, 0.0);
    s.line.resize(cout * oh * ow + 4 * tx, 0.0);
    let (planes, rows2) = s.line.split_at_mut(cout * oh * ow);
    let (top, bottom) = rows2.split_at_mut(2 * tx);
    for o in 0..cout {
        let m = |xi: usize| &s.m[(xi * pad + o) * b.stride..][..n];
        let (a, y) = s.rows.split_at_mut(8 * n);
        for (r, pair) in a.chunks_exact_mut(2 * n).enumerate() {
            let (a0, a1) = pair.split_at_mut(n);
            map3(a0, m(4 * r), m(4 * r + 1), m(4 * r + 2), |p, q, r| p + q + r);
            map3(a1, m(4 * r + 1), m(4 * r + 2), m(4 * r + 3), |p, q, r| p - q - r);
        }
        let ar = |r: usize, dx: usize| &a[(2 * r + dx) * n..][..n];
        for dx in 0..2 {
            map3(&mut y[dx * n..][..n], ar(0, dx), ar(1, dx), ar(2, dx), |p, q, r| p + q + r);
            map3(&mut y[(2 + dx) * n..][..n], ar(1, dx), ar(2, dx), ar(3, dx), |p, q, r| p - q - r);
        }
        let plane = &mut planes[o * oh * ow..][..oh * ow];
        for ty in 0..b.ty {
            for (dy, row) in [&mut *top, &mut *bottom].into_iter().enumerate() {
                let (l, r) = (&y[(2 * dy) * n + ty * w..][..tx], &y[(2 * dy + 1) * n + ty * w..][..tx]);
                for ((pair, &l), &r) in row.chunks_exact_mut(2).zip(l).zip(r) {
                    (pair[0], pair[1]) = (l, r);
                }
            }
            plane[2 * ty * ow..][..ow].copy_from_slice(&top[..ow]);
            if 2 * ty + 1 < oh {
                plane[(2 * ty + 1) * ow..][..ow].copy_from_slice(&bottom[..ow]);
            }
        }
    }
}

/// The valid 3×3 correlation of one image, as [`super::direct::correlate`]: `x` holds `k.cin`
/// planes laid out as `g`, and `store(o, oy, 0, row)` gets every output row of every channel.
pub(crate) fn correlate(x: &[f32], g: Grid, k: &Kernel, mut store: impl FnMut(usize, usize, usize, &[f32])) {
    let (oh, ow) = g.out();
    assert!(g.pitch >= g.cols && g.plane >= g.rows * g.pitch && x.len() >= (k.cin - 1) * g.plane + g.rows * g.pitch);
    let b = Blocks::of(oh, ow);
    with_scratch(|s| {
        transform_input(x, g, k.cin, k.cin, b, s);
        products(k, b, s);
        output(k.cout, k.pad(), oh, ow, b, s);
        for o in 0..k.cout {
            for (oy, row) in s.line[o * oh * ow..][..oh * ow].chunks_exact(ow).enumerate() {
                store(o, oy, 0, row);
            }
        }
    })
}

/// Weight-gradient sums in the transformed space, `dU[ξ][o][i]` per lane (`[16][cout rounded
/// up to PAD][cin rounded up to PAD][WL]`), until [`WeightGrad::finish`] adds the lanes and
/// maps them back.
#[derive(Default)]
pub(crate) struct WeightGrad {
    lanes: Vec<f32>,
    cout: usize,
    cin: usize,
}

impl WeightGrad {
    /// Zeroed for `cout × cin`, keeping the allocation.
    pub fn reset(&mut self, cout: usize, cin: usize) {
        self.lanes.clear();
        self.lanes.resize(16 * cout.next_multiple_of(PAD) * cin.next_multiple_of(PAD) * WL, 0.0);
        (self.cout, self.cin) = (cout, cin);
    }

    /// Adds `Gᵀ dU G` into `dw` (`[cout, cin, 3, 3]`).
    pub fn finish(&self, dw: &mut [f32]) {
        let (po, pi) = (self.cout.next_multiple_of(PAD), self.cin.next_multiple_of(PAD));
        for o in 0..self.cout {
            for i in 0..self.cin {
                let du: [[f32; 4]; 4] = std::array::from_fn(|r| {
                    std::array::from_fn(|c| self.lanes[(((4 * r + c) * po + o) * pi + i) * WL..][..WL].iter().sum())
                });
                for a in 0..3 {
                    for bb in 0..3 {
                        let mut v = 0.0f32;
                        for (r, du_r) in du.iter().enumerate() {
                            for (c, &d) in du_r.iter().enumerate() {
                                v += G[r][a] * d * G[c][bb];
                            }
                        }
                        dw[(o * self.cin + i) * 9 + 3 * a + bb] += v;
                    }
                }
            }
        }
    }
}

multiversion!(fn grad_transform(dy: &[f32], dy_plane: usize, dg: Grid, cout: usize, po: usize, b: Blocks, s: &mut Scratch) => grad_transform_at);

/// `dM = A dY Aᵀ` of every 2×2 block of the output gradient's `cout` planes (laid out as `dg`,
/// `dy_plane` apart) into `s.m` (`[16][po][b.stride]`); A = [[1, 0], [1, 1], [1, −1], [0, −1]].
#[inline(always)]
fn grad_transform_at(dy: &[f32], dy_plane: usize, dg: Grid, cout: usize, po: usize, b: Blocks, s: &mut Scratch) {
    let (tx, w) = (b.tx, b.w);
    // Each block's [[a, b], [c, d]] as four runs over the blocks, then along y — rows
    // (a, b), (a + c, b + d), (a − c, b − d), (−c, −d) — and along x — each row (p, q) →
    // (p, p + q, p − q, −q) — elementwise over all `n` blocks.
    let n = b.n;
    s.line.resize(4 * tx + 4, 0.0);
    s.rows.resize(12 * n, 0.0);
    for o in 0..cout {
        let p = &dy[o * dy_plane..];
        let (abcd, pq) = s.rows.split_at_mut(4 * n);
        for ty in 0..b.ty {
            let (l0, l1) = s.line.split_at_mut(2 * tx + 2);
            split_row(p, dg, 2 * ty, tx, l0);
            split_row(p, dg, 2 * ty + 1, tx, l1);
            // The unused block of each row reads columns past the output: zeros.
            for (k, src) in [&l0[..w], &l0[w..], &l1[..w], &l1[w..]].into_iter().enumerate() {
                abcd[k * n + ty * w..][..w].copy_from_slice(src);
            }
        }
        let (a, rest) = abcd.split_at(n);
        let (bb, rest) = rest.split_at(n);
        let (c, d) = rest.split_at(n);
        {
            let mut runs = pq.chunks_exact_mut(n);
            let mut next = || runs.next().unwrap_or_default();
            next().copy_from_slice(a);
            next().copy_from_slice(bb);
            map2(next(), a, c, |a, c| a + c);
            map2(next(), bb, d, |b, d| b + d);
            map2(next(), a, c, |a, c| a - c);
            map2(next(), bb, d, |b, d| b - d);
            map2(next(), c, c, |c, _| -c);
            map2(next(), d, d, |d, _| -d);
        }
        for r in 0..4 {
            let (pr, qr) = (&pq[2 * r * n..][..n], &pq[(2 * r + 1) * n..][..n]);
            let at = |xi: usize| ((xi * po) + o) * b.stride;
            s.m[at(4 * r)..][..n].copy_from_slice(pr);
            map2(&mut s.m[at(4 * r + 1)..][..n], pr, qr, |p, q| p + q);
            map2(&mut s.m[at(4 * r + 2)..][..n], pr, qr, |p, q| p - q);
            map2(&mut s.m[at(4 * r + 3)..][..n], qr, qr, |q, _| -q);
        }
    }
}

/// `acc[o][i][3ky + kx] += Σ dy[o][oy][ox] · x[i][oy + ky][ox + kx]` over the outputs of one
/// image, in the transformed space: `x` holds `acc.cin` planes laid out as `g`, and `dy` the
/// output gradient's `acc.cout` planes, `dy_plane` apart with pitch `dy_pitch` (only the
/// `g.out()` values of each are read).
pub(crate) fn weight_grad(dy: &[f32], dy_plane: usize, dy_pitch: usize, x: &[f32], g: Grid, acc: &mut WeightGrad) {
    let (oh, ow) = g.out();
    let (cout, cin) = (acc.cout, acc.cin);
    assert!(dy_pitch >= ow && dy.len() >= (cout - 1) * dy_plane + (oh - 1) * dy_pitch + ow);
    assert!(g.plane >= g.rows * g.pitch && x.len() >= (cin - 1) * g.plane + g.rows * g.pitch);
    let b = Blocks::of(oh, ow);
    let (po, pi) = (cout.next_multiple_of(PAD), cin.next_multiple_of(PAD));
    with_scratch(|s| {
        transform_input(x, g, cin, pi, b, s);
        shape(&mut s.m, po, cout, b);
        let dg = Grid { plane: dy_plane, pitch: dy_pitch, rows: oh, cols: ow };
        grad_transform(dy, dy_plane, dg, cout, po, b, s);
        for xi in 0..16 {
            let dm = &s.m[xi * po * b.stride..][..po * b.stride];
            let v = &s.v[xi * pi * b.stride..][..pi * b.stride];
            let lanes = &mut acc.lanes[xi * po * pi * WL..][..po * pi * WL];
            reduce(dm, v, po, pi, b.stride, lanes);
        }
    })
}

/// `lanes[o][i][l] += Σ_{t ≡ l} dm[o][t] · v[i][t]` over `t < stride` (a multiple of [`WL`]),
/// for `po × pi` channels, both multiples of PAD.
fn reduce(dm: &[f32], v: &[f32], po: usize, pi: usize, stride: usize, lanes: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            for o in (0..po).step_by(4) {
                for i in (0..pi).step_by(4) {
                    // SAFETY: AVX-512F was detected; 4 rows of `dm` from `o` and of `v` from `i`
                    // are inside (po, pi multiples of 4), `stride` values each, and the 16
                    // lane groups at (o.., i..) inside `lanes`.
                    unsafe { reduce512::block(dm, v, o, i, pi, stride, lanes) };
                }
            }
            return;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            for o in (0..po).step_by(2) {
                for i in (0..pi).step_by(4) {
                    // SAFETY: as above, with 2 rows of `dm`.
                    unsafe { reduce256::block(dm, v, o, i, pi, stride, lanes) };
                }
            }
            return;
        }
    }
    for o in 0..po {
        for i in 0..pi {
            let l = &mut lanes[(o * pi + i) * WL..][..WL];
            for (d, x) in dm[o * stride..][..stride].chunks_exact(WL).zip(v[i * stride..][..stride].chunks_exact(WL)) {
                for k in 0..WL {
                    l[k] = d[k].mul_add(x[k], l[k]);
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod reduce512 {
    use std::arch::x86_64::*;

    use super::WL;

    /// 4 output × 4 input channels from `(o, i)`: 16 sums of 16 lanes.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn block(dm: &[f32], v: &[f32], o: usize, i: usize, pi: usize, stride: usize, lanes: &mut [f32]) {
        let mut s = [[_mm512_setzero_ps(); 4]; 4];
        let (d, x) = (dm[o * stride..(o + 4) * stride].as_ptr(), v[i * stride..(i + 4) * stride].as_ptr());
        for t in (0..stride).step_by(WL) {
            // SAFETY: t + 16 ≤ stride, inside the 4 rows sliced above.
            let dv: [__m512; 4] = std::array::from_fn(|k| unsafe { _mm512_loadu_ps(d.add(k * stride + t)) });
            for k in 0..4 {
                let xv = unsafe { _mm512_loadu_ps(x.add(k * stride + t)) };
                for (r, &dr) in s.iter_mut().zip(&dv) {
                    r[k] = _mm512_fmadd_ps(dr, xv, r[k]);
                }
            }
        }
        for (a, row) in s.iter().enumerate() {
            for (b, &val) in row.iter().enumerate() {
                let l = &mut lanes[((o + a) * pi + i + b) * WL..][..WL];
                // SAFETY: `l` holds 16 floats.
                unsafe { _mm512_storeu_ps(l.as_mut_ptr(), _mm512_add_ps(_mm512_loadu_ps(l.as_ptr()), val)) };
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod reduce256 {
    use std::arch::x86_64::*;

    use super::WL;

    /// 2 output × 4 input channels from `(o, i)`, each sum in two 8-lane halves (the lanes of
    /// the 16-lane path, in the same order, so both give the same bits).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn block(dm: &[f32], v: &[f32], o: usize, i: usize, pi: usize, stride: usize, lanes: &mut [f32]) {
        let (d, x) = (dm[o * stride..(o + 2) * stride].as_ptr(), v[i * stride..(i + 4) * stride].as_ptr());
        for half in 0..2 {
            let mut s = [[_mm256_setzero_ps(); 4]; 2];
            for t in (8 * half..stride).step_by(WL) {
                // SAFETY: t + 8 ≤ stride, inside the rows sliced above.
                let dv: [__m256; 2] = std::array::from_fn(|k| unsafe { _mm256_loadu_ps(d.add(k * stride + t)) });
                for k in 0..4 {
                    let xv = unsafe { _mm256_loadu_ps(x.add(k * stride + t)) };
                    for (r, &dr) in s.iter_mut().zip(&dv) {
                        r[k] = _mm256_fmadd_ps(dr, xv, r[k]);
                    }
                }
            }
            for (a, row) in s.iter().enumerate() {
                for (b, &val) in row.iter().enumerate() {
                    let l = &mut lanes[((o + a) * pi + i + b) * WL + 8 * half..][..8];
                    // SAFETY: `l` holds 8 floats.
                    unsafe { _mm256_storeu_ps(l.as_mut_ptr(), _mm256_add_ps(_mm256_loadu_ps(l.as_ptr()), val)) };
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: usize) -> Vec<f32> {
        (0..n).map(|i| (((i * 31 + seed * 17) % 23) as f32 - 11.0) / 13.0).collect()
    }

    /// The plain definition, in f64.
    fn correlation(x: &[f32], g: Grid, w: &[f32], cout: usize, cin: usize) -> Vec<f64> {
        let (oh, ow) = g.out();
        let mut y = vec![0.0; cout * oh * ow];
        for o in 0..cout {
            for oy in 0..oh {
                for ox in 0..ow {
                    y[(o * oh + oy) * ow + ox] = (0..cin)
                        .flat_map(|i| (0..9).map(move |t| (i, t)))
                        .map(|(i, t)| {
                            w[(o * cin + i) * 9 + t] as f64 * x[i * g.plane + (oy + t / 3) * g.pitch + ox + t % 3] as f64
                        })
                        .sum();
                }
            }
        }
        y
    }

    /// Forward and weight gradient against the definition, on grids with odd and even outputs,
    /// a pitch wider than the rows, channel counts that fill no tile, and block counts on both
    /// sides of the vector tiles' widths.
    #[test]
    fn winograd_matches_the_definition() {
        for (cin, cout, rows, cols, pitch) in [(6, 6, 11, 13, 15), (5, 7, 19, 17, 21), (3, 9, 31, 31, 31), (4, 4, 4, 3, 3)] {
            let g = Grid { plane: rows * pitch + 3, pitch, rows, cols };
            let x = values(cin * g.plane, 1);
            let w = values(cout * cin * 9, 2);
            let (oh, ow) = g.out();
            let mut y = vec![f32::NAN; cout * oh * ow];
            correlate(&x, g, &Kernel::forward(&w, cout, cin), |o, oy, ox, v| {
                y[(o * oh + oy) * ow + ox..][..v.len()].copy_from_slice(v);
            });
            for (k, (got, want)) in y.iter().zip(correlation(&x, g, &w, cout, cin)).enumerate() {
                assert!((*got as f64 - want).abs() < 1e-4, "{rows}×{cols}: output {k}: {got} vs {want}");
            }
            // The flipped kernel is the transposed, flipped one's forward.
            let mut flip = vec![0.0; cout * cin * 9];
            for o in 0..cout {
                for i in 0..cin {
                    for t in 0..9 {
                        flip[(i * cout + o) * 9 + t] = w[(o * cin + i) * 9 + 8 - t];
                    }
                }
            }
            let xf = values(cout * g.plane, 4);
            let mut yf = vec![f32::NAN; cin * oh * ow];
            correlate(&xf, g, &Kernel::flipped(&w, cout, cin), |o, oy, ox, v| {
                yf[(o * oh + oy) * ow + ox..][..v.len()].copy_from_slice(v);
            });
            for (k, (got, want)) in yf.iter().zip(correlation(&xf, g, &flip, cin, cout)).enumerate() {
                assert!((*got as f64 - want).abs() < 1e-4, "{rows}×{cols} flipped: output {k}: {got} vs {want}");
            }
            // The weight gradient, with dy in planes wider than the output (junk past it).
            let (dy_pitch, dy_plane) = (ow + 2, (oh + 1) * (ow + 2));
            let d = values(cout * oh * ow, 3);
            let mut dy = vec![7.0; cout * dy_plane];
            for o in 0..cout {
                for oy in 0..oh {
                    for ox in 0..ow {
                        dy[o * dy_plane + oy * dy_pitch + ox] = d[(o * oh + oy) * ow + ox];
                    }
                }
            }
            let mut acc = WeightGrad::default();
            acc.reset(cout, cin);
            weight_grad(&dy, dy_plane, dy_pitch, &x, g, &mut acc);
            let mut dw = vec![0.0; cout * cin * 9];
            acc.finish(&mut dw);
            for o in 0..cout {
                for i in 0..cin {
                    for t in 0..9 {
                        let mut s = 0.0f64;
                        for oy in 0..oh {
                            for ox in 0..ow {
                                s +=
                                    d[(o * oh + oy) * ow + ox] as f64 * x[i * g.plane + (oy + t / 3) * pitch + ox + t % 3] as f64;
                            }
                        }
                        let got = dw[(o * cin + i) * 9 + t];
                        assert!((got as f64 - s).abs() < 1e-3, "{rows}×{cols}: dW ({o}, {i}, {t}): {got} vs {s}");
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod speed {
    use super::*;
    use crate::nets::direct;

    /// `cargo test --release -p proto winograd::speed -- --ignored --nocapture`: the encoder's
    /// second layer (32 → 32 channels, 31×31 in) by Winograd and by the direct kernels, in the
    /// direct convolution's GFLOP/s (so the two read alike).
    #[test]
    #[ignore]
    fn against_the_direct_kernels() {
        let (c, h, w, n) = (32, 31, 31, 300);
        let g = Grid::compact(h, w);
        let x: Vec<f32> = (0..c * h * w).map(|i| (i % 7) as f32 * 0.1).collect();
        let wt: Vec<f32> = (0..c * c * 9).map(|i| (i % 5) as f32 * 0.01).collect();
        let (oh, ow) = g.out();
        let flops = 2.0 * (c * c * 9 * oh * ow) as f64 * n as f64;
        let mut y = vec![0.0; c * oh * ow];
        for round in 0..3 {
            let k = Kernel::forward(&wt, c, c);
            let t = std::time::Instant::now();
            for _ in 0..n {
                correlate(&x, g, &k, |o, oy, ox, v| y[(o * oh + oy) * ow + ox..][..v.len()].copy_from_slice(v));
            }
            let wino = flops / t.elapsed().as_secs_f64() / 1e9;
            let p = direct::Packed::forward(&wt, c, c);
            let t = std::time::Instant::now();
            for _ in 0..n {
                direct::correlate(&x, g, &p, |o, oy, ox, v| y[(o * oh + oy) * ow + ox..][..v.len()].copy_from_slice(v));
            }
            let dir = flops / t.elapsed().as_secs_f64() / 1e9;
            let dy = vec![0.5; c * oh * ow];
            let mut acc = WeightGrad::default();
            acc.reset(c, c);
            let t = std::time::Instant::now();
            for _ in 0..n {
                weight_grad(&dy, oh * ow, ow, &x, g, &mut acc);
            }
            let wg = flops / t.elapsed().as_secs_f64() / 1e9;
            let dy_plane = g.wide_len().next_multiple_of(8);
            let dyw = vec![0.5; c * dy_plane];
            let mut dacc = direct::GradAcc::new(c, c);
            let t = std::time::Instant::now();
            for _ in 0..n {
                direct::weight_grad(&dyw, dy_plane, &x, g, &mut dacc);
            }
            let dwg = flops / t.elapsed().as_secs_f64() / 1e9;
            println!(
                "round {round}: forward winograd {wino:.1} vs direct {dir:.1} GFLOP/s; weight grad winograd {wg:.1} vs direct {dwg:.1}"
            );
        }
    }
}
