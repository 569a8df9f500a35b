//! The committed expert datasets are what `datasets/README.md` says they are: every folder loads,
//! matches its environment, carries the returns written beside it, its first episode replays
//! exactly from its seed and actions, and its `policy/` chose those actions (so the data came from
//! this project's commands).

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

/// `f32::max` would drop a NaN action and report 0; this one keeps it, so the check fails.
fn nan_max(m: f32, e: f32) -> f32 {
    if m.is_nan() || e.is_nan() { f32::NAN } else { m.max(e) }
}

fn check(dir: &Path, readme: &str) {
    let name = dir.display().to_string();
    let summary = read_json(&dir.join("returns.json"));
    let env_name = summary["env"].as_str().unwrap_or_else(|| panic!("{name}/returns.json: no env"));
    // The env's options (pictures, frame stacks) when the recording had any.
    let options: actor::env::EnvConfig = summary.get("env_config").map_or_else(Default::default, |v| {
        serde_json::from_value(v.clone()).unwrap_or_else(|e| panic!("{name}/returns.json: env_config: {e}"))
    });
    let data = Dataset::load(dir).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(data.env_id.as_deref(), Some(env_name), "{name}: env_id");
    let env = actor::env::make_with(env_name, &options).unwrap();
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
    // A row names its folder in the command that made it (an env can have several datasets).
    let folder = dir.file_name().and_then(|f| f.to_str()).unwrap_or_default();
    let row = readme
        .lines()
        .find(|l| l.starts_with(&format!("| {env_name}")) && l.contains(&format!("--out datasets/{folder} ")))
        .unwrap_or_else(|| panic!("datasets/README.md has no row for {env_name} made with `--out datasets/{folder}`"));
    assert!(
        row.contains(&as_in_readme(mean, std)),
        "datasets/README.md row for {folder} must say {}: {row}",
        as_in_readme(mean, std)
    );

    let first = &data.episodes[0];
    let seed = first.seed.unwrap_or_else(|| panic!("{name}: episode_0 has no seed attribute"));
    let (d, a) = (data.obs_dim, data.act_dim);

    // The env, from the episode's reset seed and its recorded actions, gives back its
    // observations, rewards and ends bit for bit (no network involved: this must be exact).
    let mut env = actor::env::make_with(env_name, &options).unwrap();
    assert_eq!(env.reset(Some(seed)).unwrap(), &first.observations[..d], "{name}: reset observation of episode 0");
    for t in 0..first.len() {
        let action: Vec<f64> = first.actions[t * a..(t + 1) * a].iter().map(|&v| v as f64).collect();
        let step = env.step(&action).unwrap();
        assert_eq!(step.obs, &first.observations[(t + 1) * d..(t + 2) * d], "{name}: observation after step {t}");
        assert_eq!(step.reward, first.rewards[t], "{name}: reward of step {t}");
        assert_eq!((step.terminated, step.truncated), (first.terminations[t], first.truncations[t]), "{name}: end of step {t}");
    }

    // The actions came from the committed policy (or the scripted expert): `learner record`
    // from the same seed rolls it out again.
    let out = std::env::temp_dir().join(format!("learner-rerecord-{env_name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let scripted = summary["source_run"].as_str() == Some("scripted");
    let mut record = Command::new(BIN);
    record.args(["record", "--episodes", "1", "--dataset-id", "check/rerecord-v0", "--seed", &seed.to_string()]);
    if scripted {
        record.args(["--scripted", env_name]);
        for (k, v) in options.iter() {
            record.arg("--env-config").arg(format!("{k}={v}"));
        }
    } else {
        record.arg("--run").arg(dir.join("policy"));
    }
    let run = record.arg("--out").arg(&out).output().unwrap();
    assert!(run.status.success(), "{name}: record failed: {}", String::from_utf8_lossy(&run.stderr));
    let again = Dataset::load(&out).unwrap_or_else(|e| panic!("{e}"));
    let _ = std::fs::remove_dir_all(&out);
    let replayed = &again.episodes[0];
    if scripted {
        // No network: the script's episode is the same to the bit.
        assert_eq!(replayed.actions, first.actions, "{name}: the scripted expert chooses the recorded actions");
        assert_eq!(replayed.observations, first.observations, "{name}: observations");
        return;
    }
    // A network's action depends on the CPU's matmul kernel (AVX2 and AVX-512 sum in other
    // orders, ~1e-7 apart), and MuJoCo amplifies that over an episode. So the policy is checked
    // on every recorded observation, to a tolerance no other policy meets, and the re-recorded
    // rollout only over its first steps, before the difference can grow.
    let spec: proto::nets::NetSpec =
        serde_json::from_str(&std::fs::read_to_string(dir.join("policy/net_spec.json")).unwrap()).unwrap();
    let weights =
        proto::nets::io::load(&dir.join("policy/weights.safetensors")).unwrap_or_else(|e| panic!("{name}: policy weights: {e}"));
    let policy = proto::nets::TanhGaussian::from_weights(&spec, &weights, true).unwrap();
    let obs: Vec<f32> = first.observations[..first.len() * d].iter().map(|&v| v as f32).collect();
    let chosen = policy.mode(&obs, first.len());
    let worst = chosen.iter().zip(&first.actions).map(|(x, y)| (x - y).abs()).fold(0.0f32, nan_max);
    assert!(worst <= 1e-4, "{name}: the policy in policy/ is up to {worst} away from the recorded actions");
    let k = 10.min(first.len()) * a;
    let early = replayed.actions[..k].iter().zip(&first.actions[..k]).map(|(x, y)| (x - y).abs()).fold(0.0f32, nan_max);
    assert!(early <= 1e-4, "{name}: `learner record` chose actions up to {early} away over the first 10 steps");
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
    // The five MuJoCo experts and the scripted driver, from the vector and from pictures.
    assert!(dirs.len() >= 8, "expected the committed datasets under {}, found {dirs:?}", datasets_dir().display());
    for dir in &dirs {
        check(dir, &readme);
    }
}
