//! Agglomerative clustering of the clustering buffer (kodama, a port of Müllner's fastcluster,
//! the algorithm behind scipy's `linkage`) and the rule that turns its dendrogram into `N_c`.

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Linkage {
    /// Minimum variance increase (paper Eq. 8).
    Ward,
    Average,
    Complete,
    Single,
}

impl Linkage {
    fn method(self) -> kodama::Method {
        match self {
            Linkage::Ward => kodama::Method::Ward,
            Linkage::Average => kodama::Method::Average,
            Linkage::Complete => kodama::Method::Complete,
            Linkage::Single => kodama::Method::Single,
        }
    }
}

/// How the dendrogram is cut into `N_c` clusters. Written and read in its flag form
/// (`largest-gap:8:64`) everywhere, so a config file, a flag and a checkpoint say it alike and
/// a bad one is refused where it is read, not at the first rebuild.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum ClusterCount {
    /// At the largest gap between successive merge heights, with `N_c` in `[min, max]`.
    LargestGap {
        min: usize,
        max: usize,
    },
    /// Every merge below this height is kept.
    Threshold {
        height: f64,
    },
    Fixed {
        n: usize,
    },
}

impl Default for ClusterCount {
    fn default() -> Self {
        // The paper ranks its top five clusters (Fig. 4), so fewer than ~8 cannot be what it used.
        ClusterCount::LargestGap { min: 8, max: 64 }
    }
}

/// Euclidean distances between the rows of `points` (`n × dim`), condensed (upper triangle,
/// row by row, as scipy's `pdist`). Computed from differences in f64, not from the
/// `|x|² + |y|² − 2x·y` expansion, whose cancellation would move close pairs' distances (and
/// give duplicates a non-zero distance). Each pair's sum runs in four lanes so it vectorises (the
/// order differs from scipy's by round-off only: the parity tests hold it to 1e-9).
pub fn pdist(points: &[f32], dim: usize) -> Vec<f64> {
    use rayon::prelude::*;
    let n = points.len() / dim;
    let rows: Vec<f64> = points.iter().map(|&v| v as f64).collect();
    let mut out = vec![0.0; n * n.saturating_sub(1) / 2];
    // Blocks of BLOCK consecutive rows, each with its rows' slices of the condensed vector.
    let mut blocks: Vec<(usize, Vec<&mut [f64]>)> = Vec::with_capacity(n / BLOCK + 1);
    let mut rest = out.as_mut_slice();
    for i in 0..n.saturating_sub(1) {
        let (head, tail) = rest.split_at_mut(n - 1 - i);
        match blocks.last_mut() {
            Some((first, dsts)) if dsts.len() < BLOCK && *first + dsts.len() == i => dsts.push(head),
            _ => blocks.push((i, vec![head])),
        }
        rest = tail;
    }
    #[cfg(target_arch = "x86_64")]
    let avx2 = std::arch::is_x86_feature_detected!("avx2");
    blocks.into_par_iter().with_min_len(4).for_each(|(i, mut dsts)| {
        #[cfg(target_arch = "x86_64")]
        if avx2 {
            // SAFETY: the CPU was just checked to support AVX2.
            unsafe { block_avx2(&rows, dim, i, &mut dsts) };
            return;
        }
        block(&rows, dim, i, &mut dsts);
    });
    out
}

/// Rows per block in the AVX2 kernel: four rows share each load of a later row, and their four
/// sums are independent chains, so the adds' latency overlaps instead of being waited on pair
/// by pair. Intrinsics, because LLVM vectorised the auto-vectorised version across the four
/// rows (shuffles in the inner loop) and gained nothing.
const BLOCK: usize = 4;

/// Distances from rows `i..i + dsts.len()` to every later row, into `dsts` (row `i + a`'s
/// distance to row `j` at `dsts[a][j - i - a - 1]`).
#[inline(always)]
fn block(rows: &[f64], dim: usize, i: usize, dsts: &mut [&mut [f64]]) {
    let n = rows.len() / dim;
    let row = |r: usize| &rows[r * dim..(r + 1) * dim];
    for (a, dst) in dsts.iter_mut().enumerate() {
        for j in i + a + 1..n {
            dst[j - i - a - 1] = distance(row(i + a), row(j));
        }
    }
}

/// [`block`] with four rows at a time in AVX2 registers. Each pair's sum is formed exactly as in
/// [`distance`] (lane `l` sums the elements `k ≡ l mod 4`, multiply then add, no FMA), so it
/// changes no bit of the result.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn block_avx2(rows: &[f64], dim: usize, i: usize, dsts: &mut [&mut [f64]]) {
    use std::arch::x86_64::{_mm256_add_pd, _mm256_loadu_pd, _mm256_mul_pd, _mm256_setzero_pd, _mm256_storeu_pd, _mm256_sub_pd};
    let b = dsts.len();
    if b < BLOCK {
        block(rows, dim, i, dsts);
        return;
    }
    let n = rows.len() / dim;
    let row = |r: usize| &rows[r * dim..(r + 1) * dim];
    for a in 0..b {
        for c in a + 1..b {
            dsts[a][c - a - 1] = distance(row(i + a), row(i + c));
        }
    }
    let x: [&[f64]; BLOCK] = std::array::from_fn(|a| row(i + a));
    let whole = dim / 4 * 4;
    for j in i + BLOCK..n {
        let y = row(j);
        let mut acc = [_mm256_setzero_pd(); BLOCK];
        for k in (0..whole).step_by(4) {
            // SAFETY: k + 4 <= whole <= dim, the length of `y` and of every `x[a]`.
            let yv = unsafe { _mm256_loadu_pd(y.as_ptr().add(k)) };
            for (acc, xa) in acc.iter_mut().zip(&x) {
                // SAFETY: as above.
                let d = _mm256_sub_pd(unsafe { _mm256_loadu_pd(xa.as_ptr().add(k)) }, yv);
                *acc = _mm256_add_pd(*acc, _mm256_mul_pd(d, d));
            }
        }
        for (a, acc) in acc.iter().enumerate() {
            let mut lanes = [0.0f64; 4];
            // SAFETY: `lanes` holds exactly four f64.
            unsafe { _mm256_storeu_pd(lanes.as_mut_ptr(), *acc) };
            let mut s = (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]);
            for (xk, yk) in x[a][whole..].iter().zip(&y[whole..]) {
                s += (xk - yk) * (xk - yk);
            }
            dsts[a][j - i - a - 1] = s.sqrt();
        }
    }
}

#[inline(always)]
fn distance(a: &[f64], b: &[f64]) -> f64 {
    let mut lanes = [0.0f64; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..4 {
            let d = x[l] - y[l];
            lanes[l] += d * d;
        }
    }
    let mut s = (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]);
    for (x, y) in ra.iter().zip(rb) {
        s += (x - y) * (x - y);
    }
    s.sqrt()
}

/// The `n - 1` merge heights of the dendrogram of `points`, ascending.
pub fn merge_heights(points: &[f32], dim: usize, linkage: Linkage) -> Vec<f64> {
    let n = points.len() / dim;
    if n < 2 {
        return Vec::new();
    }
    let mut condensed = pdist(points, dim);
    let dendrogram = kodama::linkage(&mut condensed, n, linkage.method());
    let mut h: Vec<f64> = dendrogram.steps().iter().map(|s| s.dissimilarity).collect();
    h.sort_by(f64::total_cmp);
    h
}

/// `N_c` for `n` points whose ascending merge heights are `heights`.
pub fn cluster_count(heights: &[f64], rule: ClusterCount) -> usize {
    let n = heights.len() + 1;
    match rule {
        ClusterCount::Fixed { n: k } => k.clamp(1, n),
        ClusterCount::Threshold { height } => n - heights.iter().filter(|&&h| h <= height).count(),
        ClusterCount::LargestGap { min, max } => {
            // Keeping the first j merges leaves n - j clusters; the gap after merge j is
            // heights[j] - heights[j - 1]. One cluster (j = n - 1) has no merge above it.
            let (lo, hi) = (min.clamp(1, n), max.clamp(1, n).max(min.clamp(1, n)));
            let mut best = (hi, f64::NEG_INFINITY);
            for k in lo..=hi {
                let j = n - k; // merges kept
                if j == 0 || j >= n - 1 {
                    continue;
                }
                let gap = heights[j] - heights[j - 1];
                if gap > best.1 {
                    best = (k, gap);
                }
            }
            best.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn largest_gap_finds_the_planted_cluster_count() {
        // Four tight groups far apart: three merges at height ~10+, the rest tiny.
        let mut pts = Vec::new();
        for (g, (cx, cy)) in [(0.0f32, 0.0f32), (10.0, 0.0), (0.0, 10.0), (10.0, 10.0)].iter().enumerate() {
            for i in 0..5 {
                pts.push(cx + 0.01 * i as f32 + 0.001 * g as f32);
                pts.push(*cy);
            }
        }
        for linkage in [Linkage::Ward, Linkage::Average, Linkage::Complete, Linkage::Single] {
            let h = merge_heights(&pts, 2, linkage);
            assert_eq!(h.len(), 19);
            assert_eq!(cluster_count(&h, ClusterCount::LargestGap { min: 2, max: 10 }), 4, "{linkage:?}");
            let k = cluster_count(&h, ClusterCount::LargestGap { min: 5, max: 10 });
            assert!((5..=10).contains(&k), "{linkage:?}: the range is respected, got {k}");
        }
        let h = merge_heights(&pts, 2, Linkage::Single);
        assert_eq!(cluster_count(&h, ClusterCount::Threshold { height: 1.0 }), 4);
        assert_eq!(cluster_count(&h, ClusterCount::Fixed { n: 7 }), 7);
        assert_eq!(cluster_count(&h, ClusterCount::Fixed { n: 70 }), 20, "capped at the number of points");
        // A range down to one cluster: k = 1 has no gap above it to compare, and must not panic.
        let k = cluster_count(&h, ClusterCount::LargestGap { min: 1, max: 10 });
        assert_eq!(k, 4, "the planted count still has the largest gap");
        assert_eq!(cluster_count(&h, ClusterCount::LargestGap { min: 1, max: 1 }), 1);
    }

    #[test]
    fn pdist_is_scipy_order() {
        let d = pdist(&[0.0, 0.0, 3.0, 4.0, 6.0, 8.0], 2);
        assert_eq!(d, vec![5.0, 10.0, 5.0]);
    }

    #[test]
    fn blocked_pdist_is_bit_identical_to_pair_by_pair() {
        // Sizes around the block and lane widths, including duplicate rows (distance 0).
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        for (n, dim) in [(1, 3), (2, 1), (5, 4), (9, 7), (13, 14), (64, 119)] {
            let mut pts: Vec<f32> = (0..n * dim).map(|_| next() * 10.0).collect();
            if n > 3 {
                let first: Vec<f32> = pts[..dim].to_vec();
                pts[2 * dim..3 * dim].copy_from_slice(&first);
            }
            let rows: Vec<f64> = pts.iter().map(|&v| v as f64).collect();
            let mut want = Vec::new();
            for i in 0..n {
                for j in i + 1..n {
                    want.push(distance(&rows[i * dim..(i + 1) * dim], &rows[j * dim..(j + 1) * dim]));
                }
            }
            let got = pdist(&pts, dim);
            assert_eq!(got.len(), want.len(), "n = {n}");
            for (k, (g, w)) in got.iter().zip(&want).enumerate() {
                assert_eq!(g.to_bits(), w.to_bits(), "n = {n}, dim = {dim}, pair {k}");
            }
            if n > 3 {
                assert_eq!(got[1], 0.0, "a duplicate row is at distance 0");
            }
        }
    }
}

impl std::fmt::Display for ClusterCount {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ClusterCount::LargestGap { min, max } => write!(f, "largest-gap:{min}:{max}"),
            ClusterCount::Threshold { height } => write!(f, "threshold:{height}"),
            ClusterCount::Fixed { n } => write!(f, "fixed:{n}"),
        }
    }
}

impl TryFrom<String> for ClusterCount {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        s.parse()
    }
}

impl From<ClusterCount> for String {
    fn from(c: ClusterCount) -> String {
        c.to_string()
    }
}

impl std::str::FromStr for ClusterCount {
    type Err = String;

    /// `largest-gap:MIN:MAX`, `threshold:HEIGHT` or `fixed:N`.
    fn from_str(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split(':').collect();
        let bad = || format!("cluster_count '{s}' must be largest-gap:MIN:MAX, threshold:HEIGHT or fixed:N");
        Ok(match parts[..] {
            ["largest-gap", lo, hi] => {
                let (min, max): (usize, usize) = (lo.parse().map_err(|_| bad())?, hi.parse().map_err(|_| bad())?);
                if min == 0 || min > max {
                    return Err(format!("cluster_count '{s}': need 1 <= MIN <= MAX"));
                }
                ClusterCount::LargestGap { min, max }
            }
            ["threshold", h] => {
                let height: f64 = h.parse().map_err(|_| bad())?;
                // NaN or a negative height cuts below every merge: one cluster per member.
                if !(height.is_finite() && height >= 0.0) {
                    return Err(format!("cluster_count '{s}': HEIGHT must be a finite number ≥ 0"));
                }
                ClusterCount::Threshold { height }
            }
            ["fixed", n] => {
                let n: usize = n.parse().map_err(|_| bad())?;
                if n == 0 {
                    return Err(format!("cluster_count '{s}': N must be at least 1"));
                }
                ClusterCount::Fixed { n }
            }
            _ => return Err(bad()),
        })
    }
}
