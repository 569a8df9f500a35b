//! The summary statistics every crate reports, in one copy each: a table's "mean ± std", a
//! latency percentile and `margin_corr`'s rank correlation all mean one thing everywhere.
//!
//! The order of operations is part of the contract: cluster values, softmax logits and
//! evaluation returns go through these, and a same-seed run replays bit for bit.

/// The arithmetic mean (0 for no values).
pub fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// The population standard deviation (÷ n, numpy's default): the spread of the values at hand,
/// e.g. one evaluation's episodes (0 for no values).
pub fn std(v: &[f64]) -> f64 {
    let m = mean(v);
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

/// [`mean`] and [`std`].
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    (mean(v), std(v))
}

/// The mean and the sample standard deviation (÷ n − 1): the spread over seeds, which with 3
/// seeds the population formula would understate by a fifth. One value gets 0.
pub fn mean_sample_std(v: &[f64]) -> (f64, f64) {
    let (n, m) = (v.len(), mean(v));
    let var = if n > 1 { v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64 } else { 0.0 };
    (m, var.sqrt())
}

/// The value at quantile `q` of `sorted` (nearest rank; NaN for no values).
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// Ranks from 1, ties sharing their mean rank (as scipy's `rankdata`).
pub fn ranks(v: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && v[order[j + 1]] == v[order[i]] {
            j += 1;
        }
        let mean = (i + j) as f64 / 2.0 + 1.0;
        order[i..=j].iter().for_each(|&k| r[k] = mean);
        i = j + 1;
    }
    r
}

/// Pearson's r; `None` when either side is constant (no correlation to speak of).
pub fn pearson(x: &[f64], y: &[f64]) -> Option<f64> {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx).powi(2);
        syy += (b - my).powi(2);
    }
    // Rounding can carry |r| a hair past 1, which no correlation is (peers refuse it).
    (sxx > 0.0 && syy > 0.0).then(|| (sxy / (sxx * syy).sqrt()).clamp(-1.0, 1.0))
}

/// Spearman's ρ: Pearson's r of the ranks.
pub fn spearman(x: &[f64], y: &[f64]) -> Option<f64> {
    pearson(&ranks(x), &ranks(y))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_two_stds_are_the_population_and_the_sample_one() {
        assert_eq!(mean_std(&[1.0, 3.0]), (2.0, 1.0));
        assert_eq!(mean_sample_std(&[1.0, 3.0]), (2.0, 2f64.sqrt()));
        assert_eq!(mean_sample_std(&[5.0]), (5.0, 0.0));
        assert_eq!(mean_std(&[]), (0.0, 0.0));
    }

    #[test]
    fn quantiles_take_the_nearest_rank() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!((quantile(&v, 0.0), quantile(&v, 0.5), quantile(&v, 0.99), quantile(&v, 1.0)), (1.0, 3.0, 5.0, 5.0));
        assert!(quantile(&[], 0.5).is_nan());
    }

    /// scipy.stats.rankdata([3, 1, 3, 2]) = [3.5, 1, 3.5, 2]; spearmanr of a monotone map is 1.
    #[test]
    fn ranks_share_ties_like_scipy_and_spearman_sees_order_only() {
        assert_eq!(ranks(&[3.0, 1.0, 3.0, 2.0]), vec![3.5, 1.0, 3.5, 2.0]);
        let x = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(spearman(&x, &[1.0, 8.0, 27.0, 64.0]), Some(1.0));
        assert_eq!(spearman(&x, &[4.0, 3.0, 2.0, 1.0]), Some(-1.0));
        assert_eq!(spearman(&x, &[1.0; 4]), None);
    }
}
