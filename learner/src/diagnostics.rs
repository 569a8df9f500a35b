//! What selective sampling's choices looked like since the last `selection.csv` row: how long
//! they took, how sure they were, how often the model could not tell the candidates apart, and
//! whether the values chosen predicted the return that followed (`return_corr`, `margin_corr`).
//! The choices are counted where they are made ([`actor::diagnostics`]); this sums the reports
//! of the synchronous trainer's envs, or of a distributed run's actors, into the rows.

use std::collections::BTreeMap;

use proto::wire::{ModelSummary, SelectionCounts, SelectionReport};

use crate::metrics::run_log::Cell;

/// The reports since the last row, and what spans rows.
#[derive(Clone, Debug, Default)]
pub struct SelectionLog {
    counts: SelectionCounts,
    /// Steps that fell back to a plain sample for want of a model, since the run (or its
    /// resume) started.
    fallbacks: u64,
    /// Each reporter's latest correlations: they are rolling windows, so the newest stands.
    correlations: BTreeMap<u32, [Option<f64>; 2]>,
    /// The newest model any reporter chose with.
    model: Option<ModelSummary>,
}

impl SelectionLog {
    /// One reporter's counts (the trainer is reporter 0; actors report by their id).
    pub fn absorb(&mut self, reporter: u32, report: &SelectionReport) {
        self.counts.add(&report.counts);
        self.fallbacks = self.fallbacks.saturating_add(report.counts.fallbacks);
        self.correlations.insert(reporter, [report.return_corr, report.margin_corr]);
        if report.model.is_some_and(|m| self.model.is_none_or(|have| m.version >= have.version)) {
            self.model = report.model;
        }
    }

    /// The `selection.csv` row (after the step and wall columns); the counts start again.
    /// With several actors the correlations are the mean of theirs (each over its own first env).
    pub fn row(&mut self) -> [Cell; 12] {
        let c = std::mem::take(&mut self.counts);
        let n = c.selections.max(1) as f64;
        let spread = (c.spread_count > 0).then(|| c.spread_sum / c.spread_count as f64);
        let mean = |which: usize| {
            let v: Vec<f64> = self.correlations.values().filter_map(|c| c[which]).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        let cell = |v: Option<f64>| v.map_or(Cell::Blank, |v| Cell::Fixed(v, 4));
        let m = self.model.unwrap_or_default();
        [
            Cell::Int(m.n_clusters),
            Cell::Fixed(m.build_s, 4),
            Cell::Fixed(c.select_s / n * 1e6, 1),
            Cell::Fixed(c.entropy_sum / n, 4),
            Cell::F32(m.expert_fraction_top5),
            Cell::Int(self.fallbacks),
            Cell::Int(m.version),
            Cell::Fixed(c.one_cluster as f64 / n, 4),
            cell(spread),
            cell(mean(0)),
            cell(mean(1)),
            Cell::Fixed(c.proposed as f64 / n, 4),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(selections: u64, one_cluster: u64, fallbacks: u64, version: u64, corr: f64) -> SelectionReport {
        SelectionReport {
            counts: SelectionCounts {
                selections,
                one_cluster,
                fallbacks,
                select_s: 1e-4 * selections as f64,
                ..Default::default()
            },
            model: Some(ModelSummary { version, n_clusters: 10 + version, build_s: 0.5, expert_fraction_top5: 0.25 }),
            return_corr: Some(corr),
            margin_corr: None,
        }
    }

    fn text(cells: &[Cell]) -> Vec<String> {
        cells.iter().map(|c| c.text()).collect()
    }

    /// Two actors' reports make one row: their counts summed, the newest model, the mean of
    /// their correlations; the next row counts afresh but keeps the run's fallbacks.
    #[test]
    fn actors_reports_sum_into_one_row_and_the_counts_start_again() {
        let mut log = SelectionLog::default();
        log.absorb(1, &report(30, 30, 2, 3, 0.5));
        log.absorb(2, &report(10, 0, 1, 2, -0.1));
        let row = text(&log.row());
        // n_clusters and version of model 3, one_cluster 30 of 40, fallbacks 3, mean ρ 0.2.
        assert_eq!((row[0].as_str(), row[5].as_str(), row[6].as_str()), ("13", "3", "3"));
        assert_eq!((row[7].as_str(), row[9].as_str(), row[10].as_str()), ("0.7500", "0.2000", ""));
        assert_eq!(row[2], "100.0", "select_us is the mean over choices");
        log.absorb(2, &report(10, 5, 1, 4, 0.3));
        let row = text(&log.row());
        assert_eq!((row[0].as_str(), row[5].as_str(), row[6].as_str()), ("14", "4", "4"));
        // Actor 1 has not reported again: its last correlation still counts.
        assert_eq!((row[7].as_str(), row[9].as_str()), ("0.5000", "0.4000"));
    }
}
