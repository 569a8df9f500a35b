//! 3×3 convolutions (stride 1 or 2) with the output channels in the vector lanes (issue 30
//! item 1).
//!
//! im2col + gemm ran the lighter encoder's two strided layers at 20–23 GFLOP/s on a contended
//! Zen 2 core where the direct kernels ran 51–89 (`conv::speed`, `direct::speed`): every input
//! copied nine times, and an inner dimension of 27 (3 channels × 9 taps) at the first layer.
//! Here a tile holds up to 3 output positions × 32 output channels in 12 AVX2 accumulators, and
//! every (input channel, tap) broadcasts one input value per position into 4 vectors of weights:
//! nothing is copied, and the stride costs nothing, since each input value is a scalar load from
//! whatever layout it is in. Between two layers the activations are channels-last (`[y][x][c]`),
//! so the stores, the weight gradient's loads and the input gradient's stores are whole
//! vectors; the last layer writes the channel planes the linear layer after it reads.
//!
//! The gradients run the same way: the weight gradient is a tile of 3 (channel, tap) rows × 32
//! output channels summed over every position; the input gradient gathers, for 3 input
//! positions of one row and one column parity (which taps reach a position depends only on the
//! parities of its row and column), over the output gradient zero-padded by one on every side,
//! so that no tap needs a bounds check.

/// Where value `(c, y, x)` of one image is: `c · c + y · y + x · x` (the fields are strides).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Layout {
    pub c: usize,
    pub y: usize,
    pub x: usize,
}

impl Layout {
    /// PyTorch's `[c, h, w]`.
    pub fn planes(h: usize, w: usize) -> Self {
        Self { c: h * w, y: w, x: 1 }
    }

    /// `[h, w, c]`.
    pub fn channels_last(w: usize, c: usize) -> Self {
        Self { c: 1, y: w * c, x: c }
    }

    /// Offsets of the `cin × 9` (channel, tap) rows from a position's first tap.
    fn taps(&self, cin: usize) -> Vec<usize> {
        let at = |c: usize, t: usize| {
            let off = c.checked_mul(self.c)?.checked_add((t / 3).checked_mul(self.y)?)?;
            off.checked_add((t % 3).checked_mul(self.x)?)
        };
        (0..cin).flat_map(|c| (0..9).map(move |t| at(c, t).expect("a layout whose offsets fit in usize"))).collect()
    }
}

/// A layer's stride: the only two the encoders have.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Stride {
    One = 1,
    Two = 2,
}

impl Stride {
    pub fn of(stride: usize) -> Option<Self> {
        match stride {
            1 => Some(Self::One),
            2 => Some(Self::Two),
            _ => None,
        }
    }

    fn get(self) -> usize {
        self as usize
    }

    /// The zero border around an output gradient that lets every input's taps read it without
    /// bounds checks: input `y` reads padded output row `(y + 2 − ky) / s`, so stride 1 reaches
    /// 2 rows past either edge and stride 2 one.
    fn border(self) -> usize {
        match self {
            Self::One => 2,
            Self::Two => 1,
        }
    }
}

/// Output size of a 3×3 convolution without padding.
pub(crate) fn out_hw(h: usize, w: usize, s: Stride) -> (usize, usize) {
    // Below 3 the subtraction would wrap, and every bound asserted below with it.
    assert!(h >= 3 && w >= 3, "a {h}×{w} input has no 3×3 output");
    ((h - 3) / s.get() + 1, (w - 3) / s.get() + 1)
}

/// The furthest offset into `x` a tile reads for an `oh × ow` output, `None` if it overflows.
fn reach(oh: usize, ow: usize, s: Stride, lin: Layout, offs: &[usize]) -> Option<usize> {
    let rows = (oh - 1).checked_mul(s.get())?.checked_mul(lin.y)?;
    let cols = (ow - 1).checked_mul(s.get())?.checked_mul(lin.x)?;
    rows.checked_add(cols)?.checked_add(offs.last().copied().unwrap_or(0))
}

/// The number of values of a shape, `None` if it overflows.
pub(crate) fn volume(dims: [usize; 3]) -> Option<usize> {
    dims.into_iter().try_fold(1usize, usize::checked_mul)
}

/// Whether these kernels run here for a layer of `cout` outputs (and, when its input gradient
/// is needed, `cin` inputs): AVX2 and FMA, and whole vectors of channels.
pub(crate) fn available(cout: usize, cin: Option<usize>) -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        cout % 8 == 0
            && cin.is_none_or(|c| c % 8 == 0)
            && std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (cout, cin);
        false
    }
}

/// A layer's kernel in the two layouts the tiles read: `fwd[(ci · 9 + tap) · cout + co]` and,
/// for the input gradient, `bwd[(tap · cout + co) · cin + ci]`.
pub(crate) struct Lanes {
    fwd: Vec<f32>,
    bwd: Vec<f32>,
    cin: usize,
    cout: usize,
    pub stride: Stride,
}

impl Lanes {
    /// From PyTorch's `[cout, cin, 3, 3]`.
    pub fn new(w: &[f32], cout: usize, cin: usize, stride: Stride) -> Self {
        assert_eq!(w.len(), cout * cin * 9, "kernel shape");
        let (mut fwd, mut bwd) = (vec![0.0; w.len()], vec![0.0; w.len()]);
        for co in 0..cout {
            for ci in 0..cin {
                for t in 0..9 {
                    let v = w[(co * cin + ci) * 9 + t];
                    fwd[(ci * 9 + t) * cout + co] = v;
                    bwd[(t * cout + co) * cin + ci] = v;
                }
            }
        }
        Self { fwd, bwd, cin, cout, stride }
    }
}

/// An output gradient `[oh + 2b][ow + 2b][cout]`, channels-last and zero-padded by the border
/// `b` its stride needs on every side ([`Stride::border`]: the input gradient's taps then need
/// no bounds checks).
#[derive(Default)]
pub(crate) struct Padded {
    /// Private: the kernels' raw reads rely on its length matching the shape ([`Padded::fits`]).
    data: Vec<f32>,
    oh: usize,
    ow: usize,
    c: usize,
    b: usize,
}

impl Padded {
    /// Sized for `oh × ow × c` of a layer of stride `s`; zeroed only when the shape changes,
    /// since every image writes the same interior positions and the border stays zero.
    pub fn reset(&mut self, oh: usize, ow: usize, c: usize, s: Stride) {
        let b = s.border();
        let len = (oh + 2 * b) * (ow + 2 * b) * c;
        if (self.oh, self.ow, self.c, self.b) != (oh, ow, c, b) || self.data.len() != len {
            self.data.clear();
            self.data.resize(len, 0.0);
            (self.oh, self.ow, self.c, self.b) = (oh, ow, c, b);
        }
    }

    /// Whether this holds an `oh × ow × c` gradient with stride `s`'s border.
    fn fits(&self, oh: usize, ow: usize, c: usize, s: Stride) -> bool {
        let b = s.border();
        (self.oh, self.ow, self.c, self.b) == (oh, ow, c, b) && self.data.len() == (oh + 2 * b) * (ow + 2 * b) * c
    }

    /// A stride-1 layer's `oh × ow × c` gradient inside its zero border of 2, for
    /// [`super::winograd`]'s readers, which read the border too: the whole buffer, its row
    /// pitch and where output (0, 0)'s values start. Panics on any other shape, since a buffer
    /// of the right length but another shape would give wrong gradients, not a fault.
    pub fn bordered(&self, oh: usize, ow: usize, c: usize) -> (&[f32], usize, usize) {
        assert!(
            self.fits(oh, ow, c, Stride::One),
            "padded gradient {}×{}×{} (border {}) read as {oh}×{ow}×{c} of a stride-1 layer",
            self.oh,
            self.ow,
            self.c,
            self.b
        );
        (&self.data, self.pitch(), self.index(0, 0))
    }

    /// Values a padded row apart.
    fn pitch(&self) -> usize {
        (self.ow + 2 * self.b) * self.c
    }

    /// Where output `(oy, ox)`'s values start.
    fn index(&self, oy: usize, ox: usize) -> usize {
        (oy + self.b) * self.pitch() + (ox + self.b) * self.c
    }

    /// The `c` values at output `(oy, ox)`.
    pub fn at(&mut self, oy: usize, ox: usize) -> &mut [f32] {
        // Past the interior is the zero border that `input_grad` reads without bounds checks.
        assert!(oy < self.oh && ox < self.ow, "output ({oy}, {ox}) of {}×{}", self.oh, self.ow);
        let i = self.index(oy, ox);
        &mut self.data[i..i + self.c]
    }

    /// From channel planes `[c][oh · ow]`, adding each channel's sum into `db`.
    pub fn fill_from_planes(&mut self, dy: &[f32], db: &mut [f32]) {
        let (oh, ow, c) = (self.oh, self.ow, self.c);
        for (co, plane) in dy.chunks_exact(oh * ow).take(c).enumerate() {
            db[co] += super::direct::sum(plane);
            for oy in 0..oh {
                for ox in 0..ow {
                    let i = self.index(oy, ox);
                    self.data[i + co] = plane[oy * ow + ox];
                }
            }
        }
    }
}

/// How [`forward`] lays out its output: for another lane layer, or as the channel planes the
/// direct kernels and the linear layer read.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum OutLayout {
    /// `[oh][ow][cout]`.
    ChannelsLast,
    /// `[cout][oh][ow]`.
    Planes,
}

/// One image's convolution (of `k`'s stride), bias and ReLU: `x` laid out as `lin` with `k.cin`
/// channels of `h × w`, `out` as `layout` says.
#[allow(clippy::too_many_arguments)]
pub(crate) fn forward(k: &Lanes, bias: &[f32], x: &[f32], lin: Layout, h: usize, w: usize, out: &mut [f32], layout: OutLayout) {
    let s = k.stride;
    let (oh, ow) = out_hw(h, w, s);
    let (cout, st) = (k.cout, s.get());
    let offs = lin.taps(k.cin);
    let (last, need) = (reach(oh, ow, s, lin, &offs), volume([oh, ow, cout]));
    assert!(
        available(cout, None) && last.is_some_and(|l| l < x.len()) && need.is_some_and(|n| out.len() >= n) && bias.len() == cout,
        "lane forward, stride {st}: {h}×{w}×{} in ({} values, furthest read {last:?}) to {oh}×{ow}×{cout} ({} values), {} biases",
        k.cin,
        x.len(),
        out.len(),
        bias.len()
    );
    let planes = layout == OutLayout::Planes;
    let mut tile = [0.0f32; 3 * 32];
    for oy in 0..oh {
        for ox in (0..ow).step_by(3) {
            let p = (ow - ox).min(3);
            let base = st * oy * lin.y + st * ox * lin.x;
            for cb in (0..cout).step_by(32) {
                let nv = ((cout - cb) / 8).min(4);
                let (dst, ps) = match planes {
                    false => (out[(oy * ow + ox) * cout + cb..].as_mut_ptr(), cout),
                    true => (tile.as_mut_ptr(), 32),
                };
                // SAFETY: AVX2 and FMA were checked (`available`). The tile reads `x` at `base +
                // q · st · lin.x + offs[r]` for q < p, at most `last` (asserted inside `x`, computed
                // without overflow);
                // `fwd` at `r · cout + cb + [0, 8 · nv)` and `bias` at `cb + [0, 8 · nv)`, with
                // cb + 8 · nv ≤ cout; `dst` at `q · ps + [0, 8 · nv)`: inside `out` (position
                // oy · ow + ox + q < oh · ow, channels up to cout) or inside `tile`.
                #[cfg(target_arch = "x86_64")]
                unsafe {
                    let (xp, wp, bp) = (x.as_ptr().add(base), k.fwd.as_ptr().add(cb), bias.as_ptr().add(cb));
                    dispatch!(p, nv, avx2::fwd_tile, xp, &offs, st * lin.x, wp, cout, bp, dst, ps);
                }
                if planes {
                    let n = oh * ow;
                    for j in 0..8 * nv {
                        for q in 0..p {
                            out[(cb + j) * n + oy * ow + ox + q] = tile[q * 32 + j];
                        }
                    }
                }
            }
        }
    }
}

/// Adds into `dwt` (`[cin · 9][cout]`) the weight gradient of one image: `dy` the output
/// gradient, `x` the layer's input laid out as `lin`.
pub(crate) fn weight_grad(k: &Lanes, x: &[f32], lin: Layout, h: usize, w: usize, dy: &Padded, dwt: &mut [f32]) {
    let s = k.stride;
    let (oh, ow) = out_hw(h, w, s);
    let (cin, cout, st) = (k.cin, k.cout, s.get());
    let offs = lin.taps(cin);
    let last = reach(oh, ow, s, lin, &offs);
    assert!(
        available(cout, None)
            && dy.fits(oh, ow, cout, s)
            && last.is_some_and(|l| l < x.len())
            && volume([cin, 9, cout]) == Some(dwt.len()),
        "lane weight gradient, stride {st}: {h}×{w}×{cin} in ({} values, furthest read {last:?}), output gradient {}×{}×{} for \
         {oh}×{ow}×{cout}, {} gradient values",
        x.len(),
        dy.oh,
        dy.ow,
        dy.c,
        dwt.len()
    );
    let first = dy.index(0, 0);
    #[cfg(target_arch = "x86_64")]
    let walk = avx2::Walk { oh, ow, x_row: st * lin.y, x_col: st * lin.x, dy_row: dy.pitch(), cout };
    // `cin · 9` rows, three a tile: no partial tile.
    for r0 in (0..cin * 9).step_by(3) {
        for cb in (0..cout).step_by(32) {
            let nv = ((cout - cb) / 8).min(4);
            // SAFETY: AVX2 and FMA checked. The tile reads `x` at `st · oy · lin.y + st · ox ·
            // lin.x + offs[r0 + j]` (oy < oh, ox < ow, j < 3), at most `last`; `dy.data` at
            // `first + oy · dy.pitch() + ox · cout + cb + [0, 8 · nv)`, the interior; `dwt`
            // at `(r0 + j) · cout + cb + [0, 8 · nv)`, j < 3, inside (asserted).
            #[cfg(target_arch = "x86_64")]
            unsafe {
                let dp = dy.data.as_ptr().add(first + cb);
                let acc = dwt.as_mut_ptr().add(r0 * cout + cb);
                let rows = &offs[r0..r0 + 3];
                match nv {
                    1 => avx2::wgrad_tile::<1>(x.as_ptr(), rows, dp, walk, acc),
                    2 => avx2::wgrad_tile::<2>(x.as_ptr(), rows, dp, walk, acc),
                    3 => avx2::wgrad_tile::<3>(x.as_ptr(), rows, dp, walk, acc),
                    4 => avx2::wgrad_tile::<4>(x.as_ptr(), rows, dp, walk, acc),
                    _ => unreachable!("a tile of {nv} vectors"),
                }
            }
        }
    }
}

/// Adds a weight gradient in [`weight_grad`]'s layout into PyTorch's `[cout, cin, 3, 3]`.
pub(crate) fn add_weight_grad(dwt: &[f32], cout: usize, dw: &mut [f32]) {
    for (r, row) in dwt.chunks_exact(cout).enumerate() {
        for (co, v) in row.iter().enumerate() {
            dw[co * (dwt.len() / cout) + r] += v;
        }
    }
}

/// One image's input gradient, channels-last: `dx[(y · w + x) · cin + ci]` for the `h × w`
/// input, overwritten.
pub(crate) fn input_grad(k: &Lanes, dy: &Padded, h: usize, w: usize, dx: &mut [f32]) {
    let s = k.stride;
    let (oh, ow) = out_hw(h, w, s);
    let (cin, cout, st) = (k.cin, k.cout, s.get());
    assert!(
        available(cout, Some(cin)) && dy.fits(oh, ow, cout, s) && volume([h, w, cin]).is_some_and(|n| dx.len() >= n),
        "lane input gradient, stride {st}: output gradient {}×{}×{} for {oh}×{ow}×{cout}, {} values for {h}×{w}×{cin}",
        dy.oh,
        dy.ow,
        dy.c,
        dx.len()
    );
    let pitch = dy.pitch();
    let mut taps = Vec::with_capacity(9);
    for y in 0..h {
        for parity in 0..st {
            // Output (oy, ox) reaches input (s · oy + ky, s · ox + kx): only the taps whose row
            // and column are a multiple of s from this row and column, at padded output
            // (y + 2 − ky) / s, (x + 2 − kx) / s (the border is 2 / s: the +2 is s · border).
            taps.clear();
            for ky in [0, 1, 2].into_iter().filter(|ky| (y + ky) % st == 0) {
                for kx in [0, 1, 2].into_iter().filter(|kx| (parity + kx) % st == 0) {
                    taps.push((ky * 3 + kx, (y + 2 - ky) / st * pitch, (parity + 2 - kx) / st * cout));
                }
            }
            // This class's columns parity, parity + s, …, three at a time.
            let count = (w - parity).div_ceil(st);
            for t in 0..count.div_ceil(3) {
                let (x0, p) = (parity + 3 * st * t, (count - 3 * t).min(3));
                for cb in (0..cin).step_by(32) {
                    let nv = ((cin - cb) / 8).min(4);
                    // SAFETY: AVX2 and FMA checked. For position q of the group (x = parity +
                    // s · (3t + q)), tap (row, col) reads `dy.data` at `row + col + (3t + q) ·
                    // cout + [0, cout)`: padded output ((y + 2 − ky) / s, (x + 2 − kx) / s).
                    // For stride 1 (border 2) that is at most (h + 1, w + 1) = (oh + 3, ow + 3);
                    // for stride 2 (border 1) at most (oh + 1, ow + 1), since 2 · oh ≥ h − 2
                    // (for y = h − 1 the taps of its parity give at most (h + 1) / 2 ≤ oh + 1):
                    // inside the padded buffer either way (asserted by `fits`); `bwd` at
                    // `(tap · cout + co) · cin + cb + [0, 8 · nv)`; `dx` at `(y · w + x) · cin +
                    // cb + [0, 8 · nv)` for x < w.
                    #[cfg(target_arch = "x86_64")]
                    unsafe {
                        let dp = dy.data.as_ptr().add(3 * t * cout);
                        let out = dx.as_mut_ptr().add((y * w + x0) * cin + cb);
                        let wp = k.bwd.as_ptr().add(cb);
                        dispatch!(p, nv, avx2::dgrad_tile, dp, &taps, cout, cin, wp, out, st * cin);
                    }
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    /// `dst[q · ps + 8k..] = max(bias + Σ_r x[q · step + offs[r]] · w[r · cout + 8k..], 0)`.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn fwd_tile<const P: usize, const NV: usize>(
        x: *const f32,
        offs: &[usize],
        step: usize,
        w: *const f32,
        cout: usize,
        bias: *const f32,
        dst: *mut f32,
        ps: usize,
    ) {
        // SAFETY (every pointer below): within the bounds `super::forward` states.
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); NV]; P];
            for (r, &off) in offs.iter().enumerate() {
                let wr = w.add(r * cout);
                let mut b = [_mm256_setzero_ps(); P];
                for (q, bq) in b.iter_mut().enumerate() {
                    *bq = _mm256_broadcast_ss(&*x.add(off + q * step));
                }
                for k in 0..NV {
                    let wv = _mm256_loadu_ps(wr.add(8 * k));
                    for q in 0..P {
                        acc[q][k] = _mm256_fmadd_ps(b[q], wv, acc[q][k]);
                    }
                }
            }
            let zero = _mm256_setzero_ps();
            for k in 0..NV {
                let bv = _mm256_loadu_ps(bias.add(8 * k));
                for (q, a) in acc.iter().enumerate() {
                    _mm256_storeu_ps(dst.add(q * ps + 8 * k), _mm256_max_ps(_mm256_add_ps(a[k], bv), zero));
                }
            }
        }
    }

    /// How [`wgrad_tile`] walks the outputs: `oh × ow` positions, the input's and the output
    /// gradient's steps a row and a column apart (the output gradient's column step is `cout`).
    #[derive(Clone, Copy)]
    pub(super) struct Walk {
        pub oh: usize,
        pub ow: usize,
        pub x_row: usize,
        pub x_col: usize,
        pub dy_row: usize,
        pub cout: usize,
    }

    /// Rows of a weight-gradient tile: (input channel, tap) pairs.
    const R: usize = 3;

    /// `acc[j · cout + 8k..] += Σ_{oy, ox} x[oy · x_row + ox · x_col + offs[j]] · dy[oy · dy_row +
    /// ox · cout + 8k..]` for the 3 rows of `offs`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn wgrad_tile<const NV: usize>(x: *const f32, offs: &[usize], dy: *const f32, walk: Walk, acc: *mut f32) {
        let Walk { oh, ow, x_row, x_col, dy_row, cout } = walk;
        // SAFETY (every pointer below): within the bounds `super::weight_grad` states.
        unsafe {
            let mut a = [[_mm256_setzero_ps(); NV]; R];
            let mut o = [0usize; R];
            o.copy_from_slice(&offs[..R]);
            for oy in 0..oh {
                for ox in 0..ow {
                    let (xp, dp) = (x.add(oy * x_row + ox * x_col), dy.add(oy * dy_row + ox * cout));
                    let mut b = [_mm256_setzero_ps(); R];
                    for (bj, &off) in b.iter_mut().zip(&o) {
                        *bj = _mm256_broadcast_ss(&*xp.add(off));
                    }
                    for k in 0..NV {
                        let dv = _mm256_loadu_ps(dp.add(8 * k));
                        for j in 0..R {
                            a[j][k] = _mm256_fmadd_ps(b[j], dv, a[j][k]);
                        }
                    }
                }
            }
            for (j, row) in a.iter().enumerate() {
                for (k, &v) in row.iter().enumerate() {
                    let p = acc.add(j * cout + 8 * k);
                    _mm256_storeu_ps(p, _mm256_add_ps(_mm256_loadu_ps(p), v));
                }
            }
        }
    }

    /// `dst[q · ds + 8k..] = Σ_{(tap, row, col) ∈ taps} Σ_co dy[row + col + q · cout + co] ·
    /// w[(tap · cout + co) · cin + 8k..]`.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn dgrad_tile<const P: usize, const NV: usize>(
        dy: *const f32,
        taps: &[(usize, usize, usize)],
        cout: usize,
        cin: usize,
        w: *const f32,
        dst: *mut f32,
        ds: usize,
    ) {
        // SAFETY (every pointer below): within the bounds `super::input_grad` states.
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); NV]; P];
            for &(tap, row, col) in taps {
                let (dp, wt) = (dy.add(row + col), w.add(tap * cout * cin));
                for co in 0..cout {
                    let mut b = [_mm256_setzero_ps(); P];
                    for (q, bq) in b.iter_mut().enumerate() {
                        *bq = _mm256_broadcast_ss(&*dp.add(q * cout + co));
                    }
                    let wr = wt.add(co * cin);
                    for k in 0..NV {
                        let wv = _mm256_loadu_ps(wr.add(8 * k));
                        for q in 0..P {
                            acc[q][k] = _mm256_fmadd_ps(b[q], wv, acc[q][k]);
                        }
                    }
                }
            }
            for (q, a) in acc.iter().enumerate() {
                for (k, &v) in a.iter().enumerate() {
                    _mm256_storeu_ps(dst.add(q * ds + 8 * k), v);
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

    /// The definitions, on planes: `y[co][oy][ox] = b + Σ w[co][ci][ky][kx] x[ci][s·oy + ky][s·ox + kx]`.
    fn conv_ref(w: &[f32], cout: usize, cin: usize, x: &[f32], h: usize, wd: usize, st: usize) -> Vec<f32> {
        let (oh, ow) = out_hw(h, wd, Stride::of(st).expect("stride 1 or 2"));
        let mut y = vec![0.0f64; cout * oh * ow];
        for co in 0..cout {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut s = 0.0f64;
                    for ci in 0..cin {
                        for t in 0..9 {
                            let (ky, kx) = (t / 3, t % 3);
                            s += w[(co * cin + ci) * 9 + t] as f64 * x[(ci * h + st * oy + ky) * wd + st * ox + kx] as f64;
                        }
                    }
                    y[(co * oh + oy) * ow + ox] = s;
                }
            }
        }
        y.into_iter().map(|v| v as f32).collect()
    }

    fn close(a: &[f32], b: &[f32], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: length");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= 1e-4 * (1.0 + y.abs()), "{what}[{i}]: {x} against {y}");
        }
    }

    /// Forward (both output layouts, both input layouts), weight and input gradients against the
    /// definitions, for both strides, at odd and even sizes and channel counts that leave partial
    /// tiles (40 = a 32-channel block and one of 8; 24 = 3 vectors; 3 input channels as the
    /// first layer has; outputs of 1 to 7 wide, so every tile width and remainder runs).
    #[test]
    fn the_lane_kernels_match_the_definition() {
        assert!(available(8, Some(8)), "this suite runs on x86-64 with AVX2 and FMA (the project's floor)");
        // (8, 24, ..) and (24, 16, ..) run 3-vector tiles; 10 and 12 wide, the input gradient's
        // even widths; 3 wide at stride 1, a single output column.
        let cases =
            [(3, 40, 13, 16), (8, 16, 12, 11), (40, 8, 9, 9), (8, 24, 10, 12), (24, 16, 11, 10), (16, 8, 5, 3), (32, 32, 7, 8)];
        for ((cin, cout, h, w), st) in cases.into_iter().flat_map(|c| [(c, 1), (c, 2)]) {
            let s = Stride::of(st).expect("stride 1 or 2");
            let (oh, ow) = out_hw(h, w, s);
            let wt = values(cout * cin * 9, 1);
            let x = values(cin * h * w, 2);
            let bias = values(cout, 3);
            let k = Lanes::new(&wt, cout, cin, s);
            let pre = conv_ref(&wt, cout, cin, &x, h, w, st);
            let want: Vec<f32> = pre.iter().enumerate().map(|(i, v)| (v + bias[i / (oh * ow)]).max(0.0)).collect();
            let mut got = vec![f32::NAN; cout * oh * ow];
            forward(&k, &bias, &x, Layout::planes(h, w), h, w, &mut got, OutLayout::Planes);
            close(&got, &want, &format!("stride {st}, {cin}→{cout} at {h}×{w}: forward to planes"));
            // The same input channels-last, the output channels-last.
            let mut xl = vec![0.0; x.len()];
            for c in 0..cin {
                for p in 0..h * w {
                    xl[p * cin + c] = x[c * h * w + p];
                }
            }
            let mut got = vec![f32::NAN; cout * oh * ow];
            forward(&k, &bias, &xl, Layout::channels_last(w, cin), h, w, &mut got, OutLayout::ChannelsLast);
            let want_cl: Vec<f32> = (0..oh * ow * cout).map(|i| want[(i % cout) * oh * ow + i / cout]).collect();
            close(&got, &want_cl, &format!("stride {st}, {cin}→{cout} at {h}×{w}: forward channels-last"));

            // Gradients of Σ dy · conv(x): dw = Σ dy ⊗ x patches, dx by the transposed correlation.
            let dyp = values(cout * oh * ow, 4);
            let mut pad = Padded::default();
            pad.reset(oh, ow, cout, s);
            let mut db = vec![0.0; cout];
            pad.fill_from_planes(&dyp, &mut db);
            let mut dwt = vec![0.0; cin * 9 * cout];
            weight_grad(&k, &xl, Layout::channels_last(w, cin), h, w, &pad, &mut dwt);
            let mut dw = vec![0.0; cout * cin * 9];
            add_weight_grad(&dwt, cout, &mut dw);
            let (mut dw_ref, mut dx_ref, mut db_ref) = (vec![0.0f64; dw.len()], vec![0.0f64; x.len()], vec![0.0f64; cout]);
            for co in 0..cout {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let g = dyp[(co * oh + oy) * ow + ox] as f64;
                        db_ref[co] += g;
                        for ci in 0..cin {
                            for t in 0..9 {
                                let xi = (ci * h + st * oy + t / 3) * w + st * ox + t % 3;
                                dw_ref[(co * cin + ci) * 9 + t] += g * x[xi] as f64;
                                dx_ref[xi] += g * wt[(co * cin + ci) * 9 + t] as f64;
                            }
                        }
                    }
                }
            }
            let f = |v: Vec<f64>| v.into_iter().map(|v| v as f32).collect::<Vec<_>>();
            close(&dw, &f(dw_ref), &format!("stride {st}, {cin}→{cout} at {h}×{w}: weight gradient"));
            close(&db, &f(db_ref), &format!("stride {st}, {cin}→{cout} at {h}×{w}: bias gradient"));
            if cin % 8 == 0 {
                let mut dx = vec![f32::NAN; h * w * cin];
                input_grad(&k, &pad, h, w, &mut dx);
                let dx_ref = f(dx_ref);
                let want: Vec<f32> = (0..h * w * cin).map(|i| dx_ref[(i % cin) * h * w + i / cin]).collect();
                close(&dx, &want, &format!("stride {st}, {cin}→{cout} at {h}×{w}: input gradient"));
            }
        }
    }
}
