//! The SAC update's hot path: ReLU MLPs with hand-written backward passes over flat `f32`
//! buffers, calling the same `gemm` kernels candle uses.
//!
//! Why not candle's autograd here: profiling a Hopper update (256-256, batch 256) showed 41 % of
//! the time in gemm and the rest in per-op overhead (broadcast adds, ReLU masks, zero-filled
//! gradient buffers), 16.9 ms per critic+policy step. Fusing bias/ReLU and skipping weight
//! gradients that are thrown away (the critic's, during the policy step) cuts that severalfold;
//! `learner bench-update` measures it. The networks are the ones in `proto::nets`: the tests
//! check outputs and gradients against candle's autograd on the same weights.

use gemm::Parallelism;

/// A row-major or transposed view for gemm: element `(r, c)` is at `r * rs + c * cs`.
#[derive(Clone, Copy)]
pub struct View<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl<'a> View<'a> {
    pub fn rows(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self { data, rows, cols, rs: cols, cs: 1 }
    }

    /// The transpose of a row-major `rows × cols` matrix.
    pub fn transposed(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self { data, rows: cols, cols: rows, rs: 1, cs: cols }
    }

    fn fits(&self) -> bool {
        self.rows == 0 || self.cols == 0 || (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len()
    }
}

/// Flush denormals to zero on this thread. Late in training, Adam moments and small gradients
/// reach the denormal range, where x86 FMA runs many times slower; the results differ only
/// below 1e-38.
pub fn flush_denormals() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: sets the FTZ (bit 15) and DAZ (bit 6) bits of this thread's MXCSR; no memory access.
    #[allow(deprecated)]
    unsafe {
        use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
        _mm_setcsr(_mm_getcsr() | 0x8040);
    }
}

/// Sets up the thread pool the update uses (`threads == 0`: one per core), every thread
/// flushing denormals. Call once, before any update.
pub fn init_threads(threads: usize) {
    flush_denormals();
    let mut builder = rayon::ThreadPoolBuilder::new().start_handler(|_| flush_denormals());
    if threads > 0 {
        builder = builder.num_threads(threads);
    }
    // A second call (tests, benches in one process) keeps the first pool: nothing to do.
    let _ = builder.build_global();
}

thread_local! {
    /// Set while this thread runs one side of a [`join`]: the cores are already busy.
    static IN_JOIN: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// `rayon::join`, marking both sides so that their matmuls stay on one thread each.
pub fn join<A: Send, B: Send>(a: impl FnOnce() -> A + Send, b: impl FnOnce() -> B + Send) -> (A, B) {
    fn marked<T>(f: impl FnOnce() -> T) -> T {
        let outer = IN_JOIN.with(|c| c.replace(true));
        let out = f();
        IN_JOIN.with(|c| c.set(outer));
        out
    }
    rayon::join(|| marked(a), || marked(b))
}

/// Runs `f` on a worker of the pool. Every `join` and parallel matmul entered from outside
/// the pool parks the calling thread and wakes a worker (a futex round trip, ~10 per update);
/// entered once per update, the ones inside are worker-to-worker hand-offs.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    if rayon::current_num_threads() == 1 || rayon::current_thread_index().is_some() {
        return f();
    }
    rayon::join(f, || ()).0
}

fn parallelism(m: usize, n: usize, k: usize) -> Parallelism {
    // Below ~8 M multiply-adds the thread hand-off costs more than it saves; inside a join
    // (the two critics run side by side) the cores are already busy.
    let threads = rayon::current_num_threads();
    let nested = IN_JOIN.with(|c| c.get());
    if threads > 1 && !nested && m * n * k >= 1 << 23 { Parallelism::Rayon(threads) } else { Parallelism::None }
}

/// `dst (m × n, row-major) = [dst +] a · b`.
pub fn matmul(dst: &mut [f32], a: View, b: View, accumulate: bool) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert!(b.rows == k && dst.len() == m * n && a.fits() && b.fits(), "matmul shapes");
    // SAFETY: the asserts above keep every index gemm computes inside the three slices, and
    // `dst` is borrowed mutably so it cannot alias `a` or `b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism(m, n, k),
        );
    }
}

/// A ReLU MLP: layer `i` maps `dims[i]` to `dims[i + 1]`; parameters are `[w0, b0, w1, b1, …]`
/// with `w` as `[out, in]` (torch.nn.Linear's layout).
#[derive(Clone, Debug)]
pub(crate) struct Mlp {
    pub dims: Vec<usize>,
    /// ReLU after the last layer too (a trunk), or a linear output (a Q head).
    pub relu_last: bool,
}

/// Layer inputs and outputs kept for the backward pass; `acts[0]` is the network input.
#[derive(Default)]
pub(crate) struct Tape {
    pub acts: Vec<Vec<f32>>,
}

impl Tape {
    pub fn output(&self) -> &[f32] {
        self.acts.last().map_or(&[], |v| v.as_slice())
    }
}

impl Mlp {
    pub fn layers(&self) -> usize {
        self.dims.len() - 1
    }

    fn relu_at(&self, layer: usize) -> bool {
        layer + 1 < self.layers() || self.relu_last
    }

    /// Runs `x` (`batch × dims[0]`) through the network, recording activations in `tape`.
    pub fn forward(&self, params: &[Vec<f32>], x: Vec<f32>, batch: usize, tape: &mut Tape) {
        tape.acts.clear();
        tape.acts.push(x);
        for l in 0..self.layers() {
            let (i, o) = (self.dims[l], self.dims[l + 1]);
            let (w, b) = (&params[2 * l], &params[2 * l + 1]);
            let mut y = Vec::with_capacity(batch * o);
            for _ in 0..batch {
                y.extend_from_slice(b);
            }
            matmul(&mut y, View::rows(&tape.acts[l], batch, i), View::transposed(w, o, i), true);
            if self.relu_at(l) {
                y.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            tape.acts.push(y);
        }
    }

    /// Back-propagates `d_out` (`batch × dims.last()`) through the recorded pass. Adds weight
    /// gradients into `grads` when given; returns the input gradient when `want_input`.
    pub fn backward(
        &self,
        params: &[Vec<f32>],
        tape: &Tape,
        mut d: Vec<f32>,
        batch: usize,
        mut grads: Option<&mut [Vec<f32>]>,
        want_input: bool,
    ) -> Option<Vec<f32>> {
        for l in (0..self.layers()).rev() {
            let (i, o) = (self.dims[l], self.dims[l + 1]);
            if self.relu_at(l) {
                for (g, &a) in d.iter_mut().zip(&tape.acts[l + 1]) {
                    *g = if a > 0.0 { *g } else { 0.0 };
                }
            }
            if let Some(g) = grads.as_deref_mut() {
                matmul(&mut g[2 * l], View::transposed(&d, batch, o), View::rows(&tape.acts[l], batch, i), true);
                let db = &mut g[2 * l + 1];
                for row in d.chunks_exact(o) {
                    for (acc, v) in db.iter_mut().zip(row) {
                        *acc += v;
                    }
                }
            }
            if l == 0 && !want_input {
                return None;
            }
            let mut dx = vec![0.0; batch * i];
            matmul(&mut dx, View::rows(&d, batch, o), View::rows(&params[2 * l], o, i), false);
            d = dx;
        }
        Some(d)
    }
}

/// Zeroed gradient buffers shaped like `params`.
pub(crate) fn zeros_like(params: &[Vec<f32>]) -> Vec<Vec<f32>> {
    params.iter().map(|p| vec![0.0; p.len()]).collect()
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matmul_handles_transposed_views() {
        // a = [[1,2],[3,4]], b = [[5,6],[7,8]]
        let a = [1.0, 2.0, 3.0, 4.0];
        let b = [5.0, 6.0, 7.0, 8.0];
        let mut c = vec![0.0; 4];
        matmul(&mut c, View::rows(&a, 2, 2), View::rows(&b, 2, 2), false);
        assert_eq!(c, [19.0, 22.0, 43.0, 50.0]);
        matmul(&mut c, View::transposed(&a, 2, 2), View::rows(&b, 2, 2), false);
        assert_eq!(c, [26.0, 30.0, 38.0, 44.0]);
        matmul(&mut c, View::rows(&a, 2, 2), View::transposed(&b, 2, 2), true);
        assert_eq!(c, [26.0 + 17.0, 30.0 + 23.0, 38.0 + 39.0, 44.0 + 53.0]);
    }

    #[test]
    fn backward_matches_finite_differences() {
        let mlp = Mlp { dims: vec![3, 5, 2], relu_last: false };
        let mut seed = 1u32;
        let mut r = || {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (seed >> 8) as f32 / (1 << 24) as f32 - 0.5
        };
        let mut params: Vec<Vec<f32>> = vec![
            (0..15).map(|_| r()).collect(),
            // Positive first-layer biases keep every unit away from ReLU's kink, where a finite
            // difference is meaningless; the masking is covered by the candle comparison in sac.rs.
            (0..5).map(|_| r() + 1.0).collect(),
            (0..10).map(|_| r()).collect(),
            (0..2).map(|_| r()).collect(),
        ];
        let x: Vec<f32> = (0..12).map(|_| r()).collect();
        // loss = sum(out * c) for fixed c
        let c: Vec<f32> = (0..8).map(|_| r()).collect();
        let loss = |params: &[Vec<f32>], x: &[f32]| -> f64 {
            let mut tape = Tape::default();
            mlp.forward(params, x.to_vec(), 4, &mut tape);
            tape.output().iter().zip(&c).map(|(a, b)| (*a as f64) * (*b as f64)).sum()
        };
        let mut tape = Tape::default();
        mlp.forward(&params, x.clone(), 4, &mut tape);
        let mut grads = zeros_like(&params);
        let dx = mlp.backward(&params, &tape, c.clone(), 4, Some(&mut grads), true).unwrap();
        let h = 1e-3f32;
        for (pi, gi) in [(0usize, 4usize), (1, 2), (2, 7), (3, 1)] {
            let orig = params[pi][gi];
            params[pi][gi] = orig + h;
            let up = loss(&params, &x);
            params[pi][gi] = orig - h;
            let down = loss(&params, &x);
            params[pi][gi] = orig;
            let fd = (up - down) / (2.0 * h as f64);
            assert!((fd - grads[pi][gi] as f64).abs() < 1e-3, "param {pi}[{gi}]: {fd} vs {}", grads[pi][gi]);
        }
        let mut xp = x.clone();
        xp[5] += h;
        let mut xm = x.clone();
        xm[5] -= h;
        let fd = (loss(&params, &xp) - loss(&params, &xm)) / (2.0 * h as f64);
        assert!((fd - dx[5] as f64).abs() < 1e-3, "input grad {fd} vs {}", dx[5]);
    }
}
