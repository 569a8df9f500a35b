//! K-means with k-means++ seeding, on row-major `f32` points. Shared by the clusterer (the
//! clustering buffer, k = N_c) and the actor (grouping m candidate actions, k = k_a).
//!
//! Written here rather than taken from linfa: that pulls in ndarray and a BLAS for what is
//! ~80 lines, and the caller's own seeded RNG must drive the seeding for reproducible runs.

use rand::Rng;

/// Squared Euclidean distance, summed in eight lanes so the compiler vectorises it.
#[inline]
pub fn squared_distance(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            let d = x[l] - y[l];
            lanes[l] += d * d;
        }
    }
    let mut s = lanes.iter().sum::<f32>();
    for (x, y) in ra.iter().zip(rb) {
        s += (x - y) * (x - y);
    }
    s
}

/// Index and squared distance of the centroid nearest to `x`.
pub fn nearest(centroids: &[f32], dim: usize, x: &[f32]) -> (usize, f32) {
    let mut best = (0, f32::INFINITY);
    for (c, row) in centroids.chunks_exact(dim).enumerate() {
        let d = squared_distance(row, x);
        if d < best.1 {
            best = (c, d);
        }
    }
    best
}

#[derive(Clone, Debug, PartialEq)]
pub struct KMeans {
    /// `k × dim`, row-major.
    pub centroids: Vec<f32>,
    /// Cluster of each point.
    pub labels: Vec<usize>,
    pub inertia: f64,
    pub iterations: usize,
}

/// Clusters `points` (`n × dim`) into `k` groups (fewer if there are fewer distinct points).
pub fn kmeans(points: &[f32], dim: usize, k: usize, max_iter: usize, rng: &mut impl Rng) -> KMeans {
    let n = points.len().checked_div(dim).unwrap_or(0);
    if n == 0 {
        // No rows (or rows of no values): no centre can be drawn, and none is needed.
        return KMeans { centroids: Vec::new(), labels: Vec::new(), inertia: 0.0, iterations: 0 };
    }
    let k = k.min(n).max(1);
    let row = |i: usize| &points[i * dim..(i + 1) * dim];
    // k-means++: each next centre drawn with probability ∝ squared distance to the nearest one.
    let mut centroids = Vec::with_capacity(k * dim);
    centroids.extend_from_slice(row(rng.random_range(0..n)));
    let mut d2: Vec<f32> = (0..n).map(|i| nearest(&centroids, dim, row(i)).1).collect();
    while centroids.len() < k * dim {
        let total: f64 = d2.iter().map(|&d| d as f64).sum();
        if total <= 0.0 {
            break; // every point coincides with a centre already
        }
        let mut target = rng.random::<f64>() * total;
        let mut pick = n - 1;
        for (i, &d) in d2.iter().enumerate() {
            target -= d as f64;
            if target < 0.0 {
                pick = i;
                break;
            }
        }
        let start = centroids.len();
        centroids.extend_from_slice(row(pick));
        let new = &centroids[start..];
        for (i, d) in d2.iter_mut().enumerate() {
            let nd = squared_distance(new, row(i));
            *d = d.min(nd);
        }
    }
    let k = centroids.len() / dim;
    let mut labels = vec![usize::MAX; n];
    let mut iterations = 0;
    let mut inertia = 0.0;
    let mut converged = false;
    for it in 0..max_iter.max(1) {
        iterations = it + 1;
        inertia = 0.0;
        let mut changed = false;
        for i in 0..n {
            let (c, d) = nearest(&centroids, dim, row(i));
            inertia += d as f64;
            if labels[i] != c {
                labels[i] = c;
                changed = true;
            }
        }
        if !changed {
            converged = true;
            break;
        }
        let mut sums = vec![0.0f64; k * dim];
        let mut counts = vec![0usize; k];
        for i in 0..n {
            counts[labels[i]] += 1;
            for (s, v) in sums[labels[i] * dim..(labels[i] + 1) * dim].iter_mut().zip(row(i)) {
                *s += *v as f64;
            }
        }
        for c in 0..k {
            // An emptied cluster keeps its centre (it may win points back next round).
            if counts[c] > 0 {
                for j in 0..dim {
                    centroids[c * dim + j] = (sums[c * dim + j] / counts[c] as f64) as f32;
                }
            }
        }
    }
    if !converged {
        // Out of iterations right after moving the centres: label by the centres returned, as
        // the model will classify candidates by them.
        inertia = 0.0;
        for (i, label) in labels.iter_mut().enumerate() {
            let (c, d) = nearest(&centroids, dim, row(i));
            *label = c;
            inertia += d as f64;
        }
    }
    KMeans { centroids, labels, inertia, iterations }
}

#[cfg(test)]
mod tests;
