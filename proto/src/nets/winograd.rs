//! Stride-1 3×3 correlations by Winograd's F(2×2, 3×3), channels-last (issue 30 item 1).
//!
//! On the lane kernels DrQ's update pair ran at 86–89 % of the matmul ceiling (Zen 3,
//! docs/benchmarks.md) and still only 1.34–1.63× PyTorch: the multiplies themselves were the
//! limit. F(2×2, 3×3) computes a 2×2 block of outputs from a 4×4 block of inputs with 16
//! multiplies per (input, output) channel pair instead of 36: the input block and the kernel are
//! each taken to a 4×4 transform domain (`Bᵀ d B`, `G g Gᵀ`), where the correlation is an
//! element-wise product, summed over input channels — 16 small matmuls of tiles × `cin` by
//! `cin` × `cout` — and brought back by `Aᵀ m A` (Lavin & Gray, 2016). The transforms are
//! additions only, vectorised across 8 channels, so they cost a small part of the matmuls.
//!
//! The same routine serves the forward (bias and ReLU on the way out) and the input gradient,
//! which is the correlation of the output gradient, zero-padded by 2, with the kernel rotated by
//! 180° and its channels swapped ([`Wino::input_grad`]). The weight gradient is the forward's
//! adjoint in the same domain: the input blocks' transforms times the output gradient's
//! (`A dY Aᵀ`), summed over tiles, and `Gᵀ dU G` once per pass ([`weight_grad`]).
//!
//! Measured per kernel at the encoders' sizes (`direct::speed`, Zen 3, one core): 1.5–1.6× the
//! lane kernels' forward, 1.5–1.9× their weight gradient, 1.5–1.6× their input gradient, with
//! the 16 matmuls at ~85 GFLOP/s of the ~90 a core has (`winograd::speed`): the transforms
//! and an odd size's padded last tiles are the rest.

use std::cell::RefCell;

use super::lanes::{OutLayout, volume};

/// Tiles transformed and multiplied together: their transforms (`16 × TILES × channels`) stay
/// in L2 between the three steps.
const TILES: usize = 30;

/// A kernel in the transform domain: `u[(ξ · cin + ci) · cout + co]` for the 16 points ξ.
pub(crate) struct Wino {
    u: Vec<f32>,
    cin: usize,
    cout: usize,
}

impl Wino {
    /// The forward's, from PyTorch's `[cout, cin, 3, 3]`.
    pub fn forward(w: &[f32], cout: usize, cin: usize) -> Self {
        assert_eq!(w.len(), cout * cin * 9, "kernel shape");
        Self::from_taps(cin, cout, |ci, co, t| w[(co * cin + ci) * 9 + t])
    }

    /// The input gradient's, from the forward's `[cout, cin, 3, 3]`: a correlation from `cout`
    /// channels to `cin` with the taps rotated by 180°.
    pub fn input_grad(w: &[f32], cout: usize, cin: usize) -> Self {
        assert_eq!(w.len(), cout * cin * 9, "kernel shape");
        Self::from_taps(cout, cin, |co, ci, t| w[(co * cin + ci) * 9 + 8 - t])
    }

    /// `g(i, o, tap)` the weight from input channel `i` to output `o` at tap `ky · 3 + kx`.
    fn from_taps(cin: usize, cout: usize, g: impl Fn(usize, usize, usize) -> f32) -> Self {
        // G = [[1, 0, 0], [½, ½, ½], [½, −½, ½], [0, 0, 1]].
        let side = |a: f32, b: f32, c: f32| [a, 0.5 * (a + b + c), 0.5 * (a - b + c), c];
        let mut u = vec![0.0; 16 * cin * cout];
        for ci in 0..cin {
            for co in 0..cout {
                let k: [f32; 9] = std::array::from_fn(|t| g(ci, co, t));
                // G g: the columns of each row first, then Gᵀ on the rows of the result.
                let cols: [[f32; 4]; 3] = std::array::from_fn(|r| side(k[3 * r], k[3 * r + 1], k[3 * r + 2]));
                for j in 0..4 {
                    let col = side(cols[0][j], cols[1][j], cols[2][j]);
                    for (i, v) in col.into_iter().enumerate() {
                        u[((4 * i + j) * cin + ci) * cout + co] = v;
                    }
                }
            }
        }
        Self { u, cin, cout }
    }
}

/// Whether these kernels run here for `cin` → `cout` channels (and so for the input gradient
/// from `cout` to `cin`): AVX2 and FMA, whole vectors of both.
pub(crate) fn available(cin: usize, cout: usize) -> bool {
    super::lanes::available(cout, Some(cin))
}

/// What happens to the outputs on the way out.
#[derive(Clone, Copy)]
pub(crate) enum Then<'a> {
    /// The forward's: `max(y + bias, 0)`.
    BiasRelu(&'a [f32]),
    /// The input gradient's: `y` as it is.
    Store,
}

/// The transforms of one block of tiles, reused from call to call on each thread.
#[derive(Default)]
struct Bufs {
    /// `v[(ξ · TILES + t) · cin + ci]`.
    v: Vec<f32>,
    /// `m[(ξ · TILES + t) · cout + co]`.
    m: Vec<f32>,
    /// A 4×4 block that runs past the input's edge, zero there.
    patch: Vec<f32>,
    /// One block's outputs on their way to channel planes.
    tile: Vec<f32>,
}

thread_local! {
    static BUFS: RefCell<Bufs> = RefCell::default();
}

/// The end of the furthest read of `ih` rows of `iw` positions of `cin` channels, `row` values
/// apart, when rows do not overlap; checked, since a product that wrapped in a release build
/// would let the kernels past the bounds their callers assert.
fn input_end(ih: usize, iw: usize, cin: usize, row: usize) -> Option<usize> {
    let width = iw.checked_mul(cin).filter(|&w| row >= w)?;
    ih.checked_sub(1)?.checked_mul(row)?.checked_add(width)
}

/// One image's `y[oy][ox][co] = Σ_{ci, ky, kx} x[(oy + ky) · row + (ox + kx) · cin + ci] ·
/// g[co][ci][ky][kx]` for `oy < oh`, `ox < ow`, then `then`: `x` holds `oh + 2` rows of
/// `ow + 2` channels-last positions, `row` values apart; `out` is laid out as `layout` says.
#[allow(clippy::too_many_arguments)]
pub(crate) fn correlate(k: &Wino, x: &[f32], row: usize, oh: usize, ow: usize, then: Then, out: &mut [f32], layout: OutLayout) {
    let (cin, cout) = (k.cin, k.cout);
    let (ih, iw) = (oh + 2, ow + 2);
    assert!(
        available(cin, cout)
            && input_end(ih, iw, cin, row).is_some_and(|l| l <= x.len())
            && volume([oh, ow, cout]).is_some_and(|n| out.len() >= n)
            && matches!(then, Then::Store) | matches!(then, Then::BiasRelu(b) if b.len() == cout),
        "winograd correlation: {ih}×{iw}×{cin} in ({} values, rows {row} apart) to {oh}×{ow}×{cout} ({} values)",
        x.len(),
        out.len()
    );
    let (th, tw) = (oh.div_ceil(2), ow.div_ceil(2));
    BUFS.with(|b| {
        let mut b = b.borrow_mut();
        let Bufs { v, m, patch, tile } = &mut *b;
        v.resize(16 * TILES * cin, 0.0);
        m.resize(16 * TILES * cout, 0.0);
        tile.resize(4 * cout, 0.0);
        let bias = match then {
            Then::BiasRelu(bias) => bias.as_ptr(),
            Then::Store => std::ptr::null(),
        };
        for t0 in (0..th * tw).step_by(TILES) {
            let n = (th * tw - t0).min(TILES);
            transform_inputs(x, (row, cin, ih, iw), (tw, t0, n), v, patch);
            for xi in 0..16 {
                for r in (0..n).step_by(3) {
                    let p = (n - r).min(3);
                    for cb in (0..cout).step_by(32) {
                        let nv = ((cout - cb) / 8).min(4);
                        // SAFETY: AVX2 checked; `v` read at `(ξ · TILES + r + q) · cin + [0, cin)`,
                        // `u` at `(ξ · cin + ci) · cout + cb + [0, 8 · nv)` with cb + 8 · nv ≤
                        // cout, `m` written at `(ξ · TILES + r + q) · cout + cb + [0, 8 · nv)`,
                        // q < p ≤ n − r: all inside their lengths.
                        #[cfg(target_arch = "x86_64")]
                        unsafe {
                            let a = v.as_ptr().add((xi * TILES + r) * cin);
                            let bm = k.u.as_ptr().add(xi * cin * cout + cb);
                            let c = m.as_mut_ptr().add((xi * TILES + r) * cout + cb);
                            dispatch!(p, nv, avx2::tile, a, cin, bm, cout, c);
                        }
                    }
                }
            }
            for t in 0..n {
                let (y0, x0) = (2 * ((t0 + t) / tw), 2 * ((t0 + t) % tw));
                let (ny, nx) = ((oh - y0).min(2), (ow - x0).min(2));
                let planes = layout == OutLayout::Planes;
                // SAFETY: AVX2 checked; `m` read at `(ξ · TILES + t) · cout + [0, cout)`, `bias`
                // (when not null) has `cout` values (asserted); the outputs written are
                // (y0 + dy, x0 + dx) for dy < ny, dx < nx: inside `out` channels-last (y0 + dy <
                // oh, x0 + dx < ow), or inside `tile` (4 · cout).
                #[cfg(target_arch = "x86_64")]
                unsafe {
                    let (dst, rs) = match planes {
                        false => (out.as_mut_ptr().add((y0 * ow + x0) * cout), ow * cout),
                        true => (tile.as_mut_ptr(), 2 * cout),
                    };
                    avx2::output_tile(m.as_ptr().add(t * cout), TILES * cout, cout, bias, dst, rs, (ny, nx));
                }
                if planes {
                    for (q, vals) in tile.chunks_exact(cout).enumerate().filter(|(q, _)| q / 2 < ny && q % 2 < nx) {
                        let at = (y0 + q / 2) * ow + x0 + q % 2;
                        for (co, &val) in vals.iter().enumerate() {
                            out[co * oh * ow + at] = val;
                        }
                    }
                }
            }
        }
    });
}

/// `Bᵀ d B` of the 4×4 input blocks of tiles `t0..t0 + n` (of `tw` a row) into `v`
/// (`[16][TILES][cin]`); `x` holds `ih` rows of `iw` positions of `cin` channels, `row` apart.
fn transform_inputs(
    x: &[f32],
    (row, cin, ih, iw): (usize, usize, usize, usize),
    (tw, t0, n): (usize, usize, usize),
    v: &mut [f32],
    patch: &mut Vec<f32>,
) {
    // A block's positions from its first: inside `x`, and inside `patch` for the blocks that
    // run past the edge.
    let inner: [usize; 16] = std::array::from_fn(|p| (p / 4) * row + (p % 4) * cin);
    let packed: [usize; 16] = std::array::from_fn(|p| p * cin);
    patch.resize(16 * cin, 0.0);
    assert!(
        super::lanes::available(cin, None)
            && v.len() >= 16 * TILES * cin
            && n <= TILES
            && input_end(ih, iw, cin, row).is_some_and(|l| l <= x.len()),
        "winograd input transform: {ih}×{iw}×{cin} in ({} values, rows {row} apart), {n} tiles",
        x.len()
    );
    for t in 0..n {
        let (y0, x0) = (2 * ((t0 + t) / tw), 2 * ((t0 + t) % tw));
        let (base, offs) = if y0 + 3 < ih && x0 + 3 < iw {
            (x[y0 * row + x0 * cin..].as_ptr(), &inner)
        } else {
            // An odd size's last blocks: zeros past the edge, which reach only the outputs past
            // it.
            for (p, dst) in patch.chunks_exact_mut(cin).enumerate() {
                let (y, xx) = (y0 + p / 4, x0 + p % 4);
                match y < ih && xx < iw {
                    true => dst.copy_from_slice(&x[y * row + xx * cin..][..cin]),
                    false => dst.fill(0.0),
                }
            }
            (patch.as_ptr(), &packed)
        };
        // SAFETY: AVX2 checked (`available`); `base + offs[p] + [0, cin)` is
        // inside `x` (an inner block ends at (y0 + 3) · row + (x0 + 3) · cin + cin ≤ `input_end`)
        // or inside `patch`; `v` written at `(ξ · TILES + t) · cin +
        // [0, cin)` with t < TILES (asserted).
        #[cfg(target_arch = "x86_64")]
        unsafe {
            avx2::input_tile(base, offs, cin, v.as_mut_ptr().add(t * cin), TILES * cin);
        }
    }
}

/// Adds into `du` (`[16][cin][cout]`, the transform domain: [`add_weight_grad`] brings it
/// back) one image's weight gradient of the stride-1 layer whose input `x` is laid out as in
/// [`correlate`] (`oh + 2` rows of `ow + 2` positions, `row` apart): `dy` the output gradient,
/// channels-last, output (oy, ox) at `dy[first + oy · dy_row + ox · cout..]`, and zero one
/// row and one column past the output (the border of [`super::lanes::Padded`]). The adjoint of
/// the forward's F(2×2, 3×3): `dU[ξ] = Σ_tiles Vᵀ (A dY Aᵀ)`, `dg = Gᵀ dU G`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn weight_grad(
    (cin, cout): (usize, usize),
    x: &[f32],
    row: usize,
    (oh, ow): (usize, usize),
    dy: &[f32],
    (first, dy_row): (usize, usize),
    du: &mut [f32],
) {
    let (ih, iw) = (oh + 2, ow + 2);
    // The end of the furthest output gradient read: (oh, ow) rounded up to odd.
    let dy_last = oh
        .checked_next_multiple_of(2)
        .and_then(|h| h.checked_sub(1)?.checked_mul(dy_row)?.checked_add(ow.checked_next_multiple_of(2)?.checked_mul(cout)?));
    assert!(
        available(cin, cout)
            && input_end(ih, iw, cin, row).is_some_and(|l| l <= x.len())
            && (ow + 1).checked_mul(cout).is_some_and(|w| dy_row >= w)
            && dy_last.and_then(|l| l.checked_add(first)).is_some_and(|l| l <= dy.len())
            && du.len() == 16 * cin * cout,
        "winograd weight gradient: {ih}×{iw}×{cin} in ({} values, rows {row} apart), {oh}×{ow}×{cout} output gradient \
         ({} values from {first}, rows {dy_row} apart), {} gradient values",
        x.len(),
        dy.len(),
        du.len()
    );
    let (th, tw) = (oh.div_ceil(2), ow.div_ceil(2));
    BUFS.with(|b| {
        let mut b = b.borrow_mut();
        let Bufs { v, m, patch, .. } = &mut *b;
        v.resize(16 * TILES * cin, 0.0);
        m.resize(16 * TILES * cout, 0.0);
        for t0 in (0..th * tw).step_by(TILES) {
            let n = (th * tw - t0).min(TILES);
            transform_inputs(x, (row, cin, ih, iw), (tw, t0, n), v, patch);
            for t in 0..n {
                let (y0, x0) = (2 * ((t0 + t) / tw), 2 * ((t0 + t) % tw));
                // SAFETY: AVX2 checked; `dy` read at `first + (y0 + dy) · dy_row + (x0 + dx) ·
                // cout + [0, cout)` for dy, dx < 2, at most `first + dy_last` (asserted);
                // `m` written at `(ξ · TILES + t) · cout + [0, cout)`.
                #[cfg(target_arch = "x86_64")]
                unsafe {
                    let d = dy.as_ptr().add(first + y0 * dy_row + x0 * cout);
                    avx2::grad_tile(d, dy_row, cout, m.as_mut_ptr().add(t * cout), TILES * cout);
                }
            }
            for xi in 0..16 {
                for c0 in (0..cin).step_by(3) {
                    let p = (cin - c0).min(3);
                    for cb in (0..cout).step_by(32) {
                        let nv = ((cout - cb) / 8).min(4);
                        // SAFETY: AVX2 checked; `v` read at `(ξ · TILES + t) · cin + c0 + q`,
                        // `m` at `(ξ · TILES + t) · cout + cb + [0, 8 · nv)` for t < n, q < p;
                        // `du` at `(ξ · cin + c0 + q) · cout + cb + [0, 8 · nv)`: all inside.
                        #[cfg(target_arch = "x86_64")]
                        unsafe {
                            let a = v.as_ptr().add(xi * TILES * cin + c0);
                            let g = m.as_ptr().add(xi * TILES * cout + cb);
                            let acc = du.as_mut_ptr().add((xi * cin + c0) * cout + cb);
                            dispatch!(p, nv, avx2::tile_t, n, a, cin, g, cout, acc);
                        }
                    }
                }
            }
        }
    });
}

/// Adds `Gᵀ du G` (a weight gradient in [`weight_grad`]'s transform domain) into PyTorch's
/// `[cout, cin, 3, 3]`.
pub(crate) fn add_weight_grad(du: &[f32], cin: usize, cout: usize, dw: &mut [f32]) {
    assert!(du.len() == 16 * cin * cout && dw.len() == 9 * cin * cout, "weight gradient shapes");
    // Gᵀ = [[1, ½, ½, 0], [0, ½, −½, 0], [0, ½, ½, 1]].
    let side = |u: [f32; 4]| [u[0] + 0.5 * (u[1] + u[2]), 0.5 * (u[1] - u[2]), 0.5 * (u[1] + u[2]) + u[3]];
    for ci in 0..cin {
        for co in 0..cout {
            let at = |xi: usize| du[(xi * cin + ci) * cout + co];
            // Gᵀ on each column (i), then on the rows of the result (j).
            let rows: [[f32; 4]; 3] = {
                let cols: [[f32; 3]; 4] = std::array::from_fn(|j| side([at(j), at(4 + j), at(8 + j), at(12 + j)]));
                std::array::from_fn(|ky| [cols[0][ky], cols[1][ky], cols[2][ky], cols[3][ky]])
            };
            for (ky, r) in rows.into_iter().enumerate() {
                for (kx, v) in side(r).into_iter().enumerate() {
                    dw[(co * cin + ci) * 9 + ky * 3 + kx] += v;
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    // No closures here: intrinsics called from one would not be inlined with these features.

    /// `v[ξ · vs + c..]` = `Bᵀ d B` at ξ for every 8 channels `c`, `d` the 16 positions
    /// `x + offs[p]`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn input_tile(x: *const f32, offs: &[usize; 16], cin: usize, v: *mut f32, vs: usize) {
        // SAFETY (every pointer below): within the bounds `super::correlate` states.
        unsafe {
            for c in (0..cin).step_by(8) {
                let mut d = [_mm256_setzero_ps(); 16];
                for p in 0..16 {
                    d[p] = _mm256_loadu_ps(x.add(offs[p] + c));
                }
                // Bᵀ = [[1, 0, −1, 0], [0, 1, 1, 0], [0, −1, 1, 0], [0, 1, 0, −1]], on the rows
                // then on the columns.
                let mut t = [_mm256_setzero_ps(); 16];
                for j in 0..4 {
                    let (d0, d1, d2, d3) = (d[j], d[4 + j], d[8 + j], d[12 + j]);
                    t[j] = _mm256_sub_ps(d0, d2);
                    t[4 + j] = _mm256_add_ps(d1, d2);
                    t[8 + j] = _mm256_sub_ps(d2, d1);
                    t[12 + j] = _mm256_sub_ps(d1, d3);
                }
                for i in 0..4 {
                    let (t0, t1, t2, t3) = (t[4 * i], t[4 * i + 1], t[4 * i + 2], t[4 * i + 3]);
                    _mm256_storeu_ps(v.add(4 * i * vs + c), _mm256_sub_ps(t0, t2));
                    _mm256_storeu_ps(v.add((4 * i + 1) * vs + c), _mm256_add_ps(t1, t2));
                    _mm256_storeu_ps(v.add((4 * i + 2) * vs + c), _mm256_sub_ps(t2, t1));
                    _mm256_storeu_ps(v.add((4 * i + 3) * vs + c), _mm256_sub_ps(t1, t3));
                }
            }
        }
    }

    /// `Aᵀ m A` for every 8 of `cout` channels, `m` at ξ read at `m[ξ · ms..]`, plus `bias` and
    /// ReLU unless it is null: output (dy, dx) stored at `dst + dy · rs + dx · cout` for dy <
    /// ny, dx < nx.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn output_tile(
        m: *const f32,
        ms: usize,
        cout: usize,
        bias: *const f32,
        dst: *mut f32,
        rs: usize,
        (ny, nx): (usize, usize),
    ) {
        // SAFETY (every pointer below): within the bounds `super::correlate` states.
        unsafe {
            let zero = _mm256_setzero_ps();
            for c in (0..cout).step_by(8) {
                let mut v = [zero; 16];
                for (xi, vx) in v.iter_mut().enumerate() {
                    *vx = _mm256_loadu_ps(m.add(xi * ms + c));
                }
                // Aᵀ = [[1, 1, 1, 0], [0, 1, −1, −1]].
                let mut s = [[zero; 4]; 2];
                for j in 0..4 {
                    let (m0, m1, m2, m3) = (v[j], v[4 + j], v[8 + j], v[12 + j]);
                    s[0][j] = _mm256_add_ps(_mm256_add_ps(m0, m1), m2);
                    s[1][j] = _mm256_sub_ps(_mm256_sub_ps(m1, m2), m3);
                }
                let b = if bias.is_null() { zero } else { _mm256_loadu_ps(bias.add(c)) };
                for (r, sr) in s.iter().enumerate().take(ny) {
                    let mut y =
                        [_mm256_add_ps(_mm256_add_ps(sr[0], sr[1]), sr[2]), _mm256_sub_ps(_mm256_sub_ps(sr[1], sr[2]), sr[3])];
                    if !bias.is_null() {
                        for yv in &mut y {
                            *yv = _mm256_max_ps(_mm256_add_ps(*yv, b), zero);
                        }
                    }
                    for (q, yv) in y.iter().enumerate().take(nx) {
                        _mm256_storeu_ps(dst.add(r * rs + q * cout + c), *yv);
                    }
                }
            }
        }
    }

    /// `m[ξ · ms + c..]` = `A dY Aᵀ` at ξ for every 8 channels `c` of `cout`, `dY` the 2×2
    /// output gradient at `dy`, `dy + cout`, `dy + row`, `dy + row + cout`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn grad_tile(dy: *const f32, row: usize, cout: usize, m: *mut f32, ms: usize) {
        // SAFETY (every pointer below): within the bounds `super::weight_grad` states.
        unsafe {
            for c in (0..cout).step_by(8) {
                let (d00, d01) = (_mm256_loadu_ps(dy.add(c)), _mm256_loadu_ps(dy.add(cout + c)));
                let (d10, d11) = (_mm256_loadu_ps(dy.add(row + c)), _mm256_loadu_ps(dy.add(row + cout + c)));
                // A = Aᵀᵀ takes (d0, d1) to (d0, d0 + d1, d0 − d1, −d1): on the columns (the
                // two rows at once), then on the rows.
                let zero = _mm256_setzero_ps();
                let r0 = [d00, _mm256_add_ps(d00, d01), _mm256_sub_ps(d00, d01), _mm256_sub_ps(zero, d01)];
                let r1 = [d10, _mm256_add_ps(d10, d11), _mm256_sub_ps(d10, d11), _mm256_sub_ps(zero, d11)];
                for j in 0..4 {
                    let (a, b) = (r0[j], r1[j]);
                    _mm256_storeu_ps(m.add(j * ms + c), a);
                    _mm256_storeu_ps(m.add((4 + j) * ms + c), _mm256_add_ps(a, b));
                    _mm256_storeu_ps(m.add((8 + j) * ms + c), _mm256_sub_ps(a, b));
                    _mm256_storeu_ps(m.add((12 + j) * ms + c), _mm256_sub_ps(zero, b));
                }
            }
        }
    }

    /// `acc[q · ldg + 8j..] += Σ_{t < k} a[t · lda + q] · g[t · ldg + 8j..]` for q < P, j < NV:
    /// a block of `Aᵀ G`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn tile_t<const P: usize, const NV: usize>(
        k: usize,
        a: *const f32,
        lda: usize,
        g: *const f32,
        ldg: usize,
        acc: *mut f32,
    ) {
        // SAFETY: within the bounds `super::weight_grad` states.
        unsafe {
            let mut s = [[_mm256_setzero_ps(); NV]; P];
            for t in 0..k {
                let (at, gt) = (a.add(t * lda), g.add(t * ldg));
                let mut av = [_mm256_setzero_ps(); P];
                for (q, aq) in av.iter_mut().enumerate() {
                    *aq = _mm256_broadcast_ss(&*at.add(q));
                }
                for j in 0..NV {
                    let gv = _mm256_loadu_ps(gt.add(8 * j));
                    for q in 0..P {
                        s[q][j] = _mm256_fmadd_ps(av[q], gv, s[q][j]);
                    }
                }
            }
            for (q, row) in s.iter().enumerate() {
                for (j, &v) in row.iter().enumerate() {
                    let p = acc.add(q * ldg + 8 * j);
                    _mm256_storeu_ps(p, _mm256_add_ps(_mm256_loadu_ps(p), v));
                }
            }
        }
    }

    /// `c[q · ldb + 8j..] = Σ_r a[q · lda + r] · b[r · ldb + 8j..]` for q < P, j < NV, r < lda.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn tile<const P: usize, const NV: usize>(
        a: *const f32,
        lda: usize,
        b: *const f32,
        ldb: usize,
        c: *mut f32,
    ) {
        // SAFETY: within the bounds `super::correlate` states (`c`'s rows are `ldb` apart: both
        // are `cout`).
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); NV]; P];
            for r in 0..lda {
                let br = b.add(r * ldb);
                let mut av = [_mm256_setzero_ps(); P];
                for (q, aq) in av.iter_mut().enumerate() {
                    *aq = _mm256_broadcast_ss(&*a.add(q * lda + r));
                }
                for k in 0..NV {
                    let bv = _mm256_loadu_ps(br.add(8 * k));
                    for q in 0..P {
                        acc[q][k] = _mm256_fmadd_ps(av[q], bv, acc[q][k]);
                    }
                }
            }
            for (q, row) in acc.iter().enumerate() {
                for (k, &v) in row.iter().enumerate() {
                    _mm256_storeu_ps(c.add(q * ldb + 8 * k), v);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: usize) -> Vec<f32> {
        (0..n).map(|i| (((i * 37 + seed * 11) % 29) as f32 - 14.0) / 17.0).collect()
    }

    /// Both uses against the definitions (in f64): the forward to both layouts with bias and
    /// ReLU, from a row pitch wider than the image (as the padded output gradient has), and the
    /// input gradient's kernel; odd and even sizes (an odd one's last tile reads the zeros), a
    /// 1-wide output, more tiles than one block, and channel counts that leave partial tiles.
    #[test]
    fn winograd_matches_the_definition() {
        assert!(available(8, 8), "this suite runs on x86-64 with AVX2 and FMA (the project's floor)");
        let cases = [(8, 8, 5, 5), (16, 40, 13, 12), (32, 32, 29, 29), (24, 16, 4, 3), (8, 24, 3, 9), (40, 8, 8, 8)];
        for (cin, cout, h, w) in cases {
            let (oh, ow) = (h - 2, w - 2);
            let pitch = (w + 1) * cin;
            let x = values(h * pitch, 2);
            let wt = values(cout * cin * 9, 1);
            let bias = values(cout, 3);
            let what = format!("{cin}→{cout} at {h}×{w}");
            let mut want = vec![0.0f32; oh * ow * cout];
            let mut want_dx = vec![0.0f64; oh * ow * cout];
            for oy in 0..oh {
                for ox in 0..ow {
                    for co in 0..cout {
                        let mut s = 0.0f64;
                        for ci in 0..cin {
                            for t in 0..9 {
                                let xv = x[(oy + t / 3) * pitch + (ox + t % 3) * cin + ci] as f64;
                                s += wt[(co * cin + ci) * 9 + t] as f64 * xv;
                            }
                        }
                        want[(oy * ow + ox) * cout + co] = (s as f32 + bias[co]).max(0.0);
                    }
                }
            }
            let k = Wino::forward(&wt, cout, cin);
            let mut got = vec![f32::NAN; oh * ow * cout];
            correlate(&k, &x, pitch, oh, ow, Then::BiasRelu(&bias), &mut got, OutLayout::ChannelsLast);
            close(&got, &want, &format!("{what}: forward channels-last"));
            let mut got = vec![f32::NAN; oh * ow * cout];
            correlate(&k, &x, pitch, oh, ow, Then::BiasRelu(&bias), &mut got, OutLayout::Planes);
            let planes: Vec<f32> = (0..oh * ow * cout).map(|i| want[(i % (oh * ow)) * cout + i / (oh * ow)]).collect();
            close(&got, &planes, &format!("{what}: forward to planes"));

            // The input gradient's kernel reads `x` as the output gradient of a layer from `cout`
            // channels to `cin` (here its `cin`, `cout` swapped): rotated taps, swapped channels.
            let (gin, gout) = (cin, cout);
            let wg = values(gin * gout * 9, 4);
            let k = Wino::input_grad(&wg, gin, gout);
            for oy in 0..oh {
                for ox in 0..ow {
                    for c in 0..gout {
                        let mut s = 0.0f64;
                        for i in 0..gin {
                            for t in 0..9 {
                                let xv = x[(oy + t / 3) * pitch + (ox + t % 3) * cin + i] as f64;
                                s += wg[(i * gout + c) * 9 + 8 - t] as f64 * xv;
                            }
                        }
                        want_dx[(oy * ow + ox) * cout + c] = s;
                    }
                }
            }
            let mut got = vec![f32::NAN; oh * ow * cout];
            correlate(&k, &x, pitch, oh, ow, Then::Store, &mut got, OutLayout::ChannelsLast);
            let want_dx: Vec<f32> = want_dx.into_iter().map(|v| v as f32).collect();
            close(&got, &want_dx, &format!("{what}: input gradient's kernel"));
        }
    }

    /// The weight gradient against its definition, `dw[co][ci][ky][kx] = Σ dy[oy][ox][co] ·
    /// x[oy + ky][ox + kx][ci]`, from an output gradient with a zero border of 2 (as
    /// [`super::super::lanes::Padded`] has at stride 1), at odd and even sizes, more tiles than
    /// one block, and channel counts that leave partial tiles; added to what `dw` held.
    #[test]
    fn the_winograd_weight_gradient_matches_the_definition() {
        let cases = [(8, 8, 5, 5), (16, 40, 13, 12), (32, 32, 29, 29), (24, 16, 4, 3), (8, 24, 3, 9), (40, 8, 8, 8)];
        for (cin, cout, h, w) in cases {
            let (oh, ow) = (h - 2, w - 2);
            let pitch = (w + 1) * cin;
            let x = values(h * pitch, 2);
            let dyv = values(oh * ow * cout, 5);
            let dy_row = (ow + 4) * cout;
            let mut dy = vec![0.0; (oh + 4) * dy_row];
            for (p, g) in dyv.chunks_exact(cout).enumerate() {
                dy[(p / ow + 2) * dy_row + (p % ow + 2) * cout..][..cout].copy_from_slice(g);
            }
            let mut want = vec![0.0f64; cout * cin * 9];
            for oy in 0..oh {
                for ox in 0..ow {
                    for co in 0..cout {
                        let g = dyv[(oy * ow + ox) * cout + co] as f64;
                        for ci in 0..cin {
                            for t in 0..9 {
                                want[(co * cin + ci) * 9 + t] += g * x[(oy + t / 3) * pitch + (ox + t % 3) * cin + ci] as f64;
                            }
                        }
                    }
                }
            }
            let mut du = vec![0.0; 16 * cin * cout];
            weight_grad((cin, cout), &x, pitch, (oh, ow), &dy, (2 * dy_row + 2 * cout, dy_row), &mut du);
            let mut dw = vec![1.0; cout * cin * 9];
            add_weight_grad(&du, cin, cout, &mut dw);
            let want: Vec<f32> = want.into_iter().map(|v| 1.0 + v as f32).collect();
            close(&dw, &want, &format!("{cin}→{cout} at {h}×{w}: weight gradient"));
        }
    }

    fn close(a: &[f32], b: &[f32], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: length");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= 1e-4 * (1.0 + y.abs()), "{what}[{i}]: {x} against {y}");
        }
    }
}

#[cfg(test)]
mod speed {
    use super::*;

    /// `cargo test --release -p proto winograd::speed -- --ignored --nocapture`: where one
    /// DrQ-sized correlation's time goes (29×29 outputs, 32 → 32 channels): the whole, and its
    /// three steps alone, each over the same number of tiles.
    #[test]
    #[ignore]
    fn where_the_time_goes() {
        let (c, oh, n) = (32, 29usize, 300);
        // The tiles below are all whole (the last row and column of 29 outputs is half a
        // tile's), so the input is one row and column more than `correlate`'s.
        let h = 2 * oh.div_ceil(2) + 2;
        let x: Vec<f32> = (0..c * h * h).map(|i| (i % 7) as f32 * 0.1).collect();
        let wt: Vec<f32> = (0..c * c * 9).map(|i| (i % 5) as f32 * 0.01).collect();
        let k = Wino::forward(&wt, c, c);
        let bias = vec![0.1; c];
        let mut y = vec![0.0; c * oh * oh];
        let tiles = oh.div_ceil(2).pow(2);
        let ms = |t: std::time::Instant| t.elapsed().as_secs_f64() * 1e3 / n as f64;
        for round in 1..=3 {
            let t = std::time::Instant::now();
            for _ in 0..n {
                correlate(&k, &x, h * c, oh, oh, Then::BiasRelu(&bias), &mut y, OutLayout::ChannelsLast);
            }
            let whole = ms(t);
            let (mut v, mut m) = (vec![0.5f32; 16 * TILES * c], vec![0.0f32; 16 * TILES * c]);
            let offs: [usize; 16] = std::array::from_fn(|p| (p / 4) * h * c + (p % 4) * c);
            let t = std::time::Instant::now();
            for _ in 0..n {
                for t in 0..tiles {
                    // SAFETY: AVX2 (the suite's floor); inside `x`, `v` as in `correlate`.
                    unsafe {
                        avx2::input_tile(
                            x.as_ptr().add((t / 15) * 2 * h * c + (t % 15) * 2 * c),
                            &offs,
                            c,
                            v.as_mut_ptr().add((t % TILES) * c),
                            TILES * c,
                        )
                    };
                }
            }
            let input = ms(t);
            let t = std::time::Instant::now();
            for _ in 0..n {
                for _ in 0..tiles.div_ceil(TILES) {
                    for xi in 0..16 {
                        for r in (0..TILES).step_by(3) {
                            // SAFETY: as in `correlate`, for a whole block.
                            unsafe {
                                avx2::tile::<3, 4>(
                                    v.as_ptr().add((xi * TILES + r) * c),
                                    c,
                                    k.u.as_ptr().add(xi * c * c),
                                    c,
                                    m.as_mut_ptr().add((xi * TILES + r) * c),
                                )
                            };
                        }
                    }
                }
            }
            let gemm = ms(t);
            let t = std::time::Instant::now();
            for _ in 0..n {
                for t in 0..tiles {
                    // SAFETY: as in `correlate`.
                    unsafe {
                        avx2::output_tile(
                            m.as_ptr().add((t % TILES) * c),
                            TILES * c,
                            c,
                            bias.as_ptr(),
                            y.as_mut_ptr().add(((t / 15) * 2 * oh + (t % 15) * 2).min(oh * oh - oh - 2) * c),
                            oh * c,
                            (2, 2),
                        )
                    };
                }
            }
            let output = ms(t);
            println!(
                "round {round}: whole {whole:.3} ms, input transform {input:.3}, matmuls {gemm:.3}, output transform {output:.3}"
            );
        }
    }
}
