//! What selective sampling's choices looked like since the last `selection.csv` row: how long
//! they took, how sure they were, how often the model could not tell the candidates apart, and
//! whether the values chosen predicted the return that followed (`return_corr`, `margin_corr`).

use actor::explore::Decision;
use actor::informed::ReturnCorrelation;
use clusterer::build::BuildStats;

use crate::metrics::run_log::Cell;

/// Choices are scored against the discounted return of this many following steps, over the
/// latest `RETURN_WINDOW` of them.
const RETURN_HORIZON: u32 = 100;
const RETURN_WINDOW: usize = 5000;

/// The selection diagnostics of one run: counts since the last row, and two rolling
/// correlations that a checkpoint keeps (they span rows).
#[derive(Clone, Debug)]
pub struct SelectionStats {
    selections: u64,
    select_s: f64,
    entropy_sum: f64,
    /// Steps that fell back to a plain sample for want of a model (over the whole run).
    fallbacks: u64,
    one_cluster: u64,
    /// Choices that took an expert proposal over the policy's samples.
    proposed: u64,
    spread_sum: f64,
    spread_count: u64,
    /// The chosen value, and its margin over the candidates' mean, against the return that
    /// followed.
    returns: ReturnCorrelation,
    margins: ReturnCorrelation,
}

impl SelectionStats {
    /// Fresh counts, with the correlations a checkpoint saved (or new ones, discounted by `gamma`).
    pub fn new(gamma: f64, saved: Option<(ReturnCorrelation, ReturnCorrelation)>) -> Self {
        let (returns, margins) = saved.unwrap_or_else(|| {
            (
                ReturnCorrelation::new(RETURN_HORIZON, gamma, RETURN_WINDOW),
                ReturnCorrelation::new(RETURN_HORIZON, gamma, RETURN_WINDOW),
            )
        });
        Self {
            selections: 0,
            select_s: 0.0,
            entropy_sum: 0.0,
            fallbacks: 0,
            one_cluster: 0,
            proposed: 0,
            spread_sum: 0.0,
            spread_count: 0,
            returns,
            margins,
        }
    }

    /// One step's choice, made in `act_s`; `track_return` for the env whose return is followed.
    pub fn note(&mut self, decision: &Decision, act_s: f64, track_return: bool) {
        self.selections += 1;
        self.select_s += act_s;
        match decision {
            Decision::Sample { fallback } => self.fallbacks += u64::from(*fallback),
            Decision::Chosen(choice) => {
                self.entropy_sum += choice.entropy() as f64;
                self.one_cluster += u64::from(choice.one_cluster);
                self.proposed += u64::from(choice.proposed);
                if let Some(spread) = choice.value_spread {
                    self.spread_sum += spread as f64;
                    self.spread_count += 1;
                }
                if let Some(v) = choice.value.filter(|_| track_return) {
                    self.returns.chose(v);
                }
                if let Some(v) = choice.margin.filter(|_| track_return) {
                    self.margins.chose(v);
                }
            }
            Decision::Uniform => {}
        }
    }

    /// The reward that followed the followed env's choice, and whether its episode ended.
    pub fn reward(&mut self, reward: f64, episode_end: bool) {
        self.returns.reward(reward, episode_end);
        self.margins.reward(reward, episode_end);
    }

    /// The `selection.csv` row (after the step and wall columns) given the last rebuild and
    /// the model's version; the counts start again.
    pub fn row(&mut self, build: &BuildStats, model_version: u64) -> [Cell; 12] {
        let n = self.selections.max(1) as f64;
        let spread = (self.spread_count > 0).then(|| self.spread_sum / self.spread_count as f64);
        let cell = |v: Option<f64>| v.map_or(Cell::Blank, |v| Cell::Fixed(v, 4));
        let cells = [
            Cell::Int(build.n_clusters as u64),
            Cell::Fixed(build.linkage_s + build.kmeans_s, 4),
            Cell::Fixed(self.select_s / n * 1e6, 1),
            Cell::Fixed(self.entropy_sum / n, 4),
            Cell::F32(build.expert_fraction_top5),
            Cell::Int(self.fallbacks),
            Cell::Int(model_version),
            Cell::Fixed(self.one_cluster as f64 / n, 4),
            cell(spread),
            cell(self.returns.spearman()),
            cell(self.margins.spearman()),
            Cell::Fixed(self.proposed as f64 / n, 4),
        ];
        // `fallbacks` counts over the whole run; the rest since the last row.
        (self.selections, self.select_s, self.entropy_sum, self.one_cluster, self.proposed) = (0, 0.0, 0.0, 0, 0);
        (self.spread_sum, self.spread_count) = (0.0, 0);
        cells
    }

    /// What a checkpoint keeps: the two correlations' windows.
    pub fn saved(&self) -> (ReturnCorrelation, ReturnCorrelation) {
        (self.returns.clone(), self.margins.clone())
    }
}
