//! `lgsvl-shalun-v0` against a stand-in for the SVL Simulator (no real one can be had: LG
//! stopped it in 2022). Every ending of Table 3, a lost and a refused connection, bad replies,
//! and camera frames through a shared folder.

mod svl_standin;

use actor::collect::Collector;
use actor::env::svl::{SvlEnv, SvlOptions};
use actor::env::{Env, EnvConfig, EnvOption, PhysicsState, table3::Ending};
use svl_standin::{NPC_Z, StandIn};

fn config(pairs: &[String]) -> EnvConfig {
    let opts: Vec<EnvOption> = pairs.iter().map(|p| p.parse().unwrap()).collect();
    EnvConfig::from_options(&opts).unwrap()
}

/// The env on `sim`, with `extra` over the tests' defaults.
fn env(sim: &StandIn, extra: &[&str]) -> SvlEnv {
    let base = config(&[format!("url={}", sim.url()), "goal=40,3.5".into(), "timeout=5".into(), "reconnect=2".into()]);
    let extra = config(&extra.iter().map(|s| s.to_string()).collect::<Vec<_>>());
    SvlEnv::new(SvlOptions::parse(&base.merged(&extra)).unwrap())
}

/// Steps `action` until the episode ends; the last step's reward, ending and whether it was a
/// truncation, and the number of steps.
fn drive(env: &mut SvlEnv, action: [f64; 2], limit: usize) -> (f64, f64, bool, usize) {
    for n in 1..=limit {
        let s = env.step(&action).unwrap();
        if s.terminated || s.truncated {
            return (s.reward, s.info[3].1, s.truncated, n);
        }
    }
    panic!("no end within {limit} steps");
}

fn ending(e: Ending) -> f64 {
    Ending::info_value(Some(e))
}

#[test]
fn an_episode_can_end_in_each_way_table_3_names() {
    let sim = StandIn::start();
    let mut e = env(&sim, &[]);
    let obs = e.reset(Some(1)).unwrap().to_vec();
    assert_eq!(obs.len(), 7);
    assert!(obs[0].abs() < 0.2 / 3.5 + 1e-9 && obs[3] == 0.0, "starts near the right lane's centre, at rest: {obs:?}");
    let log = sim.commands();
    let at = |c: &str| log.iter().position(|x| x == c).unwrap_or_else(|| panic!("{c} never sent: {log:?}"));
    assert!(at("simulator/load_scene") < at("simulator/add_agent") && at("simulator/add_agent") < at("agent/on_collision"));

    // A plain step: −1.4 × distance to the lane centre + 2.4 × metres travelled.
    let s = e.step(&[0.0, 1.0]).unwrap();
    let (lane, travelled) = (s.info[0].1, s.info[1].1);
    assert!(travelled > 0.0 && !s.terminated && !s.truncated);
    assert!((s.reward - (-1.4 * lane + 2.4 * travelled)).abs() < 1e-12, "{}", s.reward);

    // Straight on at full throttle into the stopped car: a collision event pauses the run.
    let (r, end, _, _) = drive(&mut e, [0.0, 1.0], 200);
    assert_eq!((r, end), (-30.0, ending(Ending::Collision)));
    let log = sim.commands();
    assert!(log.iter().any(|c| c == "simulator/continue"), "the paused run was continued");
    assert!(e.state().qpos[2] > NPC_Z - 5.0);

    // A left turn across the double yellow line: the nearest lane then heads the other way.
    e.reset(None).unwrap();
    let (r, end, _, _) = drive(&mut e, [-0.3, 0.6], 200);
    assert_eq!((r, end), (-30.0, ending(Ending::OppositeLane)));
    assert!(e.state().qpos[0] < -5.25, "{:?}", e.state());

    // Placed 4 m short of the goal (40 m ahead in the left lane) and rolling on: the goal.
    e.reset(None).unwrap();
    let near = PhysicsState { qpos: vec![-3.5, 0.0, 36.0, 0.0, 0.0, 0.0, 0.0, 4.0], qvel: vec![0.0, 0.0, 3.0, 0.0, 0.0, 0.0] };
    e.set_state(&near).unwrap();
    let s = e.step(&[0.0, 0.0]).unwrap();
    let d = s.info[2].1;
    assert!(d < 4.0 && (s.reward - 400.0 / (d + 1.0)).abs() < 1e-9, "closing in pays 400/(d+1): {} at {d}", s.reward);
    let (r, end, _, _) = drive(&mut e, [0.0, 0.0], 20);
    assert_eq!(end, ending(Ending::Goal));
    assert!(r >= 400.0 / 3.0, "{r}");

    // Standing still: the time limit truncates.
    let mut e = {
        drop(e);
        env(&sim, &["max_steps=12"])
    };
    e.reset(Some(2)).unwrap();
    let (_, end, truncated, n) = drive(&mut e, [0.0, -1.0], 50);
    assert_eq!((end, truncated, n), (0.0, true, 12));
}

#[test]
fn a_lost_simulator_is_named_and_the_run_goes_on_once_it_answers_again() {
    let sim = StandIn::start();
    let mut c = Collector::new(Box::new(env(&sim, &[])), 3).unwrap();
    c.step(&[0.0, 0.5]).unwrap();
    sim.knobs.lock().unwrap().drop_at = Some(sim.requests() + 2);
    let err = c.step(&[0.0, 0.5]).unwrap_err();
    assert!(err.is_transient(), "{err}");
    assert!(err.to_string().contains(&sim.url()) && err.to_string().contains("went away"), "{err}");
    sim.knobs.lock().unwrap().drop_at = None;
    c.restart().unwrap();
    let (t, _) = c.step(&[0.0, 0.5]).unwrap();
    assert_eq!(t.obs.len(), 7);
    // The loops use step_or_restart: the loss is one lost episode, and the next step drives on.
    sim.knobs.lock().unwrap().drop_at = Some(sim.requests() + 2);
    let lost = c.step_or_restart(&[0.0, 0.5]);
    assert!(matches!(lost, Ok(None)), "{:?}", lost.map(|o| o.is_some()));
    assert!(c.step_or_restart(&[0.0, 0.5]).unwrap().is_some());

    // Nobody listening at all: the reset retries with backoff, then names the address.
    let mut gone = env(&sim, &["url=ws://127.0.0.1:9/", "reconnect=1", "timeout=1"]);
    let err = gone.reset(Some(0)).unwrap_err().to_string();
    assert!(err.contains("ws://127.0.0.1:9/") && err.contains("cannot connect"), "{err}");
}

#[test]
fn a_second_client_is_refused_and_told_why() {
    let sim = StandIn::start();
    let mut first = env(&sim, &[]);
    first.reset(Some(0)).unwrap();
    let mut second = env(&sim, &["reconnect=0"]);
    let err = second.reset(Some(0)).unwrap_err().to_string();
    assert!(err.contains("serves one client") && err.contains(&sim.url()), "{err}");
    first.step(&[0.0, 0.1]).unwrap();
}

#[test]
fn bad_replies_and_refusals_name_the_command() {
    let sim = StandIn::start();
    sim.knobs.lock().unwrap().garbage_for = Some("agent/state/get".into());
    let err = env(&sim, &[]).reset(Some(0)).unwrap_err();
    let text = err.to_string();
    assert!(!err.is_transient() && text.contains("'agent/state/get'") && text.contains("not json"), "{text}");

    let sim = StandIn::start();
    sim.knobs.lock().unwrap().empty_for = Some("map/spawn/get".into());
    let text = env(&sim, &[]).reset(Some(0)).unwrap_err().to_string();
    assert!(text.contains("'map/spawn/get'") && text.contains("neither 'result' nor 'error'"), "{text}");

    let sim = StandIn::start();
    let mut client = actor::env::svl::Client::connect(&sim.url(), std::time::Duration::from_secs(5)).unwrap();
    let text = client.request("simulator/fly", serde_json::json!({})).unwrap_err().to_string();
    assert!(text.contains("refused 'simulator/fly'") && text.contains("Ignoring unknown command"), "{text}");
    // A spawn index the map does not have.
    drop(client);
    let text = env(&sim, &["spawn=3"]).reset(Some(0)).unwrap_err().to_string();
    assert!(text.contains("1 spawn points") && text.contains("spawn=3"), "{text}");
}

#[test]
fn camera_frames_arrive_through_the_shared_folder() {
    let sim = StandIn::start();
    let dir = std::env::temp_dir().join(format!("svl-frames-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let folder = format!("camera_folder={}", dir.display());
    let mut e = env(&sim, &["observation=camera", &folder, "image_size=16"]);
    assert_eq!(e.spec().observation.dim(), 16 * 16 * 3);
    let first = e.reset(Some(0)).unwrap().to_vec();
    assert_eq!(first.len(), 768);
    assert!(first.iter().all(|&v| (0.0..=255.0).contains(&v)));
    for _ in 0..20 {
        e.step(&[-0.2, 1.0]).unwrap();
    }
    let later = e.step(&[0.0, 0.0]).unwrap().obs.to_vec();
    assert_ne!(first, later, "the picture follows the car");
    drop(e);

    let wrong = format!("camera_folder={}", dir.join("elsewhere").display());
    let text = env(&sim, &["observation=camera", &wrong, &format!("sim_camera_folder={}", dir.display())])
        .reset(Some(0))
        .map(drop)
        .unwrap_err()
        .to_string();
    assert!(text.contains("camera_folder must be the folder"), "{text}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn actor_replay_takes_the_env_config() {
    let sim = StandIn::start();
    let dir = std::env::temp_dir().join(format!("svl-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("init.json"), r#"{"qpos": [0, 0, 5, 0, 0, 0, 0, 35], "qvel": [0, 0, 2, 0, 0, 0]}"#).unwrap();
    std::fs::write(dir.join("actions.jsonl"), "[0, 1]\n[0, 1]\n[0.5, -1]\n").unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_actor"))
        .args(["replay", "--env", "lgsvl-shalun-v0", "--env-config", &format!("url={}", sim.url())])
        .arg("--init")
        .arg(dir.join("init.json"))
        .arg("--actions")
        .arg(dir.join("actions.jsonl"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let steps: Vec<serde_json::Value> =
        String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(steps.len(), 3);
    // 2 m/s for 0.1 s, speeding up: about 0.2 m and 2.4 per metre minus the lane term.
    let r = steps[0]["reward"].as_f64().unwrap();
    assert!(r > 0.4 && r < 0.6, "{r}");
    let _ = std::fs::remove_dir_all(&dir);
}
