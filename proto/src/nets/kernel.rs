//! The matmul every network runs, and the thread pool it runs on: the same `gemm` kernels candle
//! calls, without candle's per-op overhead (see [`super`]).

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

/// Runs `f` with its matmuls on this thread alone: for work already split across the pool.
pub fn serial<T>(f: impl FnOnce() -> T) -> T {
    let outer = IN_JOIN.with(|c| c.replace(true));
    let out = f();
    IN_JOIN.with(|c| c.set(outer));
    out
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
}
