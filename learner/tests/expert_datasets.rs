//! The committed expert datasets are what `datasets/README.md` says they are: every folder loads,
//! matches its environment, carries the returns written beside it, and its `policy/` records the
//! same first episode again with `learner record` (so the data came from this project's commands).

use std::path::{Path, PathBuf};
use std::process::Command;

use actor::dataset::Dataset;

const BIN: &str = env!("CARGO_BIN_EXE_learner");

fn datasets_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../datasets")
}

fn read_json(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// How the README table writes a mean and std: whole numbers for MuJoCo locomotion returns,
/// two decimals for small ones (reacher), with a typographic minus.
fn as_in_readme(mean: f64, std: f64) -> String {
    let s = if mean.abs() >= 100.0 { format!("{mean:.0} ± {std:.0}") } else { format!("{mean:.2} ± {std:.2}") };
    s.replace('-', "−")
}

fn check(dir: &Path, readme: &str) {
    let name = dir.display().to_string();
    let summary = read_json(&dir.join("returns.json"));
    let env_name = summary["env"].as_str().unwrap_or_else(|| panic!("{name}/returns.json: no env"));
    let data = Dataset::load(dir).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(data.env_id.as_deref(), Some(env_name), "{name}: env_id");
    let env = actor::env::make(env_name).unwrap();
    data.check_dims(dir, env.spec().observation.dim(), env.spec().action.dim()).unwrap_or_else(|e| panic!("{e}"));

    let meta = read_json(&dir.join("data/metadata.json"));
    assert_eq!(meta["total_episodes"].as_u64(), Some(data.episodes.len() as u64), "{name}: metadata episodes");
    assert_eq!(meta["total_steps"].as_u64(), Some(data.total_steps() as u64), "{name}: metadata steps");
    assert_eq!(summary["episodes"].as_u64(), Some(data.episodes.len() as u64), "{name}: returns.json episodes");
    assert_eq!(summary["steps"].as_u64(), Some(data.total_steps() as u64), "{name}: returns.json steps");
    let written: Vec<f64> = serde_json::from_value(summary["returns"].clone()).unwrap();
    assert_eq!(written, data.returns(), "{name}: returns.json holds the sums of the rewards in the file");
    let mean = summary["return_mean"].as_f64().unwrap();
    let std = summary["return_std"].as_f64().unwrap();
    let row = readme
        .lines()
        .find(|l| l.starts_with(&format!("| {env_name} |")))
        .unwrap_or_else(|| panic!("datasets/README.md has no row for {env_name}"));
    assert!(
        row.contains(&as_in_readme(mean, std)),
        "datasets/README.md row for {env_name} must say {}: {row}",
        as_in_readme(mean, std)
    );

    // Record the first episode again from the committed policy and the same reset seed.
    let first = &data.episodes[0];
    let seed = first.seed.unwrap_or_else(|| panic!("{name}: episode_0 has no seed attribute"));
    let out = std::env::temp_dir().join(format!("learner-rerecord-{env_name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    // A scripted expert's dataset has no policy/: the script itself is re-run.
    let mut record = Command::new(BIN);
    record.args(["record", "--episodes", "1", "--dataset-id", "check/rerecord-v0", "--seed", &seed.to_string()]);
    if summary["source_run"].as_str() == Some("scripted") {
        record.args(["--scripted", env_name]);
    } else {
        record.arg("--run").arg(dir.join("policy"));
    }
    let run = record.arg("--out").arg(&out).output().unwrap();
    assert!(run.status.success(), "{name}: record failed: {}", String::from_utf8_lossy(&run.stderr));
    let again = Dataset::load(&out).unwrap_or_else(|e| panic!("{e}"));
    let _ = std::fs::remove_dir_all(&out);
    let replayed = &again.episodes[0];
    assert_eq!(replayed.len(), first.len(), "{name}: episode 0 length");
    assert_eq!(replayed.actions, first.actions, "{name}: the policy in policy/ chooses the recorded actions");
    assert_eq!(replayed.rewards, first.rewards, "{name}: rewards");
    assert_eq!(replayed.observations, first.observations, "{name}: observations");
}

#[test]
fn committed_expert_datasets_are_what_the_readme_says() {
    let readme = std::fs::read_to_string(datasets_dir().join("README.md")).unwrap();
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(datasets_dir())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("returns.json").is_file())
        .collect();
    dirs.sort();
    // The five MuJoCo experts and the scripted driver.
    assert!(dirs.len() >= 6, "expected the committed datasets under {}, found {dirs:?}", datasets_dir().display());
    for dir in &dirs {
        check(dir, &readme);
    }
}
