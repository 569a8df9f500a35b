//! `learner train` end to end: the real binary on pendulum-v1 with small networks.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_learner");

/// Small and quick, but every part of the loop runs: warm-up, updates, evaluation, checkpoints.
const QUICK: [&str; 14] = [
    "--env",
    "pendulum-v1",
    "--hidden",
    "32,32",
    "--batch-size",
    "32",
    "--learning-starts",
    "300",
    "--eval-every",
    "400",
    "--eval-episodes",
    "2",
    "--log-every",
    "200",
];

fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("learner-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn train(out: &Path, extra: &[&str]) -> Output {
    let out = Command::new(BIN).arg("train").args(QUICK).arg("--out").arg(out).args(extra).output().unwrap();
    out
}

fn ok(out: Output) -> Output {
    assert!(out.status.success(), "learner failed:\n{}", String::from_utf8_lossy(&out.stderr));
    out
}

/// The eval table without the wall-clock column: what must replay exactly.
fn returns(dir: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("eval.csv")).unwrap();
    text.lines()
        .map(|l| {
            let cols: Vec<&str> = l.split(',').collect();
            let mut kept = vec![cols[0]];
            kept.extend(&cols[2..]);
            kept.join(",")
        })
        .collect()
}

#[test]
fn same_seed_gives_identical_returns_and_another_seed_does_not() {
    let (a, b, c) = (tempdir("seed-a"), tempdir("seed-b"), tempdir("seed-c"));
    ok(train(&a, &["--steps", "1200", "--seed", "7"]));
    ok(train(&b, &["--steps", "1200", "--seed", "7"]));
    ok(train(&c, &["--steps", "1200", "--seed", "8"]));
    let (ra, rb, rc) = (returns(&a), returns(&b), returns(&c));
    assert_eq!(ra.len(), 4, "header + evals at 400, 800, 1200: {ra:?}");
    assert_eq!(ra, rb, "same seed must replay byte for byte");
    assert_ne!(ra[1..], rc[1..], "a different seed must give a different run");
    for f in ["episodes.csv", "train.csv", "config.toml", "curve.png", "checkpoint/weights.safetensors"] {
        assert!(a.join(f).is_file(), "{f} missing");
    }
    assert!(std::fs::read_dir(a.join("tb")).unwrap().count() == 1, "one TensorBoard events file");
}

#[test]
fn a_run_stopped_by_sigint_resumes_to_the_same_returns() {
    let (whole, parts) = (tempdir("whole"), tempdir("parts"));
    let steps = ["--steps", "2000", "--seed", "3", "--checkpoint-every", "250"];
    ok(train(&whole, &steps));

    let child = Command::new(BIN)
        .arg("train")
        .args(QUICK)
        .arg("--out")
        .arg(&parts)
        .args(steps)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Interrupt once learning is under way (400+ of 2000 steps; mid-episode too: episodes are
    // 200 steps and the signal lands anywhere), leaving most of the run to go.
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let rows = std::fs::read_to_string(parts.join("episodes.csv")).map(|t| t.lines().count()).unwrap_or(0);
        if rows > 2 {
            break;
        }
        assert!(Instant::now() < deadline, "run made no progress");
        std::thread::sleep(Duration::from_millis(5));
    }
    // Frozen first: on a fast machine the run's last 1600 steps took less than the twin below
    // needs to start, so the SIGINT landed after the end (CI, stop 17). Stopped, the run still
    // holds its lock, and the SIGINT is delivered the moment it continues.
    let pid = child.id() as libc::pid_t;
    assert_eq!(unsafe { libc::kill(pid, libc::SIGSTOP) }, 0);
    // A second learner on the same folder would truncate the CSVs under this one: refused, and
    // the returns compared at the end show the first run was not disturbed.
    let twin = Command::new(BIN).args(["train", "--resume"]).arg(&parts).output().unwrap();
    let err = String::from_utf8_lossy(&twin.stderr);
    assert!(!twin.status.success() && err.contains("in use by another learner"), "{err}");
    assert_eq!(unsafe { libc::kill(pid, libc::SIGINT) }, 0);
    assert_eq!(unsafe { libc::kill(pid, libc::SIGCONT) }, 0);
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "SIGINT must end the run cleanly: {}", String::from_utf8_lossy(&out.stderr));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(said.contains("stopped at step"), "{said}");
    assert!(parts.join("curve.png").is_file(), "a stopped run has its curve so far (drawn at each checkpoint)");

    // A second start without --resume must refuse rather than overwrite the run.
    let refused = train(&parts, &steps);
    assert!(!refused.status.success());
    assert!(String::from_utf8_lossy(&refused.stderr).contains("--resume"));

    ok(Command::new(BIN).args(["train", "--resume"]).arg(&parts).output().unwrap());
    assert_eq!(returns(&parts), returns(&whole), "resumed run must match the uninterrupted one");
}

#[test]
fn bad_flags_and_configs_are_named_in_the_error() {
    let d = tempdir("bad");
    let out = Command::new(BIN).args(["train", "--env", "hoper-v3", "--out"]).arg(&d).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("hoper-v3") && err.contains("hopper-v3"), "{err}");
    let out = train(&d, &["--gamma", "1.5"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("gamma"), "{err}");
    std::fs::write(d.join("c.toml"), "learning_rate = 3e-4\n").unwrap();
    let out = train(&d, &["--config", d.join("c.toml").to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("learning_rate") && err.contains("c.toml"), "{err}");
    let out = Command::new(BIN).args(["train", "--resume", "--out"]).arg(d.join("nothing")).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("config.toml"));
    // A seed past what config.toml can hold is refused by name, not as "u64 value was too large".
    let out = train(&d.join("seed"), &["--seed", "18446744073709551615"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--seed"), "{err}");
    ok(train(&d.join("seed-max"), &["--seed", &i64::MAX.to_string(), "--steps", "50"]));
    // And so is any other count past it.
    let out = train(&d.join("steps"), &["--buffer-size", "18446744073709551615"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--buffer-size 18446744073709551615"), "{err}");
    // Expert mixing from a dataset with no transitions (one episode of zero steps) is refused
    // with the dataset's name, where it used to panic in the sampler.
    let empty = actor::dataset::Dataset {
        obs_dim: 3,
        act_dim: 1,
        episodes: vec![actor::dataset::Episode {
            observations: vec![0.0; 3],
            actions: vec![],
            rewards: vec![],
            terminations: vec![],
            truncations: vec![],
            seed: Some(0),
        }],
        env_id: Some("pendulum-v1".into()),
    };
    let space = |n: usize, b: f64| proto::BoxSpace::new(vec![-b; n], vec![b; n]).unwrap();
    let dir = d.join("empty-expert");
    empty.write_minari(&dir, "pendulum/empty-v0", &space(3, 8.0), &space(1, 2.0), "none").unwrap();
    // A NaN reward (a gym env's, say) is refused on writing, by field, and nothing is written.
    let nan = actor::dataset::Dataset {
        obs_dim: 3,
        act_dim: 1,
        episodes: vec![actor::dataset::Episode {
            observations: vec![0.0; 6],
            actions: vec![0.5],
            rewards: vec![f64::NAN],
            terminations: vec![false],
            truncations: vec![true],
            seed: Some(0),
        }],
        env_id: Some("pendulum-v1".into()),
    };
    let err = nan.write_minari(&d.join("nan-expert"), "pendulum/nan-v0", &space(3, 8.0), &space(1, 2.0), "none").unwrap_err();
    assert!(err.to_string().contains("episode_0/rewards"), "{err}");
    assert!(!d.join("nan-expert").exists(), "a refused dataset leaves no folder");
    let out = train(&d.join("mix"), &["--expert-dataset", dir.to_str().unwrap(), "--expert-mix", "0.5", "--steps", "400"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("holds no transitions") && err.contains("empty-expert"), "{err}");
}

/// Only the flags typed override the file: a flag left at its default does not undo the file.
#[test]
fn typed_flags_override_the_file_and_defaults_do_not() {
    let d = tempdir("override");
    std::fs::write(d.join("c.toml"), "preset = \"paper\"\nbatch_size = 64\ngamma = 0.98\nratio = \"211\"\n").unwrap();
    ok(train(&d.join("run"), &["--config", d.join("c.toml").to_str().unwrap(), "--gamma", "0.95", "--steps", "50"]));
    let saved: toml::Table = toml::from_str(&std::fs::read_to_string(d.join("run/config.toml")).unwrap()).unwrap();
    let get = |k: &str| saved.get(k).unwrap_or_else(|| panic!("config.toml has no {k}")).clone();
    // QUICK passes --batch-size 32 and --hidden 32,32: typed, so they win over the file.
    assert_eq!(get("batch_size").as_integer(), Some(32));
    assert_eq!(get("gamma").as_float(), Some(0.95));
    assert_eq!(get("ratio").as_str(), Some("211"), "the file's, under a flag left untyped");
    assert_eq!(get("q_lr").as_float(), Some(3e-4), "the file's preset, not the flags' defaults (cleanrl's 1e-3)");
    assert_eq!(get("critic_updates").as_integer(), Some(2));
}

/// A learner that trains from actors refuses the settings its actors and clusterer take, by
/// the process that takes them, and its config.toml records none of them.
#[test]
fn a_distributed_learner_refuses_the_other_processes_settings() {
    let d = tempdir("foreign");
    let listen = |extra: &[&str]| {
        Command::new(BIN)
            .args(["--listen", "tcp/127.0.0.1:0", "--env", "pendulum-v1", "--out"])
            .arg(d.join("run"))
            .args(extra)
            .output()
            .unwrap()
    };
    for (flag, value, process) in [
        ("--ratio", "112", "clusterer"),
        ("--valuation", "knn:16", "clusterer"),
        ("--exploration", "softmax", "actors"),
        ("--candidates", "8", "actors"),
        ("--eta", "advantage", "learner train"),
    ] {
        let out = listen(&[flag, value]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(flag) && err.contains(process), "{flag}: {err}");
    }
    std::fs::write(d.join("c.toml"), "steps = 100\nratio = \"211\"\n").unwrap();
    let out = listen(&["--config", d.join("c.toml").to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("ratio") && err.contains("c.toml") && err.contains("clusterer"), "{err}");
    assert!(!d.join("run/config.toml").exists(), "nothing written for a refused run");
    // The same settings train one process.
    ok(train(&d.join("local"), &["--steps", "50", "--ratio", "110", "--exploration", "softmax"]));
    let saved = std::fs::read_to_string(d.join("local/config.toml")).unwrap();
    assert!(saved.contains("ratio = \"110\""), "{saved}");
}

fn oracle_python() -> PathBuf {
    let py = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/venv/bin/python");
    assert!(py.is_file(), "{} is missing: run `scripts/setup-deps.sh --oracle`", py.display());
    py
}

#[test]
fn tensorboard_and_safetensors_files_load_in_the_python_tools() {
    let d = tempdir("py");
    ok(train(&d, &["--steps", "800"]));
    let script = r#"
import sys, glob, csv
import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from safetensors.numpy import load_file
run = sys.argv[1]
acc = EventAccumulator(run + "/tb"); acc.Reload()
tags = acc.Tags()["scalars"]
for t in ["eval/return_mean", "charts/episodic_return", "losses/q_loss", "losses/alpha"]:
    assert t in tags, (t, tags)
ev = [(e.step, e.value) for e in acc.Scalars("eval/return_mean")]
rows = list(csv.DictReader(open(run + "/eval.csv")))
assert [s for s, _ in ev] == [int(r["step"]) for r in rows], (ev, rows)
for (s, v), r in zip(ev, rows):
    assert abs(v - float(r["return_mean"])) <= 1e-3 * max(1, abs(v)), (v, r)
w = load_file(run + "/checkpoint/weights.safetensors")
assert w["policy.fc0.weight"].shape == (32, 3) and w["policy.fc0.weight"].dtype == np.float32
assert w["policy.mean.weight"].shape == (1, 32) and w["q2_target.fc2.weight"].shape == (1, 32)
assert all(np.isfinite(v).all() for v in w.values())
print("ok", len(ev), len(w))
"#;
    let out = Command::new(oracle_python()).args(["-c", script]).arg(&d).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).starts_with("ok 2 "));
}

const SELECTIVE: [&str; 10] =
    ["--ratio", "110", "--cluster-every", "200", "--cluster-size", "256", "--on-policy-degree", "128", "--candidates", "16"];

#[test]
fn every_exploration_mode_trains_and_logs_its_diagnostics() {
    for mode in ["softmax", "argmax-group", "argmax-q"] {
        let d = tempdir(&format!("mode-{mode}"));
        ok(train(&d, &[&["--steps", "800", "--exploration", mode][..], &SELECTIVE].concat()));
        let (header, rows) = learner::metrics::csv::read(&d.join("selection.csv")).unwrap();
        let last = rows.last().unwrap();
        let get =
            |name: &str| last[header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name}: {header:?}"))];
        assert_eq!(get("step"), 800.0);
        if mode == "argmax-q" {
            assert_eq!(get("model_version"), 0.0, "arg-max-Q needs no cluster model");
        } else {
            assert!((8.0..=64.0).contains(&get("n_clusters")), "{mode}: N_c {} outside the default [8, 64]", get("n_clusters"));
            assert_eq!(get("model_version"), 3.0, "{mode}: built at 300 (learning starts), rebuilt at 400 and 600");
            assert_eq!(get("fallbacks"), 0.0, "{mode}: a model existed from the first learning step");
        }
        if mode == "softmax" {
            assert!(get("group_entropy") > 0.0, "softmax choices have entropy");
        }
    }
}

/// The informed valuations: neighbour values with the action weighted and η = advantage. Their
/// candidates at a state must get different values on nearly every step, which the paper's
/// centroid values do not manage (`one_cluster_frac` 0.64–0.92 on hopper and halfcheetah).
#[test]
fn neighbour_values_tell_candidates_apart_and_log_it() {
    let d = tempdir("knn");
    let informed = ["--valuation", "knn:8", "--action-weight", "0.5", "--eta", "advantage"];
    ok(train(&d, &[&["--steps", "800", "--exploration", "softmax"][..], &SELECTIVE, &informed].concat()));
    let (header, rows) = learner::metrics::csv::read(&d.join("selection.csv")).unwrap();
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let last = rows.last().unwrap();
    assert!(last[col("one_cluster_frac")] < 0.1, "candidates told apart: {last:?}");
    assert!(last[col("value_spread")] > 0.0, "{last:?}");
    assert!(last[col("return_corr")].is_finite(), "the return correlation has a window by 800: {last:?}");
    assert!(last[col("margin_corr")].is_finite(), "{last:?}");
    let config = std::fs::read_to_string(d.join("config.toml")).unwrap();
    assert!(config.contains("valuation = \"knn:8\"") && config.contains("action_weight = 0.5"), "{config}");
    for (bad, named) in [
        (&["--valuation", "knn:0"][..], "knn:0"),
        (&["--action-weight", "1.5"][..], "action_weight"),
        (&["--eta", "expert"][..], "expert part"),
    ] {
        let out = train(&d.join("bad"), &[&["--exploration", "softmax"][..], &SELECTIVE, bad].concat());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(named), "{bad:?}: {err}");
    }
}

#[test]
fn selective_runs_resume_exactly_too() {
    let (whole, parts) = (tempdir("ss-whole"), tempdir("ss-parts"));
    let args = [&["--steps", "1200", "--exploration", "softmax", "--seed", "5"][..], &SELECTIVE].concat();
    ok(train(&whole, &args));
    // Stop at 700 (a cluster model exists, mid-episode), then continue to 1200.
    let mut first = args.clone();
    first[1] = "700";
    ok(train(&parts, &first));
    ok(Command::new(BIN).args(["train", "--resume", "--steps", "1200", "--out"]).arg(&parts).output().unwrap());
    // The stop at 700 added its own final evaluation; every other row must be identical.
    let resumed: Vec<String> = returns(&parts).into_iter().filter(|r| !r.starts_with("700,")).collect();
    assert_eq!(resumed, returns(&whole));
    // The diagnostics too: N_c, the expert share of the top 5, the model version and the return
    // correlation's window, row by row (the first row after the resume describes the restored
    // model, not an empty one).
    let (a, b) = (diagnostics(&whole, "700"), diagnostics(&parts, "700"));
    assert!(a.len() > 3, "{a:?}");
    assert_eq!(a, b);
}

/// selection.csv's step, N_c, expert share of the top 5, model version and the return and margin
/// correlations, row by row, less the row of the stop at `stop` that a stopped run adds.
fn diagnostics(dir: &Path, stop: &str) -> Vec<String> {
    let text = std::fs::read_to_string(dir.join("selection.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("selection.csv has a header").split(',').collect();
    let keep: Vec<usize> = ["step", "n_clusters", "expert_fraction_top5", "model_version", "return_corr", "margin_corr"]
        .iter()
        .map(|name| header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no {name} in {header:?}")))
        .collect();
    lines
        .filter(|l| !l.starts_with(&format!("{stop},")))
        .map(|l| {
            let c: Vec<&str> = l.split(',').collect();
            keep.iter().map(|&i| c[i]).collect::<Vec<_>>().join(",")
        })
        .collect()
}

/// A crash between the checkpoint's two renames leaves only `checkpoint.old`: the run is still a
/// run (a fresh start is refused rather than truncating its CSVs), it resumes from that copy to
/// the uninterrupted run's returns, and the copy goes only once a new checkpoint is in place.
#[test]
fn a_crash_mid_swap_leaves_a_run_that_resumes_from_the_old_checkpoint() {
    let (whole, parts) = (tempdir("swap-whole"), tempdir("swap-parts"));
    ok(train(&whole, &["--steps", "1000"]));
    ok(train(&parts, &["--steps", "700"]));
    std::fs::rename(parts.join("checkpoint"), parts.join("checkpoint.old")).unwrap();
    let fresh = train(&parts, &["--steps", "1000"]);
    assert!(!fresh.status.success(), "a fresh start over a run with only checkpoint.old");
    assert!(String::from_utf8_lossy(&fresh.stderr).contains("--resume"), "{}", String::from_utf8_lossy(&fresh.stderr));
    ok(Command::new(BIN).args(["train", "--resume", "--steps", "1000", "--out"]).arg(&parts).output().unwrap());
    let resumed: Vec<String> = returns(&parts).into_iter().filter(|r| !r.starts_with("700,")).collect();
    assert_eq!(resumed, returns(&whole));
    assert!(parts.join("checkpoint/state.json").is_file() && !parts.join("checkpoint.old").exists());
}

/// Trains `args` for 1000 steps, and again stopped at 700 and resumed to 1000: the two must
/// give the same evaluations. Returns the uninterrupted run's folder.
fn stopped_at_700_replays_1000(name: &str, args: &[&str]) -> PathBuf {
    let (whole, parts) = (tempdir(&format!("{name}-whole")), tempdir(&format!("{name}-parts")));
    ok(train(&whole, &[&["--steps", "1000"], args].concat()));
    ok(train(&parts, &[&["--steps", "700"], args].concat()));
    ok(Command::new(BIN).args(["train", "--resume", "--steps", "1000", "--out"]).arg(&parts).output().unwrap());
    let resumed: Vec<String> = returns(&parts).into_iter().filter(|r| !r.starts_with("700,")).collect();
    assert_eq!(resumed, returns(&whole));
    whole
}

/// The critic options (issue 32): an ensemble of 3 with layer norm at UTD 2 trains, names its
/// tensors in the checkpoint, and a stop and resume replays the uninterrupted run exactly (the
/// target pair's draws and layer norm's parameters and moments included).
#[test]
fn an_ensemble_with_layer_norm_at_utd_2_resumes_exactly() {
    let whole = stopped_at_700_replays_1000("ens", &["--critics", "3", "--critic-norm", "true", "--utd", "2", "--seed", "4"]);
    // Twice UTD 1's critic updates: 2 for each of the 700 steps after learning starts at 300.
    let state = std::fs::read_to_string(whole.join("checkpoint/state.json")).unwrap();
    assert!(state.contains("\"critic_updates\": 1400,"), "{state}");
    let config = std::fs::read_to_string(whole.join("config.toml")).unwrap();
    assert!(config.contains("critics = 3") && config.contains("critic_norm = true") && config.contains("utd = 2"), "{config}");
    let text = String::from_utf8_lossy(&std::fs::read(whole.join("checkpoint/weights.safetensors")).unwrap()).into_owned();
    for name in ["q3.fc0.weight", "q3.ln1.bias", "q3_target.ln0.weight"] {
        assert!(text.contains(name), "{name} missing from the weights");
    }
    for (bad, named) in [(&["--critics", "1"][..], "critics must be"), (&["--utd", "0"][..], "utd must be")] {
        let out = train(&whole.join("bad"), bad);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(named), "{bad:?}: {err}");
    }
    // A resume keeps the run's networks: another ensemble size or no layer norm would drop
    // tensors of the checkpoint without a word.
    for changed in [&["--critics", "2"][..], &["--critic-norm", "false"][..]] {
        let out =
            Command::new(BIN).args(["train", "--resume", "--steps", "1200", "--out"]).arg(&whole).args(changed).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains("other networks than the run's") && err.contains("critic"),
            "{changed:?}: {err}"
        );
    }
    assert_eq!(returns(&whole).last().map(|r| r.starts_with("1000,")), Some(true), "a refused resume trains nothing");
}

/// CrossQ's preset (narrowed critics, the warm-up ending after the resume): a stop and resume
/// replays the uninterrupted run exactly, so the running statistics and the warm-up's clock
/// are in the checkpoint; there are no target networks; layer norm with it is refused.
#[test]
fn crossq_resumes_exactly_without_targets() {
    let args = ["--preset", "crossq", "--critic-hidden", "32,32", "--renorm-warmup", "500", "--seed", "4"];
    let whole = stopped_at_700_replays_1000("crossq", &args);
    let state = std::fs::read_to_string(whole.join("checkpoint/state.json")).unwrap();
    assert!(state.contains("\"renorm_steps\": 700,"), "{state}");
    let config = std::fs::read_to_string(whole.join("config.toml")).unwrap();
    assert!(
        config.contains("crossq = true") && config.contains("adam_beta1 = 0.5") && config.contains("policy_every = 3"),
        "{config}"
    );
    let text = String::from_utf8_lossy(&std::fs::read(whole.join("checkpoint/weights.safetensors")).unwrap()).into_owned();
    for name in ["q2.bn0.running_mean", "q2.bn2.running_var", "q1.bn1.weight", "q1.fc2.bias"] {
        assert!(text.contains(name), "{name} missing from the weights");
    }
    assert!(!text.contains("_target"), "CrossQ has no target networks");
    let out = train(&whole.join("bad"), &["--crossq", "true", "--critic-norm", "true"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("crossq") && err.contains("critic_norm"), "{err}");
    let out =
        Command::new(BIN).arg("train").args(PICTURES).args(["--crossq", "true", "--out"]).arg(whole.join("px")).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("crossq is built for vector observations only"), "{err}");
}

/// Three envs in lockstep: every transition is an env step, their episodes all reach the log, a
/// stop and resume puts every env's episode in progress back, and a resume with another count is
/// refused by name.
#[test]
fn several_envs_train_in_lockstep_and_resume_exactly() {
    let (whole, parts, one) = (tempdir("envs-whole"), tempdir("envs-parts"), tempdir("envs-one"));
    let args = ["--steps", "1200", "--seed", "4", "--envs", "3"];
    ok(train(&whole, &args));
    ok(train(&one, &["--steps", "1200", "--seed", "4"]));
    assert_ne!(returns(&whole), returns(&one), "three envs make other data than one");
    // Pendulum episodes are 200 steps: 1200 env steps over 3 envs end 3 × 2 episodes.
    let episodes = std::fs::read_to_string(whole.join("episodes.csv")).unwrap().lines().count() - 1;
    assert_eq!(episodes, 6, "every env's episodes are logged");
    // Stopped at 450 (the envs mid-episode), then continued.
    let mut first = args;
    first[1] = "450";
    ok(train(&parts, &first));
    let refused =
        Command::new(BIN).args(["train", "--resume", "--envs", "2", "--steps", "1200", "--out"]).arg(&parts).output().unwrap();
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && err.contains("3 training envs") && err.contains("envs = 2"), "{err}");
    let odd = train(&tempdir("envs-odd"), &["--steps", "1000", "--envs", "3"]);
    let err = String::from_utf8_lossy(&odd.stderr);
    assert!(!odd.status.success() && err.contains("steps = 1000 is not a multiple of envs = 3"), "{err}");
    ok(Command::new(BIN).args(["train", "--resume", "--steps", "1200", "--out"]).arg(&parts).output().unwrap());
    let resumed: Vec<String> = returns(&parts).into_iter().filter(|r| !r.starts_with("450,")).collect();
    assert_eq!(resumed, returns(&whole));
}

/// An edited or foreign state.json must not index past the replay at the next insert.
#[test]
fn a_checkpoint_whose_replay_head_does_not_fit_is_refused_by_name() {
    let d = tempdir("head");
    ok(train(&d, &["--steps", "400"]));
    let path = d.join("checkpoint/state.json");
    // Edited as text: the RNG states are 128-bit integers, which serde_json's Value cannot hold.
    let text = std::fs::read_to_string(&path).unwrap();
    let at = text.find("\"replay_head\"").expect("state.json has replay_head") + "\"replay_head\"".len();
    let digits = text[at..].find(|c: char| c.is_ascii_digit()).unwrap() + at;
    let end = text[digits..].find(|c: char| !c.is_ascii_digit()).unwrap() + digits;
    std::fs::write(&path, format!("{}1000000000{}", &text[..digits], &text[end..])).unwrap();
    let out = Command::new(BIN).args(["train", "--resume", "--steps", "600", "--out"]).arg(&d).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("replay_head") && err.contains("state.json"), "{err}");
}

#[test]
fn a_ratio_with_experts_needs_a_dataset() {
    let d = tempdir("ratio");
    let out = train(&d, &["--exploration", "softmax", "--ratio", "112"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("112") && err.contains("--expert-dataset"), "{err}");
    let out = train(&d, &["--exploration", "softmax", "--ratio", "1x2"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("1x2"));
}

#[test]
fn recorded_datasets_load_in_minari_and_d4rl_files_load_here() {
    use actor::dataset::Dataset;
    let (run, data, check) = (tempdir("rec-run"), tempdir("rec-data").join("ds"), tempdir("rec-check"));
    ok(train(&run, &["--steps", "600"]));
    let out = ok(Command::new(BIN)
        .args(["record", "--episodes", "3", "--dataset-id", "pendulum/test-v0", "--run"])
        .arg(&run)
        .arg("--out")
        .arg(&data)
        .output()
        .unwrap());
    assert!(String::from_utf8_lossy(&out.stdout).contains("recorded 3 episodes (600 steps)"));
    let py = Command::new(oracle_python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/oracle/minari_check.py"))
        .arg(&data)
        .arg(&check)
        .output()
        .unwrap();
    assert!(py.status.success(), "minari could not read it: {}", String::from_utf8_lossy(&py.stderr));
    let seen: serde_json::Value = serde_json::from_slice(&py.stdout).unwrap();
    assert_eq!(seen["total_episodes"], 3);
    assert_eq!(seen["total_steps"], 600);
    assert_eq!(seen["obs_shape"], serde_json::json!([3]));

    let ours = Dataset::load(&data).unwrap();
    let theirs: Vec<f64> = serde_json::from_value(seen["returns"].clone()).unwrap();
    // Same rewards; the sums differ only in numpy's summation order.
    for (a, b) in ours.returns().iter().zip(&theirs) {
        assert!((a - b).abs() <= 1e-9 * b.abs().max(1.0), "minari reads the rewards we wrote: {a} vs {b}");
    }
    let first: Vec<f64> = serde_json::from_value(seen["first_obs"].clone()).unwrap();
    assert_eq!(ours.episodes[0].observations[..3], first[..]);
    assert_eq!(ours.env_id.as_deref(), Some("pendulum-v1"));
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(data.join("returns.json")).unwrap()).unwrap();
    assert_eq!(summary["episodes"], 3);
    // Recording again into it is refused before any episode runs, and the dataset is kept.
    let again = Command::new(BIN)
        .args(["record", "--episodes", "3", "--dataset-id", "pendulum/test-v0", "--run"])
        .arg(&run)
        .arg("--out")
        .arg(&data)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(!again.status.success() && err.contains("already exists"), "{err}");
    assert_eq!(Dataset::load(&data).unwrap().returns(), ours.returns());

    let d4rl = Dataset::load(&check.join("d4rl.hdf5")).unwrap();
    assert_eq!(d4rl.returns(), ours.returns(), "the D4RL copy splits into the same episodes");
    assert_eq!(d4rl.episodes[2].observations, ours.episodes[2].observations);

    let err = Dataset::load(&check.join("nan.hdf5")).unwrap_err().to_string();
    assert!(err.contains("nan.hdf5") && err.contains("observations") && err.contains("NaN"), "{err}");
    let err = Dataset::load(&check.join("badtimeouts.hdf5")).unwrap_err().to_string();
    assert!(err.contains("badtimeouts.hdf5") && err.contains("timeouts"), "{err}");
    let err = Dataset::load(&check.join("truncated.hdf5")).unwrap_err().to_string();
    assert!(err.contains("truncated.hdf5"), "{err}");
    let err = ours.check_dims(&data, 11, 3).unwrap_err().to_string();
    assert!(err.contains("observations") && err.contains("11"), "{err}");
    // The dataset guides selective sampling (ratio 112) and seeds the replay (SACfD).
    let ss = tempdir("rec-ss");
    let mut args = vec!["--steps", "800", "--exploration", "softmax", "--sacfd", "true", "--expert-dataset"];
    let data_s = data.to_str().unwrap().to_string();
    args.push(&data_s);
    args.extend(["--ratio", "112"]);
    args.extend(&SELECTIVE[2..]);
    ok(train(&ss, &args));
    let (header, rows) = learner::metrics::csv::read(&ss.join("selection.csv")).unwrap();
    let expert_top5 =
        rows.last().unwrap()[header.iter().position(|h| h == "expert_fraction_top5").expect("an expert_fraction_top5 column")];
    assert!((0.0..=1.0).contains(&expert_top5) && expert_top5 > 0.0, "expert fraction in the top-5 clusters: {expert_top5}");
    let mismatched = Command::new(BIN)
        .args(["train", "--env", "reacher-v2", "--sacfd", "true", "--expert-dataset", &data_s, "--out"])
        .arg(tempdir("rec-bad"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&mismatched.stderr);
    assert!(!mismatched.status.success() && err.contains("observations") && err.contains("11"), "{err}");

    // An existing dataset is never overwritten.
    let again = Command::new(BIN)
        .args(["record", "--episodes", "1", "--dataset-id", "x", "--run"])
        .arg(&run)
        .arg("--out")
        .arg(&data)
        .output()
        .unwrap();
    assert!(!again.status.success() && String::from_utf8_lossy(&again.stderr).contains("already exists"));
}

/// `record --run` builds the env with the run's own options: a lane-change run with traffic
/// (a longer observation) used to panic in the policy's matmul. `record --scripted` takes
/// `--env-config`, so the scripted driver's episodes can be recorded as pictures.
#[test]
fn record_uses_the_runs_env_options_and_records_pictures() {
    let d = tempdir("rec-options");
    let run = d.join("run");
    ok(Command::new(BIN)
        .args(["train", "--env", "lane-change-v0", "--env-config", "traffic=3", "--hidden", "16,16", "--batch-size", "16"])
        .args(["--learning-starts", "50", "--steps", "120", "--eval-every", "120", "--eval-episodes", "1", "--out"])
        .arg(&run)
        .output()
        .unwrap());
    let rec = |args: &[&str], out: &Path| {
        Command::new(BIN).args(["record", "--dataset-id", "x"]).args(args).arg("--out").arg(out).output().unwrap()
    };
    ok(rec(&["--episodes", "1", "--run", run.to_str().unwrap()], &d.join("traffic")));
    let want =
        actor::env::make_with("lane-change-v0", &actor::env::EnvConfig::from_options(&["traffic=3".parse().unwrap()]).unwrap())
            .unwrap()
            .spec()
            .observation
            .dim();
    assert_eq!(actor::dataset::Dataset::load(&d.join("traffic")).unwrap().obs_dim, want);
    // The scripted driver's episodes as 16×16 pictures, twice from the same seeds.
    let scripted = "--episodes 2 --scripted lane-change-v0 --env-config observation=image --env-config image_size=16";
    let scripted: Vec<&str> = scripted.split_whitespace().collect();
    let pictures = d.join("pictures");
    ok(rec(&scripted, &pictures));
    let data = actor::dataset::Dataset::load(&pictures).unwrap();
    assert_eq!(data.obs_dim, 16 * 16 * 3);
    assert!(
        data.returns().iter().all(|r| *r > 506.0),
        "the scripted driver reaches the goal (it steers from the env state, not the picture): {:?}",
        data.returns()
    );
    ok(rec(&scripted, &d.join("again")));
    assert_eq!(actor::dataset::Dataset::load(&d.join("again")).unwrap().episodes, data.episodes, "bit for bit");
    // The picture dataset is expert data for a picture run: SACfD, RLPD mixing, a clustering
    // buffer with an expert part and IBRL's proposals all train from it.
    for (label, mode) in [
        ("sacfd", &["--sacfd", "true"][..]),
        ("mix", &["--expert-mix", "0.5"][..]),
        ("ss", &["--exploration", "softmax", "--ratio", "112", "--cluster-size", "128", "--cluster-every", "100"][..]),
        // `ibrl-knn-boot` on pictures: proposals and the critic's bootstrap read the model in
        // the embedding of the encoder it was built with.
        (
            "ibrl",
            &[
                "--exploration",
                "argmax-q",
                "--candidates",
                "1",
                "--proposals",
                "1",
                "--bootstrap-proposals",
                "true",
                "--ratio",
                "001",
                "--cluster-size",
                "128",
                "--cluster-every",
                "100",
            ][..],
        ),
    ] {
        let small =
            "--env-config image_size=16 --hidden 16,16 --batch-size 16 --learning-starts 100 --steps 250 --eval-every 250";
        let out = Command::new(BIN)
            .args(["train", "--env", "lane-change-v0", "--env-config", "observation=image"])
            .args(small.split_whitespace())
            .args(["--eval-episodes", "1", "--expert-dataset", pictures.to_str().unwrap()])
            .args(mode)
            .arg("--out")
            .arg(d.join(label))
            .output()
            .unwrap();
        ok(out);
        assert!(d.join(label).join("eval.csv").is_file(), "{label}");
    }
}

#[test]
fn a_grid_runs_aggregates_and_resumes() {
    let d = tempdir("grid");
    let grid = format!(
        r#"
out = "{out}"
steps = 600
envs = ["pendulum-v1"]
seeds = [1, 2]
budgets = [300, 600]
thresholds = {{ "pendulum-v1" = -2000 }}
[configs.sac]
hidden = [32, 32]
batch_size = 32
learning_starts = 300
eval_every = 300
eval_episodes = 2
[configs.ss]
hidden = [32, 32]
batch_size = 32
learning_starts = 300
eval_every = 300
eval_episodes = 2
exploration = "softmax"
ratio = "110"
cluster_size = 256
cluster_every = 200
"#,
        out = d.join("out").display()
    );
    let file = d.join("grid.toml");
    std::fs::write(&file, grid).unwrap();
    let out = ok(Command::new(BIN).arg("grid").arg(&file).output().unwrap());
    let md = String::from_utf8_lossy(&out.stdout);
    assert!(md.contains("| sac | 2 |") && md.contains("| ss | 2 |"), "{md}");
    for f in ["summary.md", "summary.csv", "pendulum-v1.png"] {
        assert!(d.join("out").join(f).is_file(), "{f}");
    }
    assert!(d.join("out/ss/pendulum-v1/seed-2/selection.csv").is_file());
    // Seed-major: both configs' seed 1 start before any seed 2.
    let log = String::from_utf8_lossy(&out.stderr);
    let starts: Vec<&str> = log.lines().filter_map(|l| l.strip_prefix("grid: start ")).collect();
    let seeds: Vec<bool> = starts.iter().map(|dir| dir.ends_with("seed-1")).collect();
    assert_eq!(seeds, [true, true, false, false], "{log}");
    // Run again: nothing left to do, same table.
    let again = ok(Command::new(BIN).arg("grid").arg(&file).output().unwrap());
    assert!(String::from_utf8_lossy(&again.stderr).contains("4 runs, 0 to do"));
    assert_eq!(String::from_utf8_lossy(&again.stdout), md);
}

/// A config's own `seeds` replace the grid's for that config only (Fig. 7: 5 seeds for some
/// rows, 3 for the rest), still seed-major, each run once however often its seed is listed,
/// and `train` never sees the key.
#[test]
fn a_config_can_have_its_own_seeds() {
    let d = tempdir("grid-seeds");
    let run = "hidden = [16, 16]\nbatch_size = 16\nlearning_starts = 100\neval_every = 200\neval_episodes = 1\n";
    let grid = format!(
        "out = \"{}\"\nsteps = 200\nenvs = [\"pendulum-v1\"]\nseeds = [1, 1]\n[configs.few]\n{run}[configs.more]\n{run}seeds = [2, 1, 2]\n",
        d.join("out").display()
    );
    let file = d.join("grid.toml");
    std::fs::write(&file, grid).unwrap();
    let out = ok(Command::new(BIN).arg("grid").arg(&file).output().unwrap());
    let log = String::from_utf8_lossy(&out.stderr);
    let starts: Vec<&str> = log.lines().filter_map(|l| l.strip_prefix("grid: start ")).collect();
    let tail: Vec<String> = starts.iter().map(|p| p.split('/').rev().take(3).collect::<Vec<_>>().join(" ")).collect();
    assert_eq!(tail, ["seed-1 pendulum-v1 few", "seed-1 pendulum-v1 more", "seed-2 pendulum-v1 more"], "{log}");
    assert!(!d.join("out/few/pendulum-v1/seed-2").exists());
    let written = std::fs::read_to_string(d.join("out/more/pendulum-v1/seed-2/grid-config.toml")).unwrap();
    assert!(!written.contains("seeds") && written.contains("seed = 2"), "{written}");
    let md = String::from_utf8_lossy(&out.stdout);
    assert!(md.contains("| few | 1 |") && md.contains("| more | 2 |"), "{md}");
}

/// A budget in time: the run ends evaluated (once, with `eval_every = 0`) when its wall clock
/// passes `wall_limit`, short of its steps, and the grid counts it done rather than rerun it.
#[test]
fn a_wall_limit_ends_a_run_evaluated_and_a_grid_counts_it_done() {
    let d = tempdir("grid-wall");
    let grid = format!(
        "out = \"{}\"\nsteps = 100000000\nenvs = [\"pendulum-v1\"]\nseeds = [1]\n[configs.sac]\n\
         wall_limit = 2\nhidden = [32, 32]\nbatch_size = 32\nlearning_starts = 300\neval_every = 0\neval_episodes = 2\n",
        d.join("out").display()
    );
    let file = d.join("grid.toml");
    std::fs::write(&file, grid).unwrap();
    ok(Command::new(BIN).arg("grid").arg(&file).output().unwrap());
    let run = d.join("out/sac/pendulum-v1/seed-1");
    let eval = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    let rows: Vec<Vec<f64>> = eval.lines().skip(1).map(|l| l.split(',').map(|c| c.parse().unwrap()).collect()).collect();
    assert_eq!(rows.len(), 1, "{eval}");
    assert!(rows[0][0] > 300.0 && rows[0][0] < 1e8 && rows[0][1] >= 2.0, "{eval}");
    assert!(String::from_utf8_lossy(&std::fs::read(run.join("log.txt")).unwrap()).contains("out of time"));
    let again = ok(Command::new(BIN).arg("grid").arg(&file).output().unwrap());
    assert!(String::from_utf8_lossy(&again.stderr).contains("1 runs, 0 to do"));
    // Resumed by hand past its limit, it stops at once without a second evaluation.
    ok(Command::new(BIN).args(["train", "--resume", "--out"]).arg(&run).output().unwrap());
    assert_eq!(std::fs::read_to_string(run.join("eval.csv")).unwrap(), eval);
    // More time in the grid file: the grid resumes the run under the new limit (the run's own
    // config.toml still says 2) and counts it done once that has passed.
    let longer = std::fs::read_to_string(&file).unwrap().replace("wall_limit = 2", "wall_limit = 4");
    std::fs::write(&file, longer).unwrap();
    let more = ok(Command::new(BIN).arg("grid").arg(&file).output().unwrap());
    assert!(String::from_utf8_lossy(&more.stderr).contains("1 runs, 1 to do"));
    let eval = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    let last: Vec<f64> = eval.lines().last().unwrap().split(',').map(|c| c.parse().unwrap()).collect();
    assert!(eval.lines().count() == 3 && last[1] >= 4.0 && last[0] > rows[0][0], "{eval}");
}

#[test]
fn a_grid_refuses_a_bad_configuration_before_it_starts_any_run() {
    let d = tempdir("grid-bad");
    let out = d.join("out");
    let head = format!("out = \"{}\"\nsteps = 600\nenvs = [\"pendulum-v1\"]\nseeds = [1]\n[configs.a-fine]\n", out.display());
    for (config, names) in [
        ("[configs.z-typo]\nexploration = \"softmax\"\ntemprature = 0.5\n", "temprature"),
        ("[configs.z-data]\nsacfd = true\nexpert_dataset = \"no/such/{env}-expert\"\n", "no/such/pendulum-v1-expert"),
        // The networks would refuse it when the run starts, hours into a grid.
        ("[configs.z-px]\ncrossq = true\nenv_config = { observation = \"image\" }\n", "crossq is built for vector observations"),
        ("[configs.z-seeds]\nseeds = [-1]\n", "configs.z-seeds.seeds"),
        ("[configs.z-none]\nseeds = []\n", "configs.z-none.seeds"),
        ("[configs.z-steps]\nsteps = 50\n", "[configs.z-steps] sets steps"),
        // TOML's own error for a value of the wrong kind names the key.
        ("[configs.z-neg]\nbatch_size = -1\n", "batch_size"),
    ] {
        let file = d.join("grid.toml");
        std::fs::write(&file, format!("{head}{config}")).unwrap();
        let run = Command::new(BIN).arg("grid").arg(&file).output().unwrap();
        let err = String::from_utf8_lossy(&run.stderr);
        assert!(!run.status.success(), "{err}");
        assert!(err.contains(names) && err.contains("z-"), "the error names the field and the run: {err}");
        assert!(!out.join("a-fine").exists(), "no run started before the check: {err}");
    }
}

#[test]
fn a_stopped_grid_stops_its_runs_with_a_checkpoint_and_resumes_them() {
    let d = tempdir("grid-stop");
    let grid = format!(
        "out = \"{}\"\nsteps = 30000\nenvs = [\"pendulum-v1\"]\nseeds = [1]\n[configs.sac]\nhidden = [32, 32]\nbatch_size = 32\nlearning_starts = 300\neval_every = 0\neval_episodes = 1\nlog_every = 250\n",
        d.join("out").display()
    );
    let file = d.join("grid.toml");
    std::fs::write(&file, grid).unwrap();
    let run = d.join("out/sac/pendulum-v1/seed-1");
    let mut grid = Command::new(BIN).arg("grid").arg(&file).stderr(std::process::Stdio::piped()).spawn().unwrap();
    // Wait until the run is training, then stop the grid as `kill` would. 30k steps and a
    // quick poll: with 6000 the run once finished before the signal came (the suite, 2026-12-15).
    let t0 = Instant::now();
    while !std::fs::read_to_string(run.join("train.csv")).is_ok_and(|t| t.lines().count() > 2) {
        assert!(t0.elapsed() < Duration::from_secs(60), "the run never started");
        std::thread::sleep(Duration::from_millis(5));
    }
    unsafe {
        libc::kill(grid.id() as libc::pid_t, libc::SIGTERM);
    }
    let status = grid.wait().unwrap();
    let mut err = String::new();
    std::io::Read::read_to_string(&mut grid.stderr.take().unwrap(), &mut err).unwrap();
    assert!(!status.success() && err.contains("stopped by a signal"), "{err}");
    let log = std::fs::read_to_string(run.join("log.txt")).unwrap();
    assert!(log.contains("checkpoint written"), "the grid waits for its run to checkpoint: {log}");
    assert!(run.join("checkpoint/state.json").is_file());
    // The same command resumes the run and finishes it.
    let again = ok(Command::new(BIN).arg("grid").arg(&file).output().unwrap());
    assert!(String::from_utf8_lossy(&again.stderr).contains("1 runs, 1 to do"));
    let eval = std::fs::read_to_string(run.join("eval.csv")).unwrap();
    assert!(eval.lines().last().unwrap().starts_with("30000,"), "{eval}");
    assert!(
        std::fs::read_to_string(run.join("log.txt")).unwrap().contains("resuming from the checkpoint"),
        "it resumed rather than restarted"
    );
}

#[test]
fn expert_mix_puts_expert_rows_into_every_minibatch_and_is_checked() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../datasets/reacher-v2-expert");
    let run = |out: &Path, extra: &[&str]| {
        Command::new(BIN)
            .args(["train", "--env", "reacher-v2", "--hidden", "32,32", "--batch-size", "32", "--learning-starts", "300"])
            .args(["--eval-every", "0", "--eval-episodes", "2", "--log-every", "100", "--steps", "600", "--seed", "3"])
            .arg("--expert-dataset")
            .arg(&data)
            .arg("--out")
            .arg(out)
            .args(extra)
            .output()
            .unwrap()
    };
    let q = |dir: &Path| {
        std::fs::read_to_string(dir.join("train.csv"))
            .unwrap()
            .lines()
            .map(|l| l.split(',').nth(3).unwrap_or("").to_string())
            .collect::<Vec<_>>()
    };
    let d = tempdir("expert-mix");
    ok(run(&d.join("plain"), &[]));
    ok(run(&d.join("mixed"), &["--expert-mix", "0.5"]));
    ok(run(&d.join("mixed-again"), &["--expert-mix", "0.5"]));
    assert_ne!(q(&d.join("plain")), q(&d.join("mixed")), "half the minibatch from the experts must change the critic");
    assert_eq!(q(&d.join("mixed")), q(&d.join("mixed-again")), "mixing is seeded like the rest of the run");
    let config = std::fs::read_to_string(d.join("mixed/config.toml")).unwrap();
    assert!(config.contains("expert_mix = 0.5"), "{config}");
    let bad = run(&d.join("bad"), &["--expert-mix", "1.5"]);
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("expert_mix must be in [0, 1)"));
    let none = Command::new(BIN)
        .arg("train")
        .args(QUICK)
        .args(["--steps", "400", "--expert-mix", "0.5", "--out"])
        .arg(d.join("none"))
        .output()
        .unwrap();
    assert!(!none.status.success() && String::from_utf8_lossy(&none.stderr).contains("expert_mix needs --expert-dataset"));
}

/// The lane-change camera at 16×16 through a small encoder: quick, but every picture path runs.
const PICTURES: [&str; 26] = [
    "--env",
    "lane-change-v0",
    "--env-config",
    "observation=image",
    "--env-config",
    "image_size=16",
    "--hidden",
    "32,32",
    "--batch-size",
    "16",
    "--learning-starts",
    "200",
    "--eval-every",
    "200",
    "--eval-episodes",
    "1",
    "--log-every",
    "100",
    "--encoder-filters",
    "8",
    "--encoder-features",
    "16",
    "--seed",
    "3",
    "--shift",
    "4",
];

fn train_pictures(out: &Path, extra: &[&str]) -> Output {
    Command::new(BIN).arg("train").args(PICTURES).args(extra).arg("--out").arg(out).output().unwrap()
}

/// `frame_stack=2`: the encoder reads two pictures (6 channels), the replay stores them, and a
/// run stopped mid-episode resumes with the stack it had.
#[test]
fn stacked_pictures_train_and_resume_exactly() {
    let (whole, parts) = (tempdir("stack-whole"), tempdir("stack-parts"));
    let run = |out: &Path, steps: &str| train_pictures(out, &["--steps", steps, "--env-config", "frame_stack=2"]);
    ok(run(&whole, "500"));
    ok(run(&parts, "300"));
    ok(Command::new(BIN).args(["train", "--resume", "--steps", "500", "--out"]).arg(&parts).output().unwrap());
    let resumed: Vec<String> = returns(&parts).into_iter().filter(|r| !r.starts_with("300,")).collect();
    assert_eq!(resumed, returns(&whole));
    let w = proto::nets::io::load(&whole.join("checkpoint/weights.safetensors")).unwrap();
    assert_eq!(w["encoder.conv0.weight"].shape, vec![8, 6, 3, 3]);
    // Each 16×16×3 frame once: the stack of 2 and obs/next_obs share theirs, so 500
    // transitions hold at most about one frame each (one more per episode; identical pictures,
    // the car standing still, are one frame), not four.
    let (_, bytes) = proto::nets::io::load_mixed(&whole.join("checkpoint/replay.safetensors")).unwrap();
    let frames = &bytes["frames"].shape;
    assert_eq!(frames[1], 16 * 16 * 3);
    assert!(frames[0] > 0 && frames[0] < 600, "{} frames for 500 transitions", frames[0]);
    assert_eq!(bytes["obs_ids"].shape, vec![500, 2 * 4]);
}

/// Picture observations end to end: the lane-change camera through the image encoder, the
/// replay holding each frame once as bytes, and a stopped run resuming to the same returns.
#[test]
fn picture_runs_train_the_encoder_checkpoint_it_and_resume_exactly() {
    let (whole, parts) = (tempdir("pixels-whole"), tempdir("pixels-parts"));
    let run = |out: &Path, steps: &str| train_pictures(out, &["--steps", steps]);
    ok(run(&whole, "500"));
    ok(run(&parts, "300"));
    ok(Command::new(BIN).args(["train", "--resume", "--steps", "500", "--out"]).arg(&parts).output().unwrap());
    let resumed: Vec<String> = returns(&parts).into_iter().filter(|r| !r.starts_with("300,")).collect();
    assert_eq!(resumed, returns(&whole));
    assert_eq!(returns(&whole).len(), 1 + 3, "header and evaluations at 200, 400, 500");
    // The checkpoint holds the encoder, its target and its optimiser; the replay, bytes.
    let ck = whole.join("checkpoint");
    let w = proto::nets::io::load(&ck.join("weights.safetensors")).unwrap();
    let conv = &w["encoder.conv0.weight"];
    assert_eq!(conv.shape, vec![8, 3, 3, 3]);
    assert!(w.contains_key("encoder_target.fc.weight"));
    let opt = proto::nets::io::load(&ck.join("optimizer.safetensors")).unwrap();
    assert!(opt.contains_key("encoder_opt.m.encoder.conv0.weight"));
    let (f32s, bytes) = proto::nets::io::load_mixed(&ck.join("replay.safetensors")).unwrap();
    assert!(!f32s.contains_key("obs"));
    let frames = &bytes["frames"].shape;
    assert!(frames[1] == 16 * 16 * 3 && frames[0] > 0 && frames[0] < 600, "frames {frames:?} for 500 transitions");
    // Training moved the encoder away from its initialisation in the early checkpoint.
    let early = tempdir("pixels-early");
    ok(run(&early, "200"));
    let w0 = proto::nets::io::load(&early.join("checkpoint/weights.safetensors")).unwrap();
    assert_ne!(w0["encoder.conv0.weight"], *conv);
}

/// Selective sampling on pictures: the cluster model is built on the encoder's embedding of the
/// state joined with the action, candidates are classified through the encoder it was built
/// with (kept in the checkpoint), and a stopped run resumes to the same returns and choices.
#[test]
fn picture_runs_select_by_the_encoders_embedding_and_resume_exactly() {
    let (whole, parts) = (tempdir("pixels-ss-whole"), tempdir("pixels-ss-parts"));
    let selective = ["--exploration", "softmax", "--ratio", "110", "--cluster-every", "100", "--cluster-size", "256"];
    let run = |out: &Path, steps: &str| {
        train_pictures(out, &[&selective[..], &["--on-policy-degree", "128", "--steps", steps]].concat())
    };
    ok(run(&whole, "600"));
    ok(run(&parts, "350"));
    assert!(parts.join("checkpoint/cluster_encoder.safetensors").is_file());
    ok(Command::new(BIN).args(["train", "--resume", "--steps", "600", "--out"]).arg(&parts).output().unwrap());
    let resumed: Vec<String> = returns(&parts).into_iter().filter(|r| !r.starts_with("350,")).collect();
    assert_eq!(resumed, returns(&whole));
    let (a, b) = (diagnostics(&whole, "350"), diagnostics(&parts, "350"));
    assert!(a.len() > 3, "{a:?}");
    assert_eq!(a, b, "the resumed picture run chose otherwise");
    // Models of the embedding (16 features + 2 actions), used without falling back.
    let (header, rows) = learner::metrics::csv::read(&whole.join("selection.csv")).unwrap();
    let col = |name: &str| header.iter().position(|h| h == name).unwrap_or_else(|| panic!("no column {name}: {header:?}"));
    let last = rows.last().unwrap();
    assert!(last[col("model_version")] >= 3.0, "model_version {}", last[col("model_version")]);
    assert!(rows.iter().all(|r| r[col("fallbacks")] == 0.0), "fallbacks: {rows:?}");
    assert!(rows.iter().any(|r| r[col("one_cluster_frac")] < 1.0), "every choice fell in one cluster: {rows:?}");
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(whole.join("checkpoint/state.json")).unwrap()).unwrap();
    assert_eq!(state["cluster_model"]["obs_dim"].as_u64(), Some(16));
}
