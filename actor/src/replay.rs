//! `actor replay`: reproduce an episode from a start state and a list of actions.

use std::io::{BufRead, Write};
use std::path::Path;

use anyhow::{Context, bail};
use serde::Serialize;

use crate::env::{Env, PhysicsState};

#[derive(Serialize)]
struct StepRecord<'a> {
    obs: &'a [f64],
    reward: f64,
    terminated: bool,
    truncated: bool,
}

/// Reads a `{"qpos": [...], "qvel": [...]}` file; errors name the file and the field at fault.
pub fn read_state(path: &Path) -> anyhow::Result<PhysicsState> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let de = &mut serde_json::Deserializer::from_str(&text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let field = e.path().to_string();
        anyhow::anyhow!("{}: field '{}': {}", path.display(), field, e.into_inner())
    })
}

/// Steps `env` from `state` through every action in `actions` (one JSON array a line),
/// writing one JSON object per step. Stops at the last action; never resets.
pub fn replay(mut env: Box<dyn Env>, state: &PhysicsState, actions: &Path, out: &mut impl Write) -> anyhow::Result<u64> {
    env.set_state(state).with_context(|| "invalid start state")?;
    let file = std::fs::File::open(actions).with_context(|| format!("cannot open {}", actions.display()))?;
    let mut steps = 0;
    for (i, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line.with_context(|| format!("{}: cannot read line {}", actions.display(), i + 1))?;
        if line.trim().is_empty() {
            continue;
        }
        let action: Vec<f64> = serde_json::from_str(&line)
            .with_context(|| format!("{} line {}: expected a JSON array of numbers", actions.display(), i + 1))?;
        let step = env.step(&action).with_context(|| format!("{} line {}", actions.display(), i + 1))?;
        let record = StepRecord { obs: step.obs, reward: step.reward, terminated: step.terminated, truncated: step.truncated };
        serde_json::to_writer(&mut *out, &record)?;
        out.write_all(b"\n")?;
        steps += 1;
    }
    if steps == 0 {
        bail!("{}: no actions to replay", actions.display());
    }
    out.flush()?;
    Ok(steps)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    fn tempdir() -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("replay-test-{}-{}", std::process::id(), rand::random::<u32>()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn malformed_state_names_the_field() {
        let d = tempdir();
        let p = write(&d, "s.json", r#"{"qpos": [0.1, "x"], "qvel": [0.0]}"#);
        let err = format!("{:#}", read_state(&p).unwrap_err());
        assert!(err.contains("qpos[1]"), "{err}");
        let p = write(&d, "s2.json", r#"{"qpos": [0.1]}"#);
        let err = format!("{:#}", read_state(&p).unwrap_err());
        assert!(err.contains("qvel"), "{err}");
        let p = write(&d, "s3.json", r#"{"qpos": [0.1], "qvel": [0.0], "qacc": []}"#);
        let err = format!("{:#}", read_state(&p).unwrap_err());
        assert!(err.contains("qacc"), "{err}");
    }

    #[test]
    fn bad_action_line_is_reported_with_its_number() {
        let d = tempdir();
        let state = PhysicsState { qpos: vec![0.5], qvel: vec![0.0] };
        let actions = write(&d, "a.jsonl", "[0.1]\n[0.2]\n[0.1, 0.2]\n");
        let mut out = Vec::new();
        let err = format!("{:#}", replay(crate::env::make("pendulum-v1").unwrap(), &state, &actions, &mut out).unwrap_err());
        assert!(err.contains("line 3") && err.contains("2 values, expected 1"), "{err}");
        // The two good steps were written before the error.
        assert_eq!(String::from_utf8(out).unwrap().lines().count(), 2);
        let actions = write(&d, "b.jsonl", "[NaN]\n");
        assert!(replay(crate::env::make("pendulum-v1").unwrap(), &state, &actions, &mut Vec::new()).is_err());
    }

    /// hopper-v3, and lane-change-v0 with its traffic (options travel with the env).
    #[test]
    fn replay_matches_direct_stepping() {
        let d = tempdir();
        let traffic = crate::env::EnvConfig::from_options(&["traffic=2".parse().unwrap()]).unwrap();
        let cases: [(&str, &crate::env::EnvConfig, Vec<Vec<f64>>); 2] = [
            (
                "hopper-v3",
                &crate::env::EnvConfig::default(),
                vec![vec![0.5, -0.5, 0.2], vec![1.5, -2.0, 0.0], vec![0.0, 0.0, 0.0]],
            ),
            ("lane-change-v0", &traffic, vec![vec![-0.3, 1.0], vec![0.1, -0.5], vec![2.0, 0.0]]),
        ];
        for (name, config, actions) in cases {
            let mut env = crate::env::make_with(name, config).unwrap();
            env.reset(Some(11)).unwrap();
            let state = env.state();
            let text: String = actions.iter().map(|a| format!("{}\n", serde_json::to_string(a).unwrap())).collect();
            let path = write(&d, "a.jsonl", &text);
            let mut out = Vec::new();
            assert_eq!(replay(crate::env::make_with(name, config).unwrap(), &state, &path, &mut out).unwrap(), 3);
            let lines: Vec<serde_json::Value> =
                String::from_utf8(out).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
            for (a, line) in actions.iter().zip(&lines) {
                let step = env.step(a).unwrap();
                let obs: Vec<f64> = serde_json::from_value(line["obs"].clone()).unwrap();
                assert_eq!(obs, step.obs, "{name}: full f64 precision must survive the JSON");
                assert_eq!(line["reward"].as_f64().unwrap(), step.reward, "{name}");
            }
        }
    }
}
