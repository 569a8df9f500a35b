//! `gym:<ID>` through the bundled Python server: Hopper-v4 gives the native hopper-v3's
//! transitions from the same state and actions, highway-env's racetrack-v0 runs headless with
//! a 2-d continuous action, and a server that dies is an error that says so and recovers.

use std::path::{Path, PathBuf};

use actor::env::gym::{GymEnv, GymOptions};
use actor::env::{self, Env, EnvConfig, EnvOption};
use rand::{Rng, SeedableRng};

/// The oracle venv (scripts/setup-deps.sh --oracle) holds gymnasium, MuJoCo and highway-env;
/// its absence is a failure, never a skip.
fn python() -> String {
    let py = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/venv/bin/python");
    assert!(py.is_file(), "{} is missing: run `scripts/setup-deps.sh --oracle` (or scripts/test.sh)", py.display());
    format!("python={}", PathBuf::from(py).display())
}

fn config(pairs: &[&str]) -> EnvConfig {
    let opts: Vec<EnvOption> = pairs.iter().map(|p| p.parse().unwrap()).collect();
    EnvConfig::from_options(&opts).unwrap()
}

#[test]
fn gym_hopper_v4_steps_exactly_as_the_native_hopper() {
    let mut native = env::make("hopper-v3").unwrap();
    let mut bridged = env::make_with("gym:Hopper-v4", &config(&[&python()])).unwrap();
    assert_eq!(bridged.spec().observation.dim(), 11);
    assert_eq!(bridged.spec().action, native.spec().action);
    assert_eq!(bridged.spec().max_episode_steps, 1000);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
    let (mut steps, mut ends) = (0, 0);
    for episode in 0..3 {
        let start = native.reset(Some(episode)).unwrap().to_vec();
        let state = native.state();
        // Both resets clear MuJoCo's solver warm start, which set_state alone leaves as it was.
        bridged.reset(Some(episode)).unwrap();
        assert_eq!(bridged.set_state(&state).unwrap(), start.as_slice(), "the same state, the same observation");
        loop {
            // In and out of bounds, as the parity oracle does.
            let a: Vec<f64> = (0..3).map(|_| rng.random_range(-1.2..1.2)).collect();
            let n = native.step(&a).unwrap();
            let n = (n.obs.to_vec(), n.reward, n.terminated, n.truncated);
            let b = bridged.step(&a).unwrap();
            let b = (b.obs.to_vec(), b.reward, b.terminated, b.truncated);
            assert_eq!(n, b, "episode {episode}, step {steps}");
            assert_eq!(native.state(), bridged.state());
            steps += 1;
            if n.2 || n.3 {
                ends += 1;
                break;
            }
        }
    }
    assert_eq!(ends, 3);
    assert!(steps > 30, "{steps}");
}

#[test]
fn highway_env_racetrack_runs_headless_with_steering_and_acceleration() {
    let action = r#"config={"action": {"type": "ContinuousAction", "longitudinal": true, "lateral": true}, "duration": 5}"#;
    let mut env = env::make_with("gym:racetrack-v0", &config(&[&python(), "modules=highway_env", action])).unwrap();
    assert_eq!(env.spec().action.dim(), 2);
    assert_eq!(env.spec().observation.dim(), 2 * 12 * 12);
    let first = env.reset(Some(0)).unwrap().to_vec();
    let mut n = 0;
    loop {
        let s = env.step(&[0.0, 0.3]).unwrap();
        assert!(s.reward.is_finite());
        n += 1;
        if s.terminated || s.truncated {
            break;
        }
        assert!(n < 200, "the 5 s duration ends the episode");
    }
    assert_eq!(env.reset(Some(0)).unwrap(), first.as_slice(), "a seeded reset repeats");
}

#[test]
fn bad_ids_and_a_dead_server_are_named() {
    let err = env::make_with("gym:NoSuchEnv-v0", &config(&[&python()])).err().unwrap().to_string();
    assert!(err.contains("gym:NoSuchEnv-v0") && err.contains("NoSuchEnv"), "{err}");
    let err = env::make_with("gym:Hopper-v4", &config(&["python=/no/such/python"])).err().unwrap().to_string();
    assert!(err.contains("/no/such/python") && err.contains("python=PATH"), "{err}");
    // Discrete actions cannot be bridged.
    let err = env::make_with("gym:CartPole-v1", &config(&[&python()])).err().unwrap().to_string();
    assert!(err.contains("only Box actions"), "{err}");

    let mut env = GymEnv::new(GymOptions::parse("gym:Pendulum-v1", &config(&[&python()])).unwrap()).unwrap();
    env.reset(Some(1)).unwrap();
    env.step(&[0.5]).unwrap();
    // Kill the server under the env: the step fails, says so, and a reset brings a new one.
    let pid = env.server_pid().unwrap().to_string();
    assert!(std::process::Command::new("kill").arg("-9").arg(&pid).status().unwrap().success());
    let e = env.step(&[0.5]).err().expect("the server is dead");
    assert!(e.is_transient() && e.to_string().contains("died"), "{e}");
    env.reset(Some(1)).unwrap();
    env.step(&[0.5]).unwrap();
}
