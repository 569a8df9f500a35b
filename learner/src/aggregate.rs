//! Seeds → statistics: return at fixed budgets (mean ± sample std over seeds), env steps and
//! wall seconds to reach a threshold, and curves with a shaded ±1 std band.
//!
//! Input layout, as `scripts/bench-learning.sh` writes it: `DIR/ENV/seed-S/eval.csv`, one `DIR`
//! per configuration (labelled on the command line).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::metrics::csv;
use crate::metrics::plot::{self, Curve};

/// One seed's evaluation curve: `(step, wall_s, return_mean)` rows, and whether the run is over
/// (at its `steps`, or out of its `wall_limit`) rather than stopped or still going.
struct Run {
    rows: Vec<(f64, f64, f64)>,
    ended: bool,
}

/// Whether a run whose last evaluation is `last` has ended, by the `steps` and `wall_limit` of
/// its own `config.toml`. Without a readable one only the budgets tell: a run counts once it has
/// got there, never early.
fn ended(seed_dir: &Path, last: Option<&(f64, f64, f64)>) -> bool {
    let Some(&(step, wall, _)) = last else { return false };
    let Ok(text) = std::fs::read_to_string(seed_dir.join("config.toml")) else { return false };
    let Ok(cfg) = text.parse::<toml::Table>() else { return false };
    let int = |k: &str| cfg.get(k).and_then(|v| v.as_integer()).filter(|&v| v > 0).map(|v| v as f64);
    int("steps").is_some_and(|s| step >= s) || int("wall_limit").is_some_and(|w| wall >= w)
}

/// Over seeds: the sample standard deviation (see [`proto::stats::mean_sample_std`]).
use proto::stats::mean_sample_std as mean_std;

fn load_runs(dir: &Path) -> anyhow::Result<BTreeMap<String, Vec<Run>>> {
    let mut out = BTreeMap::new();
    let entries = std::fs::read_dir(dir).with_context(|| format!("cannot read {}", dir.display()))?;
    for env in entries {
        let env = env?.path();
        if !env.is_dir() {
            continue;
        }
        let mut runs = Vec::new();
        let mut seeds: Vec<PathBuf> = std::fs::read_dir(&env)?.filter_map(|e| e.ok().map(|e| e.path())).collect();
        seeds.sort();
        for seed in seeds {
            let f = seed.join("eval.csv");
            if !f.is_file() {
                continue;
            }
            let (header, rows) = csv::read(&f)?;
            let c = csv::columns(&f, &header, &["step", "wall_s", "return_mean"])?;
            let rows: Vec<_> = rows.iter().map(|r| (r[c[0]], r[c[1]], r[c[2]])).collect();
            runs.push(Run { ended: ended(&seed, rows.last()), rows });
        }
        if !runs.is_empty() {
            let name = env.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            out.insert(name, runs);
        }
    }
    Ok(out)
}

/// `selection.csv` of every seed under `env_dir`, as runs of `(step, wall_s, expert_fraction_top5)`.
fn selection_runs(env_dir: &Path) -> anyhow::Result<Vec<Run>> {
    let mut runs = Vec::new();
    let Ok(entries) = std::fs::read_dir(env_dir) else { return Ok(runs) };
    let mut seeds: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    seeds.sort();
    for seed in seeds {
        let f = seed.join("selection.csv");
        if f.is_file() {
            let (header, rows) = csv::read(&f)?;
            let c = csv::columns(&f, &header, &["step", "wall_s", "expert_fraction_top5", "model_version"])?;
            let rows = rows.iter().filter(|r| r[c[3]] > 0.0).map(|r| (r[c[0]], r[c[1]], r[c[2]])).collect();
            // Drawn as far as each seed got (`mean_curve`); whether it ended does not matter there.
            runs.push(Run { rows, ended: false });
        }
    }
    Ok(runs)
}

/// The return of `run` at the last evaluation at or before `budget`; none while the run has
/// not got that far (a run still going must not count with an early value).
fn at_budget(run: &Run, budget: f64) -> Option<f64> {
    if run.rows.last().is_none_or(|r| r.0 < budget) {
        return None;
    }
    run.rows.iter().rev().find(|r| r.0 <= budget).map(|r| r.2)
}

/// What a run cost in wall seconds up to `budget`: at its last evaluation at or before it; for a
/// run its wall limit ended earlier, what it cost by then. None for a run stopped or still going
/// short of the budget: its cost so far would understate the row's.
fn wall_at(run: &Run, budget: f64) -> Option<f64> {
    if !run.ended && run.rows.last().is_none_or(|r| r.0 < budget) {
        return None;
    }
    run.rows.iter().rev().find(|r| r.0 <= budget).map(|r| r.1)
}

/// Mean curve over seeds: at each evaluated step, over the seeds that have got that far, so a run
/// still going counts as far as it got (as at the budgets). A step that some seed went past without
/// evaluating there (the extra evaluation a stop adds) is left out rather than drawn from a subset.
fn mean_curve(runs: &[Run]) -> Vec<(f64, f64, f64)> {
    let mut steps: Vec<f64> = runs.iter().flat_map(|r| r.rows.iter().map(|x| x.0)).collect();
    steps.sort_by(f64::total_cmp);
    steps.dedup();
    steps
        .into_iter()
        .filter_map(|step| {
            let v: Option<Vec<f64>> = runs
                .iter()
                .filter(|r| r.rows.last().is_some_and(|l| l.0 >= step))
                .map(|r| r.rows.iter().find(|x| x.0 == step).map(|x| x.2))
                .collect();
            v.map(|v| {
                let (m, s) = mean_std(&v);
                (step, m, s)
            })
        })
        .collect()
}

/// The time average of a seed's return curve (linear between evaluations) over `[lo, hi]`, from
/// its first evaluation if that comes later; None until the run has reached `hi`. One evaluation
/// of a noisy task says little, so the tables also give this over the last 20 % and the whole run.
fn time_average(run: &Run, lo: f64, hi: f64) -> Option<f64> {
    let first = run.rows.first()?.0;
    if run.rows.last()?.0 < hi {
        return None;
    }
    let lo = lo.max(first);
    if hi <= lo {
        return at_budget(run, hi);
    }
    let mut area = 0.0;
    for w in run.rows.windows(2) {
        let ((x0, _, y0), (x1, _, y1)) = (w[0], w[1]);
        let (a, b) = (x0.max(lo), x1.min(hi));
        if b > a && x1 > x0 {
            let at = |x: f64| y0 + (y1 - y0) * (x - x0) / (x1 - x0);
            area += (b - a) * (at(a) + at(b)) / 2.0;
        }
    }
    Some(area / (hi - lo))
}

/// When a seed first reached a threshold.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Reach {
    /// Steps and wall seconds at the first evaluation ≥ the threshold.
    At(f64, f64),
    /// Not by the end of the run: at least its last evaluation's steps and wall seconds.
    Never(f64, f64),
}

/// None while the run has neither reached the threshold nor `horizon`, and has not ended (it may
/// yet).
fn to_threshold(run: &Run, threshold: f64, horizon: f64) -> Option<Reach> {
    if let Some(r) = run.rows.iter().find(|r| r.2 >= threshold) {
        return Some(Reach::At(r.0, r.1));
    }
    run.rows.last().filter(|l| run.ended || l.0 >= horizon).map(|l| Reach::Never(l.0, l.1))
}

/// Evaluations whose mean must stay at the threshold for [`to_threshold_held`].
const HELD: usize = 3;

/// Like [`to_threshold`], at the first evaluation from which it and the next `HELD − 1` average
/// at least the threshold: with a few noisy evaluation episodes, one lucky evaluation is not
/// learning (on lane-change-v0 a first crossing at 5k fell back to 30 at 6k).
fn to_threshold_held(run: &Run, threshold: f64, horizon: f64) -> Option<Reach> {
    let held = run.rows.windows(HELD).find(|w| w.iter().map(|r| r.2).sum::<f64>() / HELD as f64 >= threshold);
    if let Some(w) = held {
        return Some(Reach::At(w[0].0, w[0].1));
    }
    run.rows.last().filter(|l| run.ended || l.0 >= horizon).map(|l| Reach::Never(l.0, l.1))
}

/// Steps and wall seconds to a threshold over the seeds that have settled it (reached it, or
/// ended without). A seed that never got there counts at the end of its run, so the mean
/// becomes a lower bound: averaging only the seeds that did would rank a config that fails in
/// one seed of three ahead of one that always succeeds.
struct ThresholdStats {
    hit: usize,
    settled: usize,
    steps: (f64, f64),
    wall: (f64, f64),
}

impl ThresholdStats {
    fn of(reaches: &[Reach]) -> Self {
        let (steps, wall): (Vec<f64>, Vec<f64>) = reaches
            .iter()
            .map(|r| match *r {
                Reach::At(s, w) | Reach::Never(s, w) => (s, w),
            })
            .unzip();
        let hit = reaches.iter().filter(|r| matches!(r, Reach::At(..))).count();
        Self { hit, settled: reaches.len(), steps: mean_std(&steps), wall: mean_std(&wall) }
    }

    /// The steps and wall-seconds cells of `of` seeds.
    fn cells(&self, of: usize) -> (String, String) {
        let going = if self.settled < of { format!(", {} still going", of - self.settled) } else { String::new() };
        if self.hit == 0 {
            return (format!("not reached (0/{of}{going})"), "–".into());
        }
        let bound = if self.hit < self.settled { "≥ " } else { "" };
        let spread = |(m, s): (f64, f64)| if self.settled > 1 { format!("{m:.0} ± {s:.0}") } else { format!("{m:.0}") };
        (format!("{bound}{} ({}/{of}{going})", spread(self.steps), self.hit), format!("{bound}{}", spread(self.wall)))
    }
}

/// Decimals for an env's returns: reacher's (about −4) need two to tell configs apart, hopper's
/// (thousands) none.
fn decimals(scale: f64) -> usize {
    match scale.abs() {
        s if s >= 100.0 => 0,
        s if s >= 10.0 => 1,
        _ => 2,
    }
}

/// A table cell: mean ± std over `n` seeds; seeds that have not got there yet are left out, and
/// said so.
fn cell(mean: f64, std: f64, n: usize, of: usize, digits: usize) -> String {
    let partial = if n < of { format!(" ({n}/{of} seeds)") } else { String::new() };
    // One seed has no spread to show; "± 0" would claim one.
    let spread = if n > 1 { format!(" ± {std:.digits$}") } else { String::new() };
    format!("{mean:.digits$}{spread}{partial}")
}

/// Writes `OUT/summary.md`, `OUT/summary.csv` and one `OUT/ENV.png` per environment (of `envs`,
/// or every one found if it is empty); returns the markdown.
pub fn aggregate(
    out: &Path,
    configs: &[(String, PathBuf)],
    budgets: &[f64],
    thresholds: &BTreeMap<String, f64>,
    envs: &[String],
) -> anyhow::Result<String> {
    std::fs::create_dir_all(out)?;
    let mut by_env: BTreeMap<String, Vec<(String, Vec<Run>)>> = BTreeMap::new();
    for (label, dir) in configs {
        for (env, runs) in load_runs(dir)? {
            if !envs.is_empty() && !envs.contains(&env) {
                continue;
            }
            by_env.entry(env).or_default().push((label.clone(), runs));
        }
    }
    let mut md = String::new();
    // `statistic`: return `at` a budget, time-averaged over the `last20` % or the `whole` run up
    // to it; or `steps_to`, `wall_s_to`, `steps_to_held` the threshold `at` (seeds: those that
    // reached it; one that did not counts at its end, as in the table).
    let mut csv_out = String::from("env,config,seeds,statistic,at,mean,std\n");
    for (env, cfgs) in &by_env {
        writeln!(md, "### {env}\n")?;
        let mut head = String::from("| config | seeds |");
        let mut rule = String::from("|---|---|");
        for b in budgets {
            write!(head, " return @ {}k |", b / 1000.0)?;
            rule.push_str("---|");
        }
        // The averages run up to the largest budget some seed has reached, and from the first
        // evaluation every seed has (before it there is no curve to average).
        let last = cfgs.iter().flat_map(|(_, runs)| runs.iter().filter_map(|r| r.rows.last().map(|l| l.0))).fold(0.0, f64::max);
        let first = cfgs.iter().flat_map(|(_, runs)| runs.iter().filter_map(|r| r.rows.first().map(|f| f.0))).fold(0.0, f64::max);
        let horizon = budgets.iter().copied().filter(|&b| b <= last).reduce(f64::max);
        if let Some(h) = horizon {
            write!(
                head,
                " mean, last 20 % of {}k | mean, {}k–{}k | wall s to {}k |",
                h / 1000.0,
                first / 1000.0,
                h / 1000.0,
                h / 1000.0
            )?;
            rule.push_str("---|---|---|");
        }
        let threshold = thresholds.get(env);
        let scale = threshold.copied().unwrap_or_else(|| {
            cfgs.iter().flat_map(|(_, runs)| runs.iter().filter_map(|r| r.rows.last().map(|l| l.2.abs()))).fold(0.0, f64::max)
        });
        let digits = decimals(scale);
        if let Some(t) = threshold {
            write!(head, " steps to {t} | wall s to {t} | steps to {t}, held |")?;
            rule.push_str("---|---|---|");
        }
        writeln!(md, "{head}\n{rule}")?;
        let mut curves = Vec::new();
        for (label, runs) in cfgs {
            let mut line = format!("| {label} | {} |", runs.len());
            for &b in budgets {
                let v: Vec<f64> = runs.iter().filter_map(|r| at_budget(r, b)).collect();
                if v.is_empty() {
                    line.push_str(" – |");
                } else {
                    let (m, s) = mean_std(&v);
                    write!(line, " {} |", cell(m, s, v.len(), runs.len(), digits))?;
                    writeln!(csv_out, "{env},{label},{},at,{b},{m},{s}", v.len())?;
                }
            }
            if let Some(h) = horizon {
                for (statistic, lo) in [("last20", 0.8 * h), ("whole", first)] {
                    let v: Vec<f64> = runs.iter().filter_map(|r| time_average(r, lo, h)).collect();
                    if v.is_empty() {
                        line.push_str(" – |");
                        continue;
                    }
                    let (m, s) = mean_std(&v);
                    write!(line, " {} |", cell(m, s, v.len(), runs.len(), digits))?;
                    writeln!(csv_out, "{env},{label},{},{statistic},{h},{m},{s}", v.len())?;
                }
                // What each point of the row cost (issue 32 item 5).
                let v: Vec<f64> = runs.iter().filter_map(|r| wall_at(r, h)).collect();
                if v.is_empty() {
                    line.push_str(" – |");
                } else {
                    let (m, s) = mean_std(&v);
                    write!(line, " {} |", cell(m, s, v.len(), runs.len(), 0))?;
                    writeln!(csv_out, "{env},{label},{},wall_s,{h},{m},{s}", v.len())?;
                }
            }
            if let Some(&t) = threshold {
                let reaches: Vec<Reach> = runs.iter().filter_map(|r| to_threshold(r, t, horizon.unwrap_or(last))).collect();
                let held: Vec<Reach> = runs.iter().filter_map(|r| to_threshold_held(r, t, horizon.unwrap_or(last))).collect();
                let (reached, held) = (ThresholdStats::of(&reaches), ThresholdStats::of(&held));
                let (steps, wall) = reached.cells(runs.len());
                write!(line, " {steps} | {wall} | {} |", held.cells(runs.len()).0)?;
                for (statistic, stats, (m, s)) in [
                    ("steps_to", &reached, reached.steps),
                    ("wall_s_to", &reached, reached.wall),
                    ("steps_to_held", &held, held.steps),
                ] {
                    if stats.hit > 0 {
                        writeln!(csv_out, "{env},{label},{},{statistic},{t},{m},{s}", stats.hit)?;
                    }
                }
            }
            writeln!(md, "{line}")?;
            curves.push((label.clone(), mean_curve(runs)));
        }
        writeln!(md)?;
        let mut notes = vec!["Mean ± sample std (n − 1) over seeds.".to_string()];
        if threshold.is_some() {
            notes.push("≥: a seed that never reached the threshold counts at the end of its run.".into());
            notes.push(format!("Held: the first evaluation from which {HELD} in a row average at least the threshold."));
        }
        writeln!(md, "{}\n", notes.join(" "))?;
        let curves: Vec<Curve> = curves.iter().map(|(l, p)| Curve { label: l, points: p.clone() }).collect();
        let title = format!("{env}: eval return, mean ± std over seeds");
        // A grid stopped before its first evaluation has nothing to draw yet; its table says so.
        if curves.iter().any(|c| !c.points.is_empty()) {
            plot::learning_curves(&out.join(format!("{env}.png")), &title, &curves)?;
        }
        // The paper's Fig. 4: the expert share of the five best clusters, where it was logged.
        let mut expert = Vec::new();
        for (label, dir) in configs {
            let runs = selection_runs(&dir.join(env))?;
            let points = mean_curve(&runs);
            if points.iter().any(|p| p.1 > 0.0) {
                expert.push(Curve { label, points });
            }
        }
        if !expert.is_empty() {
            let title = format!("{env}: expert fraction in the top-5 clusters");
            plot::curves_png(&out.join(format!("{env}-expert-top5.png")), &title, "expert fraction", &expert)?;
        }
    }
    std::fs::write(out.join("summary.md"), &md)?;
    std::fs::write(out.join("summary.csv"), csv_out)?;
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// eval.csv and selection.csv are read by their header's names, in any column order; a file
    /// without a needed column is named, not indexed past.
    #[test]
    fn runs_are_read_by_column_name() {
        let dir = std::env::temp_dir().join(format!("agg-cols-{}", std::process::id()));
        let seed = dir.join("hopper-v3/seed-1");
        std::fs::create_dir_all(&seed).unwrap();
        std::fs::write(seed.join("eval.csv"), "return_mean,step,wall_s\n10.5,1000,2\n20.5,2000,4\n").unwrap();
        let runs = load_runs(&dir).unwrap();
        assert_eq!(runs["hopper-v3"][0].rows, vec![(1000.0, 2.0, 10.5), (2000.0, 4.0, 20.5)]);
        let sel = "model_version,expert_fraction_top5,step,wall_s\n0,0.9,1000,2\n3,0.25,2000,4\n";
        std::fs::write(seed.join("selection.csv"), sel).unwrap();
        let sel = selection_runs(&dir.join("hopper-v3")).unwrap();
        assert_eq!(sel[0].rows, vec![(2000.0, 4.0, 0.25)], "rows before the first model are left out");
        std::fs::write(seed.join("eval.csv"), "step,wall_s\n1000,2\n").unwrap();
        let Err(err) = load_runs(&dir) else { panic!("an eval.csv without return_mean was read") };
        let err = err.to_string();
        assert!(err.contains("eval.csv") && err.contains("`return_mean`"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A run that has not ended: stopped, or still going.
    fn unended(rows: Vec<(f64, f64, f64)>) -> Run {
        Run { rows, ended: false }
    }

    #[test]
    fn a_runs_cost_is_its_wall_clock_at_the_budget_or_at_its_end() {
        let run = unended(vec![(50_000.0, 400.0, 100.0), (100_000.0, 900.0, 200.0), (100_500.0, 905.0, 210.0)]);
        assert_eq!(wall_at(&run, 100_000.0), Some(900.0));
        assert_eq!(wall_at(&run, 75_000.0), Some(400.0));
        assert_eq!(wall_at(&run, 10_000.0), None);
        // Stopped at 81k (a checkpoint lost with its machine): what it cost so far is not what
        // 100k costs, so it is left out, as its return is.
        let stopped = unended(vec![(50_000.0, 400.0, 100.0), (80_000.0, 700.0, 200.0)]);
        assert_eq!(wall_at(&stopped, 100_000.0), None);
        assert_eq!(wall_at(&stopped, 75_000.0), Some(400.0));
        // Its wall limit ended it at 80k: that is what the row costs.
        let out_of_time = Run { ended: true, ..stopped };
        assert_eq!(wall_at(&out_of_time, 100_000.0), Some(700.0));
    }

    #[test]
    fn a_run_has_ended_at_its_steps_or_its_wall_limit_by_its_own_config() {
        let dir = std::env::temp_dir().join(format!("aggregate-ended-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let last = (30_000.0, 7_200.5, 0.0);
        assert!(!ended(&dir, Some(&last)), "no config.toml: only the budgets tell");
        std::fs::write(dir.join("config.toml"), "steps = 100000\nwall_limit = 7200\n").unwrap();
        assert!(ended(&dir, Some(&last)), "out of its 2 hours");
        assert!(!ended(&dir, Some(&(30_000.0, 5_000.0, 0.0))), "stopped early");
        assert!(ended(&dir, Some(&(100_000.0, 5_000.0, 0.0))), "at its steps");
        std::fs::write(dir.join("config.toml"), "steps = 100000\nwall_limit = 0\n").unwrap();
        assert!(!ended(&dir, Some(&last)), "0 is no limit");
        std::fs::write(dir.join("config.toml"), "steps = [").unwrap();
        assert!(!ended(&dir, Some(&last)), "unreadable: as if absent");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_run_its_wall_limit_ended_short_of_the_horizon_never_reached_the_threshold() {
        let rows = vec![(1_000.0, 10.0, 100.0), (2_000.0, 7_201.0, 200.0)];
        let going = unended(rows.clone());
        let out_of_time = Run { rows, ended: true };
        assert_eq!(to_threshold(&going, 506.0, 40_000.0), None);
        assert_eq!(to_threshold(&out_of_time, 506.0, 40_000.0), Some(Reach::Never(2_000.0, 7_201.0)));
        assert_eq!(to_threshold_held(&out_of_time, 506.0, 40_000.0), Some(Reach::Never(2_000.0, 7_201.0)));
        let cells = ThresholdStats::of(&[]).cells(1);
        assert_eq!(cells.0, "not reached (0/1, 1 still going)");
    }

    #[test]
    fn a_run_counts_at_a_budget_only_once_it_got_there() {
        let done = unended(vec![(50_000.0, 1.0, 100.0), (100_000.0, 2.0, 200.0)]);
        let going = unended(vec![(25_000.0, 1.0, 300.0)]);
        assert_eq!(at_budget(&done, 100_000.0), Some(200.0));
        assert_eq!(at_budget(&done, 75_000.0), Some(100.0));
        assert_eq!(at_budget(&going, 25_000.0), Some(300.0));
        assert_eq!(at_budget(&going, 100_000.0), None);
    }

    #[test]
    fn time_averages_integrate_the_curve_between_evaluations() {
        let run = unended(vec![(5_000.0, 0.0, 0.0), (10_000.0, 0.0, 100.0), (20_000.0, 0.0, 100.0)]);
        // 5k–10k rises 0 → 100 (mean 50), 10k–20k stays at 100: (5 · 50 + 10 · 100) / 15.
        assert!((time_average(&run, 0.0, 20_000.0).unwrap() - 1250.0 / 15.0).abs() < 1e-9);
        assert_eq!(time_average(&run, 16_000.0, 20_000.0), Some(100.0));
        // 7.5k–10k: from 50 to 100, mean 75.
        assert!((time_average(&run, 7_500.0, 10_000.0).unwrap() - 75.0).abs() < 1e-9);
        assert_eq!(time_average(&run, 0.0, 25_000.0), None, "not there yet");
    }

    #[test]
    fn the_curve_follows_a_run_still_going_and_skips_one_off_evaluations() {
        let done = unended(vec![(5_000.0, 1.0, 10.0), (10_000.0, 2.0, 20.0), (15_000.0, 3.0, 30.0)]);
        let going = unended(vec![(5_000.0, 1.0, 30.0), (7_300.0, 1.5, 99.0), (10_000.0, 2.0, 40.0)]);
        let curve = mean_curve(&[done, going]);
        let s = 200f64.sqrt();
        assert_eq!(curve, vec![(5_000.0, 20.0, s), (10_000.0, 30.0, s), (15_000.0, 30.0, 0.0)]);
    }

    #[test]
    fn a_seed_that_never_reaches_the_threshold_counts_at_its_end() {
        let fast = unended(vec![(50_000.0, 500.0, 2500.0), (100_000.0, 1000.0, 2600.0)]);
        let never = unended(vec![(50_000.0, 500.0, 100.0), (100_000.0, 1000.0, 200.0)]);
        let going = unended(vec![(50_000.0, 500.0, 100.0)]);
        let reach = |r: &Run| to_threshold(r, 2000.0, 100_000.0);
        assert_eq!(reach(&fast), Some(Reach::At(50_000.0, 500.0)));
        assert_eq!(reach(&never), Some(Reach::Never(100_000.0, 1000.0)));
        assert_eq!(reach(&going), None, "it may still get there");
        let cells =
            |runs: &[&Run]| ThresholdStats::of(&runs.iter().filter_map(|r| reach(r)).collect::<Vec<_>>()).cells(runs.len());
        assert_eq!(cells(&[&fast, &fast]), ("50000 ± 0 (2/2)".to_string(), "500 ± 0".to_string()));
        // One failure in two must rank behind two successes: (50k + 100k) / 2, and the spread is
        // that of 50k and 100k.
        let s = 50_000.0 / 2f64.sqrt();
        assert_eq!(cells(&[&fast, &never]), (format!("≥ 75000 ± {s:.0} (1/2)"), format!("≥ 750 ± {:.0}", s / 100.0)));
        assert_eq!(cells(&[&never, &going]).0, "not reached (0/2, 1 still going)");
        // One settled seed has no spread to show.
        assert_eq!(cells(&[&fast, &going]).0, "50000 (1/2, 1 still going)");
    }

    #[test]
    fn a_held_threshold_ignores_one_lucky_evaluation() {
        let rows = [600.0, 30.0, 100.0, 550.0, 500.0, 520.0, 700.0];
        let run = unended(rows.iter().enumerate().map(|(i, &r)| (1000.0 * (i + 1) as f64, i as f64, r)).collect());
        assert_eq!(to_threshold(&run, 506.0, 7000.0), Some(Reach::At(1000.0, 0.0)));
        // 550, 500, 520 average 523: held from the fourth evaluation on.
        assert_eq!(to_threshold_held(&run, 506.0, 7000.0), Some(Reach::At(4000.0, 3.0)));
        assert_eq!(to_threshold_held(&run, 600.0, 7000.0), Some(Reach::Never(7000.0, 6.0)));
    }

    #[test]
    fn returns_get_the_decimals_their_scale_needs() {
        assert_eq!(cell(-4.2631, 0.151, 3, 3, decimals(-6.0)), "-4.26 ± 0.15");
        assert_eq!(cell(2780.4, 383.2, 3, 3, decimals(2000.0)), "2780 ± 383");
        assert_eq!(cell(45.67, 1.0, 1, 3, decimals(50.0)), "45.7 (1/3 seeds)");
    }

    #[test]
    fn the_spread_is_the_sample_std() {
        assert_eq!(mean_std(&[1.0, 3.0]), (2.0, 2f64.sqrt()));
        assert_eq!(mean_std(&[5.0]), (5.0, 0.0));
    }
}
