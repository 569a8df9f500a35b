//! `learner grid FILE.toml`: a reproduction grid (envs × configs × seeds) run `parallel` at a
//! time, each run a `learner train` process in `OUT/CONFIG/ENV/seed-S`. Finished runs are
//! skipped and stopped ones resume from their checkpoints, so the command can simply be run
//! again after an interruption; at the end it aggregates (see [`crate::aggregate`]).
//!
//! ```toml
//! out = "results/grid-hopper"
//! steps = 100000
//! envs = ["hopper-v3"]
//! seeds = [1, 2, 3]
//! parallel = 2                      # default 2
//! budgets = [50000, 100000]
//! thresholds = { "hopper-v3" = 1000 }
//! [configs.sac]                     # any `learner train` keys; "{env}" is replaced by the env
//! [configs.ss-110]
//! exploration = "softmax"
//! ratio = "110"
//! seeds = [1, 2, 3, 4, 5]           # this config's own seeds instead of the grid's
//! ```
//!
//! A config may not set `steps`, `env` or `seed` (the grid's `steps`, `envs` and `seeds` do);
//! its runs take `threads = 1` unless it sets `threads`, since `parallel` runs share the cores.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use serde::Deserialize;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grid {
    pub out: PathBuf,
    pub steps: u64,
    pub envs: Vec<String>,
    pub seeds: Vec<u64>,
    #[serde(default = "two")]
    pub parallel: usize,
    #[serde(default)]
    pub budgets: Vec<f64>,
    #[serde(default)]
    pub thresholds: BTreeMap<String, f64>,
    pub configs: BTreeMap<String, toml::Table>,
}

fn two() -> usize {
    2
}

struct Job {
    dir: PathBuf,
    config: toml::Table,
}

fn substitute(table: &toml::Table, env: &str) -> toml::Table {
    table
        .iter()
        .map(|(k, v)| {
            let v = match v {
                toml::Value::String(s) => toml::Value::String(s.replace("{env}", env)),
                other => other.clone(),
            };
            (k.clone(), v)
        })
        .collect()
}

/// A config's own `seeds` (taken out of its table: it is the grid's key, not `train`'s), else
/// the grid's. Fig. 7 runs some rows on 5 seeds and the rest on 3, in one table.
fn own_seeds(label: &str, table: &mut toml::Table, grid: &[u64]) -> anyhow::Result<Vec<u64>> {
    let Some(value) = table.remove("seeds") else { return Ok(grid.to_vec()) };
    let bad = || anyhow::anyhow!("configs.{label}.seeds must be a non-empty list of seeds (whole numbers ≥ 0), not {value}");
    let seeds = Vec::<u64>::deserialize(value.clone()).map_err(|_| bad())?;
    if seeds.is_empty() {
        return Err(bad());
    }
    Ok(seeds)
}

/// What `learner train --config` would make of `config`, without training: unknown keys, bad
/// values and a missing expert dataset are all refused here.
fn check(config: &toml::Table) -> anyhow::Result<()> {
    let preset = match config.get("preset") {
        Some(v) => crate::config::Preset::deserialize(v.clone()).map_err(|e| anyhow::anyhow!("preset: {e}"))?,
        None => crate::config::Preset::Cleanrl,
    };
    let env = config.get("env").and_then(|v| v.as_str()).unwrap_or_default();
    let cfg = crate::config::TrainConfig::resolve(preset, env, None, config.clone())?;
    if let Some(path) = &cfg.expert_dataset {
        anyhow::ensure!(path.exists(), "expert_dataset {} does not exist", path.display());
    }
    Ok(())
}

/// Whether `dir/eval.csv` already has its final row: at `steps`, or past the run's
/// `wall_limit` seconds (its second column) when it has one.
fn finished(dir: &Path, steps: u64, wall_limit: u64) -> bool {
    // csv::read leaves out a last line without its newline (cut off by a crash): such a run
    // resumes and writes it again.
    let Ok((_, rows)) = crate::metrics::csv::read(&dir.join("eval.csv")) else { return false };
    let Some(last) = rows.last() else { return false };
    last[0] == steps as f64 || (wall_limit > 0 && last[1] >= wall_limit as f64)
}

/// How often the grid reports its running runs.
const PROGRESS_EVERY: Duration = Duration::from_secs(300);

/// The last complete row of a run's train.csv: its step and steps/s.
fn last_row(dir: &Path) -> Option<(f64, f64)> {
    crate::metrics::csv::read(&dir.join("train.csv")).ok().and_then(|(header, rows)| {
        let rate = header.iter().position(|h| h == "steps_per_s")?;
        rows.last().map(|r| (r[0], r[rate]))
    })
}

/// Steps a run still has to go (all of them before its first row; a resumed run goes on from
/// its checkpoint, at most a row behind).
fn steps_left(dir: &Path, steps: u64) -> u64 {
    steps.saturating_sub(last_row(dir).map_or(0, |(step, _)| step as u64))
}

/// The grid's ETA: the steps left over all runs at the wall seconds per step of the runs this
/// command finished (a per-run mean would count a resumed run's last few steps as a whole run).
fn grid_eta_s(finished: &[(f64, u64)], steps_left: u64, parallel: usize) -> Option<f64> {
    let (wall, steps) = finished.iter().fold((0.0, 0u64), |(w, n), &(s, k)| (w + s, n + k));
    (steps > 0).then(|| wall / steps as f64 * steps_left as f64 / parallel.max(1) as f64)
}

/// A running run's step, rate and ETA, from the last complete row of its train.csv.
fn run_progress(dir: &Path, steps: u64, running: Duration) -> String {
    let last = last_row(dir);
    match last {
        Some((step, rate)) if rate > 0.0 => {
            let eta = (steps as f64 - step).max(0.0) / rate;
            format!("{} at step {step:.0}/{steps} ({rate:.0} steps/s), ETA {eta:.0}s", dir.display())
        }
        _ => format!("{} running for {:.0} s, no train.csv row yet", dir.display(), running.as_secs_f64()),
    }
}

fn wall_limit(config: &toml::Table) -> u64 {
    config.get("wall_limit").and_then(|v| v.as_integer()).and_then(|v| u64::try_from(v).ok()).unwrap_or(0)
}

/// Asks a run to stop the way a user would, so that it writes its checkpoint first.
fn terminate(child: &Child) {
    let Ok(pid) = libc::pid_t::try_from(child.id()) else { return };
    // SAFETY: kill(2) only sends a signal; the pid is our own child, not yet reaped.
    unsafe {
        libc::kill(pid, libc::SIGTERM);
    }
}

fn start(bin: &Path, job: &Job) -> anyhow::Result<Child> {
    std::fs::create_dir_all(&job.dir)?;
    let log = std::fs::OpenOptions::new().create(true).append(true).open(job.dir.join("log.txt"))?;
    let mut cmd = Command::new(bin);
    cmd.arg("train");
    if crate::checkpoint::exists(&job.dir) {
        // The run's own config.toml applies; only the target and the wall limit may have grown
        // (`finished` judges the run by the grid's, so the run must stop by the same one).
        let steps = job.config.get("steps").and_then(|v| v.as_integer()).unwrap_or(0);
        cmd.args(["--resume", "--steps", &steps.to_string()]);
        cmd.args(["--wall-limit", &wall_limit(&job.config).to_string()]);
    } else {
        let file = job.dir.join("grid-config.toml");
        std::fs::write(&file, toml::to_string(&job.config)?)?;
        cmd.arg("--config").arg(&file);
    }
    cmd.arg("--out").arg(&job.dir).stdout(log.try_clone()?).stderr(log).stdin(Stdio::null());
    cmd.spawn().with_context(|| format!("cannot start {}", bin.display()))
}

/// Keeps only the configs named in `only` (all when it is empty): a long grid's key rows can
/// run first (Fig. 7's SAC and SS-112 seeds before its other rows) without a second file whose
/// copies of the configs could drift from the first's.
fn keep(configs: &mut BTreeMap<String, toml::Table>, only: &[String]) -> anyhow::Result<()> {
    if only.is_empty() {
        return Ok(());
    }
    let unknown: Vec<&String> = only.iter().filter(|c| !configs.contains_key(*c)).collect();
    if !unknown.is_empty() {
        let known: Vec<&String> = configs.keys().collect();
        bail!("--configs names {unknown:?}, which the grid does not have (it has {known:?})");
    }
    configs.retain(|label, _| only.contains(label));
    Ok(())
}

/// `only`: the configs to run (empty: all); `parallel`: runs at a time instead of the file's.
pub fn run(file: &Path, only: &[String], parallel: Option<usize>) -> anyhow::Result<String> {
    let text = std::fs::read_to_string(file).with_context(|| format!("cannot read {}", file.display()))?;
    let mut grid: Grid = toml::from_str(&text).with_context(|| format!("{} is not a valid grid", file.display()))?;
    if grid.configs.is_empty() || grid.envs.is_empty() || grid.seeds.is_empty() {
        bail!("{}: configs, envs and seeds must each list at least one entry", file.display());
    }
    // The summary at the end still covers every config of the file that has runs.
    let all_configs: Vec<String> = grid.configs.keys().cloned().collect();
    keep(&mut grid.configs, only).with_context(|| format!("{}", file.display()))?;
    if let Some(p) = parallel {
        anyhow::ensure!(p >= 1, "--parallel must be at least 1, got {p}");
        grid.parallel = p;
    }
    let bin = std::env::current_exe().context("locating the learner binary")?;
    let mut configs = Vec::new();
    for (label, table) in &grid.configs {
        let mut table = table.clone();
        let seeds = own_seeds(label, &mut table, &grid.seeds).with_context(|| format!("{}", file.display()))?;
        // The grid sets these for every run; a config's own would be dropped without a word.
        if let Some(key) = ["steps", "env", "seed"].into_iter().find(|k| table.contains_key(*k)) {
            bail!("{}: [configs.{label}] sets {key}, which the grid sets for every run (steps, envs, seeds)", file.display());
        }
        configs.push((label, table, seeds));
    }
    // The grid's seeds in its order, then any that only some configs have; each once, since a
    // repeated seed would put two processes on one run's folder.
    let mut seeds: Vec<u64> = Vec::new();
    for own in std::iter::once(&grid.seeds).chain(configs.iter().map(|(_, _, own)| own)) {
        for s in own {
            if !seeds.contains(s) {
                seeds.push(*s);
            }
        }
    }
    let mut jobs = Vec::new();
    // Seed-major, so a grid stopped part-way leaves every config and env at the same number of
    // seeds, which is a table that can be read.
    for &seed in &seeds {
        for env in &grid.envs {
            for (label, table, own) in &configs {
                if !own.contains(&seed) {
                    continue;
                }
                let mut config = substitute(table, env);
                config.insert("env".into(), toml::Value::String(env.clone()));
                config.insert("seed".into(), toml::Value::Integer(seed as i64));
                config.insert("steps".into(), toml::Value::Integer(grid.steps as i64));
                config.entry("threads").or_insert(toml::Value::Integer(1));
                let dir = grid.out.join(label).join(env).join(format!("seed-{seed}"));
                jobs.push(Job { dir, config });
            }
        }
    }
    // A typo in the last configuration should not surface hours into the grid.
    for job in &jobs {
        check(&job.config).with_context(|| format!("{}: the run {} would fail", file.display(), job.dir.display()))?;
    }
    let total = jobs.len();
    let mut queue: Vec<Job> = jobs.into_iter().filter(|j| !finished(&j.dir, grid.steps, wall_limit(&j.config))).collect();
    queue.reverse();
    eprintln!("grid: {total} runs, {} to do, {} at a time", queue.len(), grid.parallel);
    // Each running run's job, process, start and steps left at its start.
    let mut running: Vec<(Job, Child, Instant, u64)> = Vec::new();
    let mut failed = Vec::new();
    let mut done = total - queue.len();
    // Wall seconds and steps of the runs this command finished: the ETA's rate.
    let mut took: Vec<(f64, u64)> = Vec::new();
    // A stop (SIGINT, SIGTERM) goes on to the runs, which checkpoint; nothing new starts, and the
    // same command later resumes them. Without this, `kill` on the grid would orphan its runs.
    let stop = crate::train::stop_on_signals()?;
    let mut forwarded = false;
    let mut reported = Instant::now();
    while !queue.is_empty() || !running.is_empty() {
        // The runs' own progress lines go to their log.txt: a line here every few minutes.
        if reported.elapsed() >= PROGRESS_EVERY {
            reported = Instant::now();
            for (job, _, started, _) in &running {
                eprintln!("grid: {}", run_progress(&job.dir, grid.steps, started.elapsed()));
            }
        }
        if stop.load(Ordering::Relaxed) && !forwarded {
            for (job, child, _, _) in &running {
                eprintln!("grid: stopping {}", job.dir.display());
                terminate(child);
            }
            queue.clear();
            forwarded = true;
        }
        while !forwarded && running.len() < grid.parallel.max(1) {
            let Some(job) = queue.pop() else { break };
            eprintln!("grid: start {}", job.dir.display());
            let child = start(&bin, &job)?;
            let left = steps_left(&job.dir, grid.steps);
            running.push((job, child, Instant::now(), left));
        }
        std::thread::sleep(Duration::from_millis(500));
        let mut i = 0;
        while i < running.len() {
            if let Some(status) = running[i].1.try_wait()? {
                let (job, _, started, left_at_start) = running.swap_remove(i);
                if status.success() && finished(&job.dir, grid.steps, wall_limit(&job.config)) {
                    done += 1;
                    let wall = started.elapsed().as_secs_f64();
                    took.push((wall, left_at_start));
                    let left: u64 =
                        queue.iter().chain(running.iter().map(|r| &r.0)).map(|j| steps_left(&j.dir, grid.steps)).sum();
                    let eta = grid_eta_s(&took, left, grid.parallel).map_or("?".into(), |s| format!("{:.1}", s / 3600.0));
                    eprintln!(
                        "grid: done {} in {wall:.0} s; {done} of {total} done, {} running, {} queued, ETA ~{eta} h",
                        job.dir.display(),
                        running.len(),
                        queue.len(),
                    );
                } else if (forwarded || stop.load(Ordering::Relaxed)) && status.success() {
                    // Ctrl-C reaches the whole process group: a run may stop before the grid does.
                    eprintln!("grid: stopped {} (resumes from its checkpoint)", job.dir.display());
                } else {
                    eprintln!("grid: FAILED {} ({status}); see its log.txt", job.dir.display());
                    failed.push(job.dir);
                }
            } else {
                i += 1;
            }
        }
    }
    // A grid stopped early may not have reached every configuration yet.
    let configs: Vec<(String, PathBuf)> =
        all_configs.iter().map(|l| (l.clone(), grid.out.join(l))).filter(|(_, d)| d.is_dir()).collect();
    let budgets = if grid.budgets.is_empty() { vec![grid.steps as f64] } else { grid.budgets.clone() };
    let md = crate::aggregate::aggregate(&grid.out, &configs, &budgets, &grid.thresholds, &grid.envs)?;
    if forwarded {
        bail!("stopped by a signal; run `learner grid {}` again to resume\n{md}", file.display());
    }
    if !failed.is_empty() {
        bail!("{} of {total} runs failed: {:?}\n{md}", failed.len(), failed);
    }
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn configs() -> BTreeMap<String, toml::Table> {
        ["sac", "ss-112", "rlpd"].iter().map(|c| (c.to_string(), toml::Table::new())).collect()
    }

    #[test]
    fn configs_can_be_picked_and_an_unknown_one_is_named() {
        let mut all = configs();
        keep(&mut all, &[]).unwrap();
        assert_eq!(all.len(), 3);
        let mut some = configs();
        keep(&mut some, &["ss-112".into(), "sac".into()]).unwrap();
        assert_eq!(some.keys().collect::<Vec<_>>(), ["sac", "ss-112"]);
        let err = keep(&mut configs(), &["sac".into(), "ss-11".into()]).unwrap_err().to_string();
        assert!(err.contains("\"ss-11\"") && err.contains("\"rlpd\""), "{err}");
    }

    /// A resumed run that had 100 steps left must not make the ETA count whole runs as 100
    /// steps' time: the rate is per step.
    #[test]
    fn the_grid_eta_is_the_steps_left_at_the_finished_runs_seconds_per_step() {
        assert_eq!(grid_eta_s(&[], 5000, 2), None);
        // 10 s for 100 steps and 990 s for 9900: 0.1 s a step; 20,000 steps left, 2 at a time.
        assert_eq!(grid_eta_s(&[(10.0, 100), (990.0, 9900)], 20_000, 2), Some(1000.0));
        let dir = std::env::temp_dir().join(format!("ss-grid-left-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(steps_left(&dir, 1000), 1000);
        std::fs::write(dir.join("train.csv"), "step,wall_s,steps_per_s\n400,20.0,20\n").unwrap();
        assert_eq!(steps_left(&dir, 1000), 600);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_running_run_reports_its_step_rate_and_eta() {
        let dir = std::env::temp_dir().join(format!("ss-grid-progress-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let line = run_progress(&dir, 1000, Duration::from_secs(7));
        assert!(line.contains("running for 7 s"), "{line}");
        std::fs::write(dir.join("train.csv"), "step,wall_s,steps_per_s\n200,10.0,40\n400,20.0,20\n").unwrap();
        let line = run_progress(&dir, 1000, Duration::from_secs(20));
        assert!(line.ends_with("at step 400/1000 (20 steps/s), ETA 30s"), "{line}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_run_is_finished_by_its_last_complete_evaluation_only() {
        let dir = std::env::temp_dir().join(format!("ss-grid-finished-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let eval = |text: &str| std::fs::write(dir.join("eval.csv"), text).unwrap();
        let head = "step,wall_s,return_mean,return_std,return_min,return_max\n";
        eval(&format!("{head}500,1.0,1,0,1,1\n1000,2.0,1,0,1,1\n"));
        assert!(finished(&dir, 1000, 0));
        // The final row without its newline: cut off by a crash, so the run must resume.
        eval(&format!("{head}500,1.0,1,0,1,1\n1000,2.0,1,0,1,1"));
        assert!(!finished(&dir, 1000, 0));
        // Past its wall limit by the second column.
        eval(&format!("{head}500,7300.5,1,0,1,1\n"));
        assert!(finished(&dir, 1000, 7200) && !finished(&dir, 1000, 0));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
