//! Parity with the real gymnasium 1.4 on MuJoCo 3.17.0: the oracle (tests/oracle/gym_cases.py)
//! records episodes from random resets with random actions, in and out of bounds; `actor replay`
//! re-runs each from the same start state, and every observation, reward and flag must agree.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde::Deserialize;

/// Relative error, or absolute below 1: the bound.
const TOLERANCE: f64 = 1e-6;

#[derive(Deserialize)]
struct Record {
    obs: Vec<f64>,
    reward: f64,
    terminated: bool,
    truncated: bool,
}

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("actor/ has a parent").to_path_buf()
}

/// The oracle venv is part of the test set-up; its absence is a failure, never a skip.
fn oracle_python() -> PathBuf {
    let py = repo_root().join(".deps/venv/bin/python");
    assert!(py.is_file(), "{} is missing: run `scripts/setup-deps.sh --oracle` (or scripts/test.sh)", py.display());
    py
}

fn read_records(path: &Path) -> Vec<Record> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines().map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{}: {e}: {l}", path.display()))).collect()
}

fn err(got: f64, want: f64) -> f64 {
    (got - want).abs() / want.abs().max(1.0)
}

fn parity(env: &str) {
    let dir = std::env::temp_dir().join(format!("parity-{env}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let status = Command::new(oracle_python())
        // Python's MuJoCo writes MUJOCO_LOG.TXT into its working directory: keep it out of the tree.
        .current_dir(&dir)
        .arg(repo_root().join("tests/oracle/gym_cases.py"))
        .args(["--env", env, "--min-steps", "1000", "--min-episodes", "3", "--out"])
        .arg(&dir)
        .status()
        .expect("run the oracle");
    assert!(status.success(), "oracle failed for {env}");

    let mut cases: Vec<PathBuf> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).filter(|p| p.is_dir()).collect();
    cases.sort();
    let (mut steps, mut worst_obs, mut worst_reward, mut ends) = (0, 0.0f64, 0.0f64, 0);
    for case in &cases {
        let out = Command::new(env!("CARGO_BIN_EXE_actor"))
            .args(["replay", "--env", env, "--init"])
            .arg(case.join("state.json"))
            .arg("--actions")
            .arg(case.join("actions.jsonl"))
            .output()
            .expect("run actor replay");
        assert!(out.status.success(), "actor replay failed: {}", String::from_utf8_lossy(&out.stderr));
        let got: Vec<Record> = String::from_utf8(out.stdout)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).expect("replay prints JSON"))
            .collect();
        let want = read_records(&case.join("expected.jsonl"));
        assert_eq!(got.len(), want.len(), "{}: step count", case.display());
        for (t, (g, w)) in got.iter().zip(&want).enumerate() {
            let at = format!("{} step {t}", case.display());
            assert_eq!(g.obs.len(), w.obs.len(), "{at}: obs length");
            for (i, (a, b)) in g.obs.iter().zip(&w.obs).enumerate() {
                let e = err(*a, *b);
                assert!(e <= TOLERANCE, "{at}: obs[{i}] = {a}, gymnasium {b}");
                worst_obs = worst_obs.max(e);
            }
            let e = err(g.reward, w.reward);
            assert!(e <= TOLERANCE, "{at}: reward {} vs gymnasium {}", g.reward, w.reward);
            worst_reward = worst_reward.max(e);
            assert_eq!((g.terminated, g.truncated), (w.terminated, w.truncated), "{at}: flags");
        }
        steps += got.len();
        ends += usize::from(want.last().is_some_and(|r| r.terminated || r.truncated));
    }
    assert!(steps >= 1000 && cases.len() >= 3, "{env}: only {steps} steps in {} episodes", cases.len());
    assert_eq!(ends, cases.len(), "every recorded episode must end (terminated or truncated)");
    println!("parity {env}: {steps} steps, {} episodes, max rel err obs {worst_obs:.3e}, reward {worst_reward:.3e}", cases.len());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn hopper() {
    parity("hopper-v3");
}

#[test]
fn halfcheetah() {
    parity("halfcheetah-v3");
}

#[test]
fn walker2d() {
    parity("walker2d-v3");
}

#[test]
fn ant() {
    parity("ant-v3");
}

#[test]
fn reacher() {
    parity("reacher-v2");
}

#[test]
fn pendulum() {
    parity("pendulum-v1");
}
