//! Direct 3×3 stride-1 convolution, the encoder's hot loop (issue 30).
//!
//! gemm-based convolution either copies every input nine times (im2col) or, one matmul per
//! kernel tap, reads and writes the whole output nine times over an inner dimension of only 32
//! channels; both left the image update at under a third of the machine's matmul ceiling.
//! Here each output tile stays in registers while all taps and input channels are summed into
//! it (one reduction over `cin × 9`), the way oneDNN's direct convolutions work.
//!
//! Pictures are channel planes (PyTorch's `[c, h, w]` per image), and a tile is a run of
//! consecutive positions on the *wide grid*: output `t = oy · pitch + ox` reads input
//! `t + ky · pitch + kx`, so every load is a plain vector load; positions whose `ox` is past the
//! output's width are computed and never stored. The input gradient is the same correlation of
//! the zero-padded output gradient with the flipped kernel ([`Packed::flipped`]), and the weight
//! gradient a reduction over the same grid ([`weight_grad`]).
//!
//! The vector path needs AVX2 and FMA (every x86-64 CPU since 2013-2015); with AVX-512 the
//! correlation's tiles are wider (4 output channels × 96 positions in 32 registers), each
//! output summed in the same order, so the two give the same bits. Elsewhere, and for grids too
//! small for one tile, a scalar loop computes the same sums (in another rounding).

/// One image's channel planes: channel `c`, row `y`, column `x` at `c · plane + y · pitch + x`,
/// with `rows × cols` valid values per plane.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Grid {
    pub plane: usize,
    pub pitch: usize,
    pub rows: usize,
    pub cols: usize,
}

impl Grid {
    /// A plane of `rows × cols` values, rows back to back.
    pub fn compact(rows: usize, cols: usize) -> Self {
        Self { plane: rows * cols, pitch: cols, rows, cols }
    }

    /// The output of a valid 3×3 correlation over this grid: `(rows - 2, cols - 2)`.
    pub fn out(&self) -> (usize, usize) {
        (self.rows - 2, self.cols - 2)
    }

    /// Wide-grid positions that hold every output: up to the last row's last valid column.
    pub fn wide_len(&self) -> usize {
        let (oh, ow) = self.out();
        (oh - 1) * self.pitch + ow
    }
}

/// Output channels of one tile.
const CO: usize = 2;
/// Wide-grid positions of one tile: six 8-lane vectors. 12 accumulators, 2 broadcast weights
/// and one input vector fit AVX2's 16 registers; 4 channels × 3 vectors needs 17 and spilled
/// (measured: 1.2× slower).
const LANES: usize = 48;

/// AVX-512's tile: 4 output channels × six 16-lane vectors: 24 accumulators, 4 broadcast
/// weights and one input vector of the 32 registers. Each input load feeds 4 channels, not 2.
const CO512: usize = 4;
const LANES512: usize = 96;
/// Output channels a packed kernel is padded to, for either tile.
const PAD: usize = CO512;

/// A kernel laid out for the tiles: `[cout rounded up to PAD][cin][9]`, zeros past `cout`.
#[derive(Clone, Debug)]
pub(crate) struct Packed {
    data: Vec<f32>,
    cout: usize,
    cin: usize,
}

impl Packed {
    /// From PyTorch's `[cout, cin, 3, 3]`.
    pub fn forward(w: &[f32], cout: usize, cin: usize) -> Self {
        let mut data = vec![0.0; cout.next_multiple_of(PAD) * cin * 9];
        data[..cout * cin * 9].copy_from_slice(&w[..cout * cin * 9]);
        Self { data, cout, cin }
    }

    /// The input gradient's kernel: `cin` outputs over `cout` inputs, `W'[i][o][t] = W[o][i][8 − t]`
    /// (the transpose, flipped in both directions).
    pub fn flipped(w: &[f32], cout: usize, cin: usize) -> Self {
        let mut data = vec![0.0; cin.next_multiple_of(PAD) * cout * 9];
        for o in 0..cout {
            for i in 0..cin {
                for t in 0..9 {
                    data[(i * cout + o) * 9 + t] = w[(o * cin + i) * 9 + 8 - t];
                }
            }
        }
        Self { data, cout: cin, cin: cout }
    }
}

/// Runs `kernel(t0, cb, tile)` over every tile of C output channels × L wide-grid positions
/// and stores its lanes: the last tile ends at `t_len`, overlapping the one before, whose
/// lanes it then skips.
fn tiles<const C: usize, const L: usize>(
    g: Grid,
    w: &Packed,
    t_len: usize,
    store: &mut impl FnMut(usize, usize, usize, &[f32]),
    mut kernel: impl FnMut(usize, usize, &mut [[f32; L]; C]),
) {
    let (_, ow) = g.out();
    let mut tile = [[0.0f32; L]; C];
    for from in (0..t_len).step_by(L) {
        let t0 = from.min(t_len - L);
        for cb in (0..w.cout).step_by(C) {
            kernel(t0, cb, &mut tile);
            for (j, row) in tile.iter().enumerate().take(w.cout - cb) {
                // The tile's lanes, split where the wide grid's rows end.
                let mut k = from - t0;
                let (mut oy, mut ox) = (from / g.pitch, from % g.pitch);
                while k < L {
                    let run = (g.pitch - ox).min(L - k);
                    if ox < ow {
                        store(cb + j, oy, ox, &row[k..k + run.min(ow - ox)]);
                    }
                    (k, oy, ox) = (k + run, oy + 1, 0);
                }
            }
        }
    }
}

/// The valid 3×3 correlation of one image: `x` holds `w.cin` planes laid out as `g`, and
/// `store(o, oy, ox, values)` is called with runs of consecutive outputs `(oy, ox..)` of one row,
/// once for every output channel `o` and every `(oy, ox)` of [`Grid::out`].
pub(crate) fn correlate(x: &[f32], g: Grid, w: &Packed, mut store: impl FnMut(usize, usize, usize, &[f32])) {
    // A 3×3 kernel needs 3 rows and columns: below that `Grid::out` would wrap and the tiles'
    // bounds below would not hold (`EncoderSpec::validate` keeps every layer's input larger).
    assert!(g.rows >= 3 && g.cols >= 3, "a {}×{} input has no valid 3×3 output", g.rows, g.cols);
    let (oh, ow) = g.out();
    assert!(g.pitch >= g.cols && g.plane >= g.rows * g.pitch && x.len() >= (w.cin - 1) * g.plane + g.rows * g.pitch);
    let t_len = g.wide_len();
    #[cfg(target_arch = "x86_64")]
    if t_len >= LANES512 && std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: AVX-512F was detected. The tile reads `x` at `i · plane` (i < cin) plus
        // `t0 + lane + ky · pitch + kx` ≤ wide_len − 1 + 2 · pitch + 2, inside the plane
        // (asserted), and `w.data` at `(cb + j) · cin · 9 + i · 9 + tap` for j < CO512, inside
        // since `data` is padded to a multiple of PAD = CO512 output channels.
        tiles::<CO512, LANES512>(g, w, t_len, &mut store, |t0, cb, tile| unsafe {
            avx512::tile(x.as_ptr().add(t0), g.plane, g.pitch, w.cin, w.data.as_ptr().add(cb * w.cin * 9), tile)
        });
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if t_len >= LANES && std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: AVX2 and FMA were detected above; the bounds as for the AVX-512 tile, with
        // CO ≤ PAD output channels.
        tiles::<CO, LANES>(g, w, t_len, &mut store, |t0, cb, tile| unsafe {
            avx2::tile(x.as_ptr().add(t0), g.plane, g.pitch, w.cin, w.data.as_ptr().add(cb * w.cin * 9), tile)
        });
        return;
    }
    let mut row = vec![0.0f32; ow];
    for o in 0..w.cout {
        let k = &w.data[o * w.cin * 9..(o + 1) * w.cin * 9];
        for oy in 0..oh {
            for (ox, out) in row.iter_mut().enumerate() {
                let mut s = 0.0f32;
                for i in 0..w.cin {
                    let base = i * g.plane + oy * g.pitch + ox;
                    for ky in 0..3 {
                        for kx in 0..3 {
                            s += k[i * 9 + ky * 3 + kx] * x[base + ky * g.pitch + kx];
                        }
                    }
                }
                *out = s;
            }
            store(o, oy, 0, &row);
        }
    }
}

/// `Σ x` in a fixed order that vectorises: eight running sums, added at the end (a plain
/// `iter().sum()` on floats is one serial chain).
pub(crate) fn sum(x: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let chunks = x.chunks_exact(8);
    let tail: f32 = chunks.remainder().iter().sum();
    for c in chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += v;
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Weight-gradient sums of a chunk of images, kept per vector lane until [`GradAcc::finish`]
/// adds the lanes in a fixed order: `[cout][cin][9][8]`.
#[derive(Default)]
pub(crate) struct GradAcc {
    lanes: Vec<f32>,
    cout: usize,
    cin: usize,
}

impl GradAcc {
    #[cfg(test)]
    pub fn new(cout: usize, cin: usize) -> Self {
        Self { lanes: vec![0.0; cout * cin * 9 * 8], cout, cin }
    }

    /// Zeroed for `cout × cin`, keeping the allocation.
    pub fn reset(&mut self, cout: usize, cin: usize) {
        self.lanes.clear();
        self.lanes.resize(cout * cin * 9 * 8, 0.0);
        (self.cout, self.cin) = (cout, cin);
    }

    /// Adds the sums into `dw` (`[cout, cin, 3, 3]`).
    pub fn finish(&self, dw: &mut [f32]) {
        for (d, l) in dw[..self.cout * self.cin * 9].iter_mut().zip(self.lanes.chunks_exact(8)) {
            *d += l.iter().sum::<f32>();
        }
    }
}

/// `acc[o][i][3ky + kx] += Σ dy[o][oy][ox] · x[i][oy + ky][ox + kx]` over the outputs of one
/// image. `dy` is on `x`'s wide grid — plane `o` at `o · dy_plane`, pitch `g.pitch`, zero in the
/// columns past the output's width — and each of its planes holds at least
/// [`Grid::wide_len`] rounded up to 8 values, zeros past `wide_len`.
pub(crate) fn weight_grad(dy: &[f32], dy_plane: usize, x: &[f32], g: Grid, acc: &mut GradAcc) {
    let t_len = g.wide_len();
    let (cout, cin) = (acc.cout, acc.cin);
    assert!(dy_plane >= t_len.next_multiple_of(8) && dy.len() >= (cout - 1) * dy_plane + t_len.next_multiple_of(8));
    assert!(g.plane >= g.rows * g.pitch && x.len() >= (cin - 1) * g.plane + g.rows * g.pitch);
    #[cfg(target_arch = "x86_64")]
    if cout % 2 == 0 && cin % 2 == 0 && std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    {
        for o in (0..cout).step_by(2) {
            for i in (0..cin).step_by(2) {
                for ky in 0..3 {
                    // SAFETY: AVX2 and FMA were detected above. `dy` is read at `o · dy_plane +
                    // [0, wide_len rounded up to 8)` for two planes (asserted inside `dy`); `x` at
                    // `i · plane + ky · pitch + kx + t` for t < wide_len only (the last vector's
                    // lanes past it are masked), at most (rows − 1) · pitch + cols − 1 into the
                    // plane; `acc` at the 2 × 2 × 3 taps of this block.
                    unsafe {
                        avx2::weight_grad_block(
                            dy.as_ptr().add(o * dy_plane),
                            dy_plane,
                            x.as_ptr().add(i * g.plane + ky * g.pitch),
                            g.plane,
                            t_len,
                            &mut acc.lanes,
                            (o, i, ky, cin),
                        );
                    }
                }
            }
        }
        return;
    }
    let (oh, ow) = g.out();
    for o in 0..cout {
        for i in 0..cin {
            for t in 0..9 {
                let (ky, kx) = (t / 3, t % 3);
                let mut s = 0.0f32;
                for oy in 0..oh {
                    for ox in 0..ow {
                        s += dy[o * dy_plane + oy * g.pitch + ox] * x[i * g.plane + (oy + ky) * g.pitch + ox + kx];
                    }
                }
                acc.lanes[((o * cin + i) * 9 + t) * 8] += s;
            }
        }
    }
}

/// The correlation's tile for one vector width: `out[j][lane] = Σ_i Σ_tap w[j · cin · 9 + i · 9 +
/// tap] · x[i · plane + lane + off(tap)]` for the `$co` output channels at `w` and the `$lanes`
/// positions at `x`, with `off(3ky + kx) = ky · pitch + kx`; `$width` lanes a vector.
#[cfg(target_arch = "x86_64")]
macro_rules! tile_kernel {
    ($feature:literal, $co:ident, $lanes:ident, $width:literal, $vec:ty, $zero:ident, $set1:ident, $load:ident, $fma:ident, $store:ident) => {
        #[target_feature(enable = $feature)]
        pub(super) unsafe fn tile(
            x: *const f32,
            plane: usize,
            pitch: usize,
            cin: usize,
            w: *const f32,
            out: &mut [[f32; $lanes]; $co],
        ) {
            const NV: usize = $lanes / $width;
            let offs = [0, 1, 2, pitch, pitch + 1, pitch + 2, 2 * pitch, 2 * pitch + 1, 2 * pitch + 2];
            let ws = cin * 9;
            let mut acc: [[$vec; NV]; $co] = [[$zero(); NV]; $co];
            for i in 0..cin {
                // SAFETY (all pointer arithmetic below): within the bounds `correlate` states.
                let (xi, wi) = unsafe { (x.add(i * plane), w.add(i * 9)) };
                for (tap, &off) in offs.iter().enumerate() {
                    let xp = unsafe { xi.add(off) };
                    let mut b: [$vec; $co] = [$zero(); $co];
                    for (j, bj) in b.iter_mut().enumerate() {
                        *bj = $set1(unsafe { *wi.add(j * ws + tap) });
                    }
                    for k in 0..NV {
                        let xv = unsafe { $load(xp.add($width * k)) };
                        for (row, &bj) in acc.iter_mut().zip(&b) {
                            row[k] = $fma(bj, xv, row[k]);
                        }
                    }
                }
            }
            for (row, a) in out.iter_mut().zip(&acc) {
                for (k, &v) in a.iter().enumerate() {
                    // SAFETY: `row` holds `$lanes` = `$width` · NV floats.
                    unsafe { $store(row.as_mut_ptr().add($width * k), v) };
                }
            }
        }
    };
}
#[cfg(target_arch = "x86_64")]
use tile_kernel;

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{CO, LANES};

    super::tile_kernel!(
        "avx2,fma",
        CO,
        LANES,
        8,
        __m256,
        _mm256_setzero_ps,
        _mm256_set1_ps,
        _mm256_loadu_ps,
        _mm256_fmadd_ps,
        _mm256_storeu_ps
    );

    /// Two output channels (`dy`, `dy + dy_plane`) × two input channels (`x`, `x + plane`) ×
    /// the three taps of one kernel row (`kx` = 0, 1, 2), summed over `t < t_len` into the
    /// lanes of `acc` at `(o, i, ky)` (`cin` input channels in all).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn weight_grad_block(
        dy: *const f32,
        dy_plane: usize,
        x: *const f32,
        plane: usize,
        t_len: usize,
        acc: &mut [f32],
        (o, i, ky, cin): (usize, usize, usize, usize),
    ) {
        let mut s = [[[_mm256_setzero_ps(); 3]; 2]; 2];
        let full = t_len / 8;
        let rest = t_len - 8 * full;
        // Lanes below `rest` of the last, partial vector.
        let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(rest as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
        // One 8-position step, its input read whole or (the last vector) masked.
        macro_rules! step {
            ($t:expr, $masked:expr) => {{
                let t = $t;
                // SAFETY: within the bounds `weight_grad` states.
                let d = unsafe { [_mm256_loadu_ps(dy.add(t)), _mm256_loadu_ps(dy.add(dy_plane + t))] };
                for ci in 0..2 {
                    for kx in 0..3 {
                        let p = unsafe { x.add(ci * plane + t + kx) };
                        let xv = if $masked { unsafe { _mm256_maskload_ps(p, mask) } } else { unsafe { _mm256_loadu_ps(p) } };
                        s[0][ci][kx] = _mm256_fmadd_ps(d[0], xv, s[0][ci][kx]);
                        s[1][ci][kx] = _mm256_fmadd_ps(d[1], xv, s[1][ci][kx]);
                    }
                }
            }};
        }
        for k in 0..full {
            step!(8 * k, false);
        }
        if rest > 0 {
            step!(8 * full, true);
        }
        for (oo, s_o) in s.iter().enumerate() {
            for (ii, s_oi) in s_o.iter().enumerate() {
                for (kx, v) in s_oi.iter().enumerate() {
                    let at = (((o + oo) * cin + i + ii) * 9 + ky * 3 + kx) * 8;
                    let lanes = &mut acc[at..at + 8];
                    // SAFETY: `lanes` holds 8 floats.
                    unsafe {
                        let sum = _mm256_add_ps(_mm256_loadu_ps(lanes.as_ptr()), *v);
                        _mm256_storeu_ps(lanes.as_mut_ptr(), sum);
                    }
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use super::{CO512, LANES512};

    // Each output lane is summed over the same channels and taps in the same order as
    // `avx2::tile`'s, so the two give the same bits.
    super::tile_kernel!(
        "avx512f",
        CO512,
        LANES512,
        16,
        __m512,
        _mm512_setzero_ps,
        _mm512_set1_ps,
        _mm512_loadu_ps,
        _mm512_fmadd_ps,
        _mm512_storeu_ps
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: usize) -> Vec<f32> {
        (0..n).map(|i| (((i * 31 + seed * 17) % 23) as f32 - 11.0) / 13.0).collect()
    }

    /// The AVX-512 tile gives the AVX2 tile's bits (each output summed in the same order), on a
    /// grid with a ragged last tile and channel counts that fill neither tile.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_avx512_tile_gives_the_avx2_tiles_bits() {
        let has = |f: &str| match f {
            "avx512f" => std::arch::is_x86_feature_detected!("avx512f"),
            _ => std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"),
        };
        assert!(has("avx2"), "this suite runs on x86-64 with AVX2 (the project's floor)");
        if !has("avx512f") {
            eprintln!("no AVX-512 on this CPU: the AVX-512 tile is not exercised here");
            return;
        }
        let (cin, cout, rows, cols, pitch) = (5, 7, 19, 17, 21);
        let g = Grid { plane: rows * pitch + 4, pitch, rows, cols };
        let x = values(cin * g.plane, 4);
        let w = Packed::forward(&values(cout * cin * 9, 5), cout, cin);
        let (oh, ow) = g.out();
        let run = |wide: bool| {
            let mut y = vec![f32::NAN; cout * oh * ow];
            let mut store =
                |o: usize, oy: usize, ox: usize, v: &[f32]| y[(o * oh + oy) * ow + ox..][..v.len()].copy_from_slice(v);
            let t_len = g.wide_len();
            if wide {
                tiles::<CO512, LANES512>(g, &w, t_len, &mut store, |t0, cb, tile| unsafe {
                    avx512::tile(x.as_ptr().add(t0), g.plane, g.pitch, w.cin, w.data.as_ptr().add(cb * w.cin * 9), tile)
                });
            } else {
                tiles::<CO, LANES>(g, &w, t_len, &mut store, |t0, cb, tile| unsafe {
                    avx2::tile(x.as_ptr().add(t0), g.plane, g.pitch, w.cin, w.data.as_ptr().add(cb * w.cin * 9), tile)
                });
            }
            y
        };
        let (a, b) = (run(true), run(false));
        assert!(a.iter().all(|v| v.is_finite()), "every output stored");
        assert_eq!(a.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), b.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
    }

    /// The vector path against the plain definition, on a grid with a pitch wider than its
    /// rows, channel counts that do not fill a tile, and a last tile that overlaps the one before.
    #[test]
    fn vector_paths_match_the_definition() {
        let (cin, cout, rows, cols, pitch) = (6, 6, 11, 13, 15);
        let g = Grid { plane: rows * pitch + 3, pitch, rows, cols };
        let x = values(cin * g.plane, 1);
        let w = values(cout * cin * 9, 2);
        let (oh, ow) = g.out();
        let mut y = vec![f32::NAN; cout * oh * ow];
        correlate(&x, g, &Packed::forward(&w, cout, cin), |o, oy, ox, v| {
            y[(o * oh + oy) * ow + ox..][..v.len()].copy_from_slice(v);
        });
        for o in 0..cout {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut s = 0.0f64;
                    for i in 0..cin {
                        for t in 0..9 {
                            s += w[(o * cin + i) * 9 + t] as f64 * x[i * g.plane + (oy + t / 3) * pitch + ox + t % 3] as f64;
                        }
                    }
                    let got = y[(o * oh + oy) * ow + ox];
                    assert!((got as f64 - s).abs() < 1e-4, "output ({o}, {oy}, {ox}): {got} vs {s}");
                }
            }
        }
        // The weight gradient: dy on the wide grid, zero past the output's columns and wide_len.
        let dy_plane = g.wide_len().next_multiple_of(8) + 5;
        let mut dy = vec![0.0; cout * dy_plane];
        let d = values(cout * oh * ow, 3);
        for o in 0..cout {
            for oy in 0..oh {
                for ox in 0..ow {
                    dy[o * dy_plane + oy * pitch + ox] = d[(o * oh + oy) * ow + ox];
                }
            }
        }
        let mut acc = GradAcc::new(cout, cin);
        weight_grad(&dy, dy_plane, &x, g, &mut acc);
        let mut dw = vec![0.0; cout * cin * 9];
        acc.finish(&mut dw);
        for o in 0..cout {
            for i in 0..cin {
                for t in 0..9 {
                    let mut s = 0.0f64;
                    for oy in 0..oh {
                        for ox in 0..ow {
                            s += d[(o * oh + oy) * ow + ox] as f64 * x[i * g.plane + (oy + t / 3) * pitch + ox + t % 3] as f64;
                        }
                    }
                    let got = dw[(o * cin + i) * 9 + t];
                    assert!((got as f64 - s).abs() < 1e-3, "dW ({o}, {i}, {t}): {got} vs {s}");
                }
            }
        }
    }
}

#[cfg(test)]
mod speed {
    use super::super::lanes::{self, Lanes, Layout, OutLayout, Padded, Stride};
    use super::super::winograd::{self, Then, Wino};
    use super::*;

    fn gflops(flops: f64, t: std::time::Instant) -> f64 {
        flops / t.elapsed().as_secs_f64() / 1e9
    }

    /// `cargo test --release -p proto direct::speed -- --ignored --nocapture`: GFLOP/s of these
    /// kernels and of the lane kernels (`lanes.rs`, stride 1, channels-last) at the encoders'
    /// stride-1 sizes, 32 → 32 channels: 31×31 in (DrQ's second layer), 15×15 and 13×13 (the
    /// lighter encoder's third and fourth), one image at a time; three interleaved rounds, since
    /// the host is noisy. The input gradient is the same correlation as the forward pass here.
    #[test]
    #[ignore]
    fn kernels_at_the_encoders_sizes() {
        let c = 32;
        for round in 1..=3 {
            for (h, w, n) in [(31, 31, 200), (15, 15, 800), (13, 13, 1000)] {
                let g = Grid::compact(h, w);
                let x: Vec<f32> = (0..c * h * w).map(|i| (i % 7) as f32 * 0.1).collect();
                let wt: Vec<f32> = (0..c * c * 9).map(|i| (i % 5) as f32 * 0.01).collect();
                let p = Packed::forward(&wt, c, c);
                let (oh, ow) = g.out();
                let mut y = vec![0.0; c * oh * ow];
                let flops = 2.0 * (c * c * 9 * oh * ow) as f64 * n as f64;
                let t = std::time::Instant::now();
                for _ in 0..n {
                    correlate(&x, g, &p, |o, oy, ox, v| y[(o * oh + oy) * ow + ox..][..v.len()].copy_from_slice(v));
                }
                let fwd = gflops(flops, t);
                let dy_plane = g.wide_len().next_multiple_of(8);
                let dy = vec![0.5; c * dy_plane];
                let mut acc = GradAcc::new(c, c);
                let t = std::time::Instant::now();
                for _ in 0..n {
                    weight_grad(&dy, dy_plane, &x, g, &mut acc);
                }
                let wg = gflops(flops, t);
                println!("round {round}, {h}×{w} direct: forward {fwd:.1}, weight gradient {wg:.1} GFLOP/s");

                let k = Lanes::new(&wt, c, c, Stride::One);
                let (bias, lin) = (vec![0.1; c], Layout::channels_last(w, c));
                let mut yl = vec![0.0; c * oh * ow];
                let t = std::time::Instant::now();
                for _ in 0..n {
                    lanes::forward(&k, &bias, &x, lin, h, w, &mut yl, OutLayout::ChannelsLast);
                }
                let fwd = gflops(flops, t);
                let mut pad = Padded::default();
                pad.reset(oh, ow, c, Stride::One);
                let mut db = vec![0.0; c];
                pad.fill_from_planes(&y, &mut db);
                let mut dwt = vec![0.0; c * c * 9];
                let t = std::time::Instant::now();
                for _ in 0..n {
                    lanes::weight_grad(&k, &x, lin, h, w, &pad, &mut dwt);
                }
                let wg = gflops(flops, t);
                let mut dx = vec![0.0; c * h * w];
                let t = std::time::Instant::now();
                for _ in 0..n {
                    lanes::input_grad(&k, &pad, h, w, &mut dx);
                }
                let ig = gflops(flops, t);
                println!(
                    "round {round}, {h}×{w} lanes: forward {fwd:.1}, weight gradient {wg:.1}, input gradient {ig:.1} GFLOP/s"
                );

                // Counted as the direct convolution's FLOPs: Winograd does 16 multiplies for 36.
                let kf = Wino::forward(&wt, c, c);
                let t = std::time::Instant::now();
                for _ in 0..n {
                    winograd::correlate(&kf, &x, w * c, oh, ow, Then::BiasRelu(&bias), &mut yl, OutLayout::ChannelsLast);
                }
                let fwd = gflops(flops, t);
                let kg = Wino::input_grad(&wt, c, c);
                let (dyp, pitch, origin) = pad.bordered(oh, ow, c);
                let t = std::time::Instant::now();
                for _ in 0..n {
                    winograd::correlate(&kg, dyp, pitch, h, w, Then::Store, &mut dx, OutLayout::ChannelsLast);
                }
                let ig = gflops(flops, t);
                let mut du = vec![0.0; 16 * c * c];
                let t = std::time::Instant::now();
                for _ in 0..n {
                    winograd::weight_grad((c, c), &x, w * c, (oh, ow), dyp, (origin, pitch), &mut du);
                }
                let wg = gflops(flops, t);
                println!(
                    "round {round}, {h}×{w} winograd: forward {fwd:.1}, weight gradient {wg:.1}, input gradient {ig:.1} GFLOP/s"
                );
            }
        }
    }
}
