//! Batch-sized `f32` buffers handed back by finished passes, for the next pass to reuse.
//!
//! A batch's pictures and activations are tens of MB; allocated afresh for every pass, each came
//! back as new pages from the kernel, faulted in and zeroed (~6 % of the lighter encoder's
//! update in `perf`, session 39). Small requests (acting on one picture) bypass the pool, so
//! they neither drain it nor pin a batch-sized buffer for a few KB.

use std::sync::Mutex;

static POOL: Mutex<Vec<Vec<f32>>> = Mutex::new(Vec::new());
/// Buffers the pool keeps: a few passes' worth (DrQ's encoder at batch 256: ~250 MB held).
const POOL_MAX: usize = 24;
/// Smaller buffers are not worth pooling: 256 KB, below which fresh pages cost little.
const MIN_LEN: usize = 1 << 16;
/// A request takes a pooled buffer at most this many times its length, so that a small layer's
/// activations do not hold on to a first layer's buffer (the best fit is taken).
const MAX_WASTE: usize = 4;

/// `len` values, from the pool where a buffer fits: its old values stay, so only for buffers
/// whose every value is written before it is read.
pub(crate) fn buffer(len: usize) -> Vec<f32> {
    if len < MIN_LEN {
        return vec![0.0; len];
    }
    let reused = {
        let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
        let fits = |v: &Vec<f32>| (len..=len.saturating_mul(MAX_WASTE)).contains(&v.capacity());
        let best = pool.iter().enumerate().filter(|(_, v)| fits(v)).min_by_key(|(_, v)| v.capacity()).map(|(i, _)| i);
        best.map(|i| pool.swap_remove(i))
    };
    let mut v = reused.unwrap_or_default();
    v.resize(len, 0.0);
    v
}

/// Hands a buffer (pictures from [`super::pixels_to_input`], a pass's activations) back for reuse.
pub fn recycle(v: Vec<f32>) {
    if v.capacity() < MIN_LEN {
        return;
    }
    let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
    if pool.len() < POOL_MAX {
        pool.push(v);
    }
}

/// Fills every pooled buffer, to its capacity, with NaN: what a test hands out next is then
/// stale wherever a pass forgot to write it.
#[cfg(test)]
pub(crate) fn poison() {
    let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
    for v in pool.iter_mut() {
        v.clear();
        v.resize(v.capacity(), f32::NAN);
    }
}
