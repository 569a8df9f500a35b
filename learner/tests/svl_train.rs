//! `learner train` and `actor replay` on `lgsvl-shalun-v0`, served by the stand-in simulator
//! of actor/tests: the options travel by `--env-config`, the evaluation borrows the training
//! connection (the simulator takes one client), and a resumed run reconnects.

#[path = "../../actor/tests/svl_standin/mod.rs"]
mod svl_standin;

use std::process::Command;

const LEARNER: &str = env!("CARGO_BIN_EXE_learner");

#[test]
fn training_on_the_simulator_runs_evaluates_and_resumes() {
    let sim = svl_standin::StandIn::start();
    let out = std::env::temp_dir().join(format!("learner-svl-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let url = format!("url={}", sim.url());
    let quick = [
        "--hidden",
        "16,16",
        "--batch-size",
        "16",
        "--learning-starts",
        "100",
        "--eval-every",
        "150",
        "--eval-episodes",
        "1",
        "--log-every",
        "50",
        "--checkpoint-every",
        "100",
    ];
    let run = |steps: &str, resume: bool| {
        let mut c = Command::new(LEARNER);
        c.arg("train");
        if resume {
            c.arg("--resume").arg(&out).args(["--steps", steps]);
        } else {
            c.args([
                "--env",
                "lgsvl-shalun-v0",
                "--env-config",
                &url,
                "--env-config",
                "max_steps=40",
                "--env-config",
                "goal=30,3.5",
            ])
            .args(quick)
            .arg("--out")
            .arg(&out)
            .args(["--steps", steps]);
        }
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    run("300", false);
    let config = std::fs::read_to_string(out.join("config.toml")).unwrap();
    assert!(config.contains("[env_config]") && config.contains("max_steps = \"40\""), "{config}");
    let eval = std::fs::read_to_string(out.join("eval.csv")).unwrap();
    assert_eq!(eval.lines().count(), 3, "evaluations at 150 and 300: {eval}");
    // Evaluations cut the training episode in progress (they borrow its connection), so a
    // few steps go to episodes that are never logged.
    let episodes = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    let lengths: Vec<u32> = episodes.lines().skip(1).map(|l| l.rsplit(',').next().unwrap().parse().unwrap()).collect();
    assert!(lengths.len() >= 5 && lengths.iter().all(|&n| (1..=40).contains(&n)), "{episodes}");
    run("450", true);
    let eval = std::fs::read_to_string(out.join("eval.csv")).unwrap();
    assert!(eval.lines().last().unwrap().starts_with("450,"), "{eval}");

    // Selective sampling drives on it too: the clusters are rebuilt from its transitions.
    let ss = out.join("ss");
    let o = Command::new(LEARNER)
        .args(["train", "--env", "lgsvl-shalun-v0", "--env-config", &url, "--env-config", "max_steps=40"])
        .args(quick)
        .args(["--steps", "300", "--exploration", "softmax", "--ratio", "110", "--cluster-every", "100", "--cluster-size", "128"])
        .args(["--on-policy-degree", "64", "--out"])
        .arg(&ss)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let selection = std::fs::read_to_string(ss.join("selection.csv")).unwrap();
    assert!(selection.lines().count() >= 3, "{selection}");

    // A bad option is named before anything connects.
    let o = Command::new(LEARNER)
        .args(["train", "--env", "lgsvl-shalun-v0", "--env-config", "time_step=-1", "--out"])
        .arg(out.join("bad"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("time_step") && err.contains("lgsvl-shalun-v0"), "{err}");
    let _ = std::fs::remove_dir_all(&out);
}
