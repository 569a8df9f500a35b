//! Whether a guided choice carried information: how well the value of what was chosen predicts
//! the return that followed it. A model whose values are noise scores about 0 here however
//! confident its softmax looks.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

/// Rank correlation, over a rolling window of choices, between the chosen value and the
/// discounted return of the `horizon` steps that followed (cut at the episode's end).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ReturnCorrelation {
    horizon: u32,
    gamma: f64,
    window: usize,
    /// Choices still collecting their return: (value, return so far, next discount, age).
    pending: VecDeque<(f32, f64, f64, u32)>,
    done: VecDeque<(f32, f64)>,
}

impl ReturnCorrelation {
    pub fn new(horizon: u32, gamma: f64, window: usize) -> Self {
        Self { horizon: horizon.max(1), gamma, window: window.max(2), pending: VecDeque::new(), done: VecDeque::new() }
    }

    /// A choice of `value` was made at this step; call before [`Self::reward`] for the step.
    pub fn chose(&mut self, value: f32) {
        if value.is_finite() {
            self.pending.push_back((value, 0.0, 1.0, 0));
        }
    }

    /// The step's reward, and whether its episode ended (which completes every pending choice).
    pub fn reward(&mut self, r: f64, episode_end: bool) {
        for p in &mut self.pending {
            p.1 += p.2 * r;
            p.2 *= self.gamma;
            p.3 += 1;
        }
        while let Some(&(v, g, _, age)) = self.pending.front() {
            if age < self.horizon && !episode_end {
                break;
            }
            self.pending.pop_front();
            self.done.push_back((v, g));
            if self.done.len() > self.window {
                self.done.pop_front();
            }
        }
    }

    /// Spearman's ρ over the window; `None` until it holds enough choices to mean anything.
    pub fn spearman(&self) -> Option<f64> {
        if self.done.len() < 30 {
            return None;
        }
        let x: Vec<f64> = self.done.iter().map(|p| p.0 as f64).collect();
        let y: Vec<f64> = self.done.iter().map(|p| p.1).collect();
        proto::stats::spearman(&x, &y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_that_predict_the_return_score_high_and_noise_scores_near_zero() {
        // The chosen value v earns reward 10 v at once; later choices add to its return too, so
        // the correlation is high but not 1 (about 0.87 with γ = 0.5).
        let mut good = ReturnCorrelation::new(5, 0.5, 500);
        let mut noise = ReturnCorrelation::new(5, 0.5, 500);
        let mut state = 12345u64;
        let mut uniform = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 40) as f64 / (1u64 << 24) as f64
        };
        for t in 0..1000 {
            let v = uniform() as f32;
            good.chose(v);
            noise.chose(uniform() as f32);
            let r = 10.0 * v as f64;
            good.reward(r, t % 97 == 96);
            noise.reward(r, t % 97 == 96);
        }
        let (g, n) = (good.spearman().unwrap(), noise.spearman().unwrap());
        assert!(g > 0.6, "predictive values: {g}");
        assert!(n.abs() < 0.15, "noise: {n}");
        assert!(ReturnCorrelation::new(5, 0.9, 100).spearman().is_none());
    }

    #[test]
    fn a_choice_completes_after_its_horizon_with_the_discounted_sum() {
        let mut c = ReturnCorrelation::new(3, 0.5, 10);
        c.chose(1.0);
        for r in [1.0, 2.0, 4.0, 100.0] {
            c.reward(r, false);
        }
        assert_eq!(c.done.front().copied(), Some((1.0, 1.0 + 0.5 * 2.0 + 0.25 * 4.0)));
        c.chose(2.0);
        c.reward(8.0, true);
        assert_eq!(c.done.back().copied(), Some((2.0, 8.0)), "the episode's end completes it");
    }
}
