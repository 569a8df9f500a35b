//! Counting selective sampling's choices where they are made, for `selection.csv`: the
//! synchronous trainer keeps one [`ChoiceStats`] for its envs, a distributed actor one for its
//! own and sends what it counted with each batch ([`SelectionReport`]).

use proto::wire::{ModelSummary, SelectionCounts, SelectionReport};

use crate::explore::Decision;
use crate::informed::ReturnCorrelation;

/// Choices are scored against the discounted return of this many following steps, over the
/// latest `RETURN_WINDOW` of them.
const RETURN_HORIZON: u32 = 100;
const RETURN_WINDOW: usize = 5000;

/// Counts since they were last taken, and two rolling correlations that span them (a
/// checkpoint keeps those).
#[derive(Clone, Debug)]
pub struct ChoiceStats {
    counts: SelectionCounts,
    /// The newest model a choice was made with.
    model: Option<ModelSummary>,
    /// The chosen value, and its margin over the candidates' mean, against the return that
    /// followed.
    returns: ReturnCorrelation,
    margins: ReturnCorrelation,
}

impl ChoiceStats {
    /// Fresh counts, with the correlations a checkpoint saved (or new ones, discounted by `gamma`).
    pub fn new(gamma: f64, saved: Option<(ReturnCorrelation, ReturnCorrelation)>) -> Self {
        let (returns, margins) = saved.unwrap_or_else(|| {
            (
                ReturnCorrelation::new(RETURN_HORIZON, gamma, RETURN_WINDOW),
                ReturnCorrelation::new(RETURN_HORIZON, gamma, RETURN_WINDOW),
            )
        });
        Self { counts: SelectionCounts::default(), model: None, returns, margins }
    }

    /// One step's choice, made in `act_s`; `track_return` for the env whose return is followed.
    pub fn note(&mut self, decision: &Decision, act_s: f64, track_return: bool) {
        let c = &mut self.counts;
        c.selections += 1;
        c.select_s += act_s;
        match decision {
            Decision::Sample { fallback } => c.fallbacks += u64::from(*fallback),
            Decision::Chosen(choice) => {
                c.entropy_sum += choice.entropy() as f64;
                c.one_cluster += u64::from(choice.one_cluster);
                c.proposed += u64::from(choice.proposed);
                if let Some(spread) = choice.value_spread {
                    c.spread_sum += spread as f64;
                    c.spread_count += 1;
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

    /// The model the latest choices were made with.
    pub fn model(&mut self, model: ModelSummary) {
        self.model = Some(model);
    }

    /// The reward that followed the followed env's choice, and whether its episode ended.
    pub fn reward(&mut self, reward: f64, episode_end: bool) {
        self.returns.reward(reward, episode_end);
        self.margins.reward(reward, episode_end);
    }

    /// The counts since the last call (which start again), the newest model and the
    /// correlations as they stand.
    pub fn take(&mut self) -> SelectionReport {
        SelectionReport {
            counts: std::mem::take(&mut self.counts),
            model: self.model,
            return_corr: self.returns.spearman(),
            margin_corr: self.margins.spearman(),
        }
    }

    /// What a checkpoint keeps: the two correlations' windows.
    pub fn saved(&self) -> (ReturnCorrelation, ReturnCorrelation) {
        (self.returns.clone(), self.margins.clone())
    }
}
