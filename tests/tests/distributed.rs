//! The distributed system as its users run it: a learner listening on loopback, a clusterer and
//! actors connecting to it, each a real process, killed and cut off the hard way.
//!
//! The tests take turns (one lock): on a 2-core machine, parallel clusters would only measure
//! each other.

use std::path::Path;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use system_tests::{Proc, bin, csv_table, eval_rows, free_port, metric, scrape, scratch, strings, wait_until};

#[path = "../../actor/tests/svl_standin/mod.rs"]
mod svl_standin;

static TURN: Mutex<()> = Mutex::new(());

fn turn() -> std::sync::MutexGuard<'static, ()> {
    TURN.lock().unwrap_or_else(|p| p.into_inner())
}

struct Net {
    endpoint: String,
    learner_metrics: String,
}

impl Net {
    fn new() -> Self {
        Net { endpoint: format!("tcp/127.0.0.1:{}", free_port()), learner_metrics: format!("127.0.0.1:{}", free_port()) }
    }
}

/// Small networks and an early start keep the fault tests about the plumbing, not the maths.
fn learner(dir: &Path, net: &Net, out: &Path, extra: &[&str]) -> Proc {
    let mut args = strings(&[
        "--listen",
        &net.endpoint,
        "--env",
        "pendulum-v1",
        "--out",
        &out.display().to_string(),
        "--metrics",
        &net.learner_metrics,
    ]);
    args.extend(strings(extra));
    Proc::start(dir, "learner", &bin("learner"), &args)
}

fn actor(dir: &Path, name: &str, net: &Net, id: u32, extra: &[&str]) -> Proc {
    let mut args = strings(&["--env", "pendulum-v1", "--connect", &net.endpoint, "--id", &id.to_string()]);
    args.extend(strings(extra));
    Proc::start(dir, name, &bin("actor"), &args)
}

fn clusterer(dir: &Path, name: &str, net: &Net, extra: &[&str]) -> Proc {
    let mut args = strings(&["--connect", &net.endpoint, "--ratio", "110"]);
    args.extend(strings(extra));
    Proc::start(dir, name, &bin("clusterer"), &args)
}

fn learner_metric(net: &Net, name: &str) -> f64 {
    metric(&scrape(&net.learner_metrics), name)
}

fn fail(msg: &str, procs: &[&Proc]) -> ! {
    let tails: Vec<String> = procs.iter().map(|p| p.tail()).collect();
    panic!("{msg}\n{}", tails.join("\n"));
}

const FAST: &[&str] = &["--hidden", "64,64", "--learning-starts", "500", "--eval-every", "0", "--eval-episodes", "2"];

#[test]
fn learner_clusterer_and_two_actors_learn_pendulum() {
    let _t = turn();
    let dir = scratch("e2e");
    let net = Net::new();
    let out = dir.join("run");
    let mut l = learner(
        &dir,
        &net,
        &out,
        &["--steps", "10000", "--learning-starts", "1000", "--eval-every", "2500", "--eval-episodes", "10"],
    );
    let c = clusterer(&dir, "clusterer", &net, &["--cluster-every", "1000"]);
    let a1 = actor(&dir, "actor1", &net, 1, &["--exploration", "softmax"]);
    // Two envs in lockstep in one actor process.
    let a2 = actor(&dir, "actor2", &net, 2, &["--exploration", "softmax", "--envs", "2"]);
    let status = l.wait_exit(Duration::from_secs(600));
    if !status.is_some_and(|s| s.success()) {
        fail(&format!("the learner did not finish cleanly: {status:?}"), &[&l, &c, &a1, &a2]);
    }
    let rows = eval_rows(&out);
    let last = rows.last().copied();
    if !last.is_some_and(|(step, r)| step == 10000 && r >= -250.0) {
        fail(&format!("final evaluation {last:?} is not ≥ −250 at step 10000 (all rows {rows:?})"), &[&l, &c, &a1, &a2]);
    }
    for a in [&a1, &a2] {
        if a.log_count("selective sampling with the clusterer's model") == 0 {
            fail(&format!("{} never used a cluster model", a.name), &[a, &c]);
        }
    }
    // The actors' accounts of their choices make the run's selection.csv, as in one process:
    // a row every log interval once they select, naming the clusterer's models.
    let rows = csv_table(&out.join("selection.csv"));
    let num = |r: &std::collections::HashMap<String, String>, k: &str| r.get(k).and_then(|v| v.parse::<f64>().ok());
    let last = rows.last().cloned().unwrap_or_default();
    let sane = rows.len() >= 5
        && num(&last, "step") == Some(10000.0)
        && num(&last, "model_version").is_some_and(|v| v >= 5.0)
        && num(&last, "n_clusters").is_some_and(|v| v >= 1.0)
        && num(&last, "rebuild_s").is_some_and(|v| v > 0.0)
        && num(&last, "select_us").is_some_and(|v| v > 0.0)
        && num(&last, "one_cluster_frac").is_some_and(|v| (0.0..=1.0).contains(&v))
        && num(&last, "return_corr").is_some_and(|v| (-1.0..=1.0).contains(&v));
    if !sane {
        fail(&format!("selection.csv does not account for the actors' choices: {} rows, last {last:?}", rows.len()), &[&l]);
    }
    // The learner records what it used: the actors' and clusterer's settings are theirs.
    let saved = std::fs::read_to_string(out.join("config.toml")).expect("the learner's config.toml");
    for key in ["exploration", "ratio", "cluster_every", "candidates", "eta"] {
        assert!(!saved.lines().any(|l| l.starts_with(&format!("{key} ="))), "config.toml records {key}:\n{saved}");
    }
}

#[test]
fn an_actor_killed_mid_run_does_not_stop_training_and_a_new_one_acts_on_current_weights() {
    let _t = turn();
    let dir = scratch("kill-actor");
    let net = Net::new();
    let l = learner(&dir, &net, &dir.join("run"), &[&["--steps", "100000000"], FAST].concat());
    let mut a1 = actor(&dir, "actor1", &net, 1, &[]);
    let a2 = actor(&dir, "actor2", &net, 2, &[]);
    if !wait_until(Duration::from_secs(60), || learner_metric(&net, "ss_learner_weights_published_total") >= 3.0) {
        fail("the learner never published weights", &[&l, &a1, &a2]);
    }
    a1.kill9();
    let before = learner_metric(&net, "ss_learner_updates_total");
    if !wait_until(Duration::from_secs(20), || learner_metric(&net, "ss_learner_updates_total") > before + 500.0) {
        fail("the learner stopped training after an actor was killed", &[&l, &a2]);
    }
    let stats = dir.join("actor3.json");
    let mut a3 = actor(&dir, "actor3", &net, 3, &["--max-steps", "200", "--stats-out", &stats.display().to_string()]);
    if a3.wait_exit(Duration::from_secs(60)).is_none() {
        fail("the new actor did not finish its 200 steps", &[&l, &a3]);
    }
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&stats).unwrap_or_default()).unwrap_or_default();
    // A liveness bound, not a speed target (a loaded CI core must not fail it): the broadcast's
    // latency is measured by scripts/bench-distributed.sh.
    let first = s["first_weights_after_s"].as_f64();
    if !first.is_some_and(|t| t < 10.0) {
        fail(&format!("the new actor's first weights came after {first:?} s (want < 10 s): {s}"), &[&l, &a3]);
    }
    assert!(s["policy_version"].as_u64().unwrap_or(0) >= 3, "the new actor acted with an old policy: {s}");
}

#[test]
fn a_killed_learner_resumes_from_its_checkpoint_and_the_actors_come_back_on_their_own() {
    let _t = turn();
    let dir = scratch("kill-learner");
    let net = Net::new();
    let out = dir.join("run");
    let run_args = [&["--steps", "6000", "--checkpoint-every", "1000"], FAST].concat();
    let mut l = learner(&dir, &net, &out, &run_args);
    let a1 = actor(&dir, "actor1", &net, 1, &["--ack-timeout", "0.5"]);
    let a2 = actor(&dir, "actor2", &net, 2, &["--ack-timeout", "0.5"]);
    let state = out.join("checkpoint/state.json");
    let saved_step = || -> u64 {
        let text = std::fs::read_to_string(&state).unwrap_or_default();
        serde_json::from_str::<serde_json::Value>(&text).ok().and_then(|v| v["step"].as_u64()).unwrap_or(0)
    };
    if !wait_until(Duration::from_secs(120), || saved_step() >= 2000) {
        fail("no checkpoint at step ≥ 2000", &[&l, &a1, &a2]);
    }
    l.kill9();
    let at_kill = saved_step();
    std::thread::sleep(Duration::from_secs(1));
    let out_s = out.display().to_string();
    let resume = ["--resume", &out_s, "--listen", &net.endpoint, "--metrics", &net.learner_metrics];
    let mut l2 = Proc::start(&dir, "learner-resumed", &bin("learner"), &strings(&resume));
    let status = l2.wait_exit(Duration::from_secs(300));
    if !status.is_some_and(|s| s.success()) {
        fail(&format!("the resumed learner did not finish: {status:?}"), &[&l2, &a1, &a2]);
    }
    let log = l2.log_text();
    let resumed = format!("step={at_kill}");
    if !(log.contains("resumed from the checkpoint") && log.contains(&resumed)) {
        fail(&format!("the learner did not resume at the checkpoint's step {at_kill}"), &[&l2]);
    }
    let last = eval_rows(&out).last().map(|r| r.0);
    assert_eq!(last, Some(6000), "the resumed run did not reach its final evaluation");
    // The same two actor processes fed the resumed learner: nobody restarted them.
    let mut a1 = a1;
    let mut a2 = a2;
    assert!(a1.alive() && a2.alive(), "an actor died while the learner was down");
}

#[test]
fn actors_fall_back_without_the_clusterer_and_use_it_again_when_it_returns() {
    let _t = turn();
    let dir = scratch("clusterer");
    let net = Net::new();
    let l = learner(&dir, &net, &dir.join("run"), &[&["--steps", "100000000"], FAST].concat());
    let small = ["--cluster-every", "500", "--cluster-size", "1024", "--on-policy-degree", "512"];
    let mut c = clusterer(&dir, "clusterer", &net, &small);
    let a = actor(&dir, "actor", &net, 1, &["--exploration", "softmax", "--model-timeout", "2"]);
    const USING: &str = "selective sampling with the clusterer's model";
    const FALLBACK: &str = "no fresh cluster model; falling back";
    if !wait_until(Duration::from_secs(90), || a.log_count(USING) >= 1) {
        fail("the actor never used a cluster model", &[&l, &c, &a]);
    }
    let fallbacks = a.log_count(FALLBACK);
    c.kill9();
    if !wait_until(Duration::from_secs(20), || a.log_count(FALLBACK) > fallbacks) {
        fail("the actor did not say it fell back after the clusterer stopped", &[&a]);
    }
    let c2 = clusterer(&dir, "clusterer-restarted", &net, &small);
    if !wait_until(Duration::from_secs(90), || a.log_count(USING) >= 2) {
        fail("the actor did not use the restarted clusterer's model", &[&l, &c2, &a]);
    }
}

/// Before the clusterer took its shapes from the learner's announcement, the first batch fixed
/// them: an actor of another env that spoke first locked out every real actor.
#[test]
fn an_actor_of_another_env_that_speaks_first_does_not_lock_out_the_real_ones() {
    let _t = turn();
    let dir = scratch("stranger");
    let net = Net::new();
    let l = learner(&dir, &net, &dir.join("run"), &[&["--steps", "100000000"], FAST].concat());
    let c =
        clusterer(&dir, "clusterer", &net, &["--cluster-every", "500", "--cluster-size", "1024", "--on-policy-degree", "512"]);
    if !wait_until(Duration::from_secs(30), || c.log_count("clusterer joined") >= 1) {
        fail("the clusterer did not join", &[&l, &c]);
    }
    let stranger =
        Proc::start(&dir, "stranger", &bin("actor"), &strings(&["--env", "hopper-v3", "--connect", &net.endpoint, "--id", "7"]));
    if !wait_until(Duration::from_secs(30), || c.log_count("rejected a frame") >= 1) {
        fail("the clusterer did not refuse the hopper actor's batches", &[&c, &stranger]);
    }
    let a = actor(&dir, "actor", &net, 1, &["--exploration", "softmax"]);
    if !wait_until(Duration::from_secs(90), || a.log_count("selective sampling with the clusterer's model") >= 1) {
        fail("the pendulum actor never got a cluster model", &[&l, &c, &stranger, &a]);
    }
}

/// The other env families behind a distributed run: an actor driving on an SVL Simulator (the
/// stand-in; the learner evaluates on its own), one stepping gymnasium through the bridge, and
/// one on the native driving task.
#[test]
fn actors_on_the_svl_simulator_the_gym_bridge_and_the_native_driving_task_feed_their_learners() {
    let _t = turn();
    let python = format!("python={}", Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/venv/bin/python").display());
    let (learner_sim, actor_sim) = (svl_standin::StandIn::start(), svl_standin::StandIn::start());
    let svl = |sim: &svl_standin::StandIn| {
        strings(&["--env", "lgsvl-shalun-v0", "--env-config", &format!("url={}", sim.url()), "--env-config", "max_steps=50"])
    };
    let gym = strings(&["--env", "gym:Pendulum-v1", "--env-config", &python]);
    let lane = strings(&["--env", "lane-change-v0"]);
    let families = [("svl", svl(&learner_sim), svl(&actor_sim)), ("gym", gym.clone(), gym), ("lane-change", lane.clone(), lane)];
    for (name, learner_env, actor_env) in families {
        let dir = scratch(&format!("family-{name}"));
        let net = Net::new();
        let out = dir.join("run").display().to_string();
        let mut args = strings(&["--listen", &net.endpoint, "--out", &out, "--metrics", &net.learner_metrics, "--steps", "1500"]);
        args.extend(learner_env);
        args.extend(strings(&["--hidden", "32,32", "--learning-starts", "500", "--eval-every", "750", "--eval-episodes", "1"]));
        let mut l = Proc::start(&dir, "learner", &bin("learner"), &args);
        let mut a_args = strings(&["--connect", &net.endpoint, "--id", "1"]);
        a_args.extend(actor_env);
        let a = Proc::start(&dir, "actor", &bin("actor"), &a_args);
        let status = l.wait_exit(Duration::from_secs(180));
        if !status.is_some_and(|s| s.success()) {
            fail(&format!("{name}: the learner did not finish: {status:?}"), &[&l, &a]);
        }
        let steps: Vec<u64> = eval_rows(Path::new(&out)).iter().map(|r| r.0).collect();
        assert_eq!(steps, [750, 1500], "{name}: evaluations on the learner's own env");
    }
    assert!(actor_sim.commands().iter().filter(|c| *c == "simulator/run").count() >= 1000, "the actor drove on its simulator");
}

/// Frames an attacker or a confused process could send.
fn bad_frames(run: proto::wire::RunId) -> Vec<(&'static str, Vec<u8>)> {
    use proto::wire::{Body, Heartbeat, Role, RunId, encode};
    let hb = Body::Heartbeat(Heartbeat { role: Role::Actor, id: 99, uptime_s: 1.0 });
    let good = encode(run, &hb).expect("encodes");
    let mut old = good.clone();
    old[4] = 1;
    vec![
        ("garbage", b"definitely not a frame".to_vec()),
        ("empty", Vec::new()),
        ("truncated", good[..good.len() / 2].to_vec()),
        ("old schema", old),
        ("foreign run", encode(RunId(run.0 ^ 1), &hb).expect("encodes")),
        ("wrong kind", good),
        ("oversized", vec![0u8; proto::wire::MAX_FRAME + 1]),
    ]
}

#[test]
fn malformed_oversized_and_foreign_frames_on_every_key_are_rejected_and_counted() {
    let _t = turn();
    let dir = scratch("inject");
    let net = Net::new();
    let out = dir.join("run");
    let l = learner(&dir, &net, &out, &[&["--steps", "100000000"], FAST].concat());
    let cm = format!("127.0.0.1:{}", free_port());
    let am = format!("127.0.0.1:{}", free_port());
    let mut c = clusterer(
        &dir,
        "clusterer",
        &net,
        &["--cluster-every", "500", "--cluster-size", "1024", "--on-policy-degree", "512", "--metrics", &cm],
    );
    let mut a = actor(&dir, "actor", &net, 1, &["--exploration", "softmax", "--metrics", &am]);
    if !wait_until(Duration::from_secs(60), || learner_metric(&net, "ss_learner_weights_published_total") >= 1.0) {
        fail("the learner never published weights", &[&l, &a]);
    }
    let id = std::fs::read_to_string(out.join("run_id")).expect("run_id written");
    let run: proto::wire::RunId = id.parse().expect("run_id holds a run id");
    let session = proto::bus::open(&proto::bus::Link::Connect(vec![net.endpoint.clone()]), None).expect("injector session");
    let keys = [
        proto::keys::transitions(run, 77),
        proto::keys::weights(run),
        proto::keys::cluster_model(run),
        proto::keys::ack(run, 1),
        proto::keys::heartbeat(run, proto::wire::Role::Actor, 5),
        proto::keys::heartbeat(run, proto::wire::Role::Clusterer, 0),
    ];
    let mut sent = 0;
    for key in &keys {
        let sender = proto::bus::Sender::new(&session, run, key.clone());
        for (what, frame) in bad_frames(run) {
            if what == "wrong kind" && key.contains("heartbeat") {
                continue; // a heartbeat is the right kind there
            }
            sender.put_raw(frame).unwrap_or_else(|e| panic!("injecting {what} on {key}: {e}"));
            sent += 1;
        }
    }
    // A well-formed batch of the run's shapes whose action pendulum-v1 ([-2, 2]) cannot take.
    let wild = proto::wire::Body::Transitions(proto::wire::TransitionBatch {
        actor_id: 77,
        seq: 1,
        policy_version: 0,
        env_steps: 1,
        transitions: vec![proto::Transition {
            obs: vec![0.0; 3],
            action: vec![5.0],
            reward: 0.0,
            next_obs: vec![0.0; 3],
            terminated: false,
            truncated: false,
        }],
        episodes: vec![],
        selection: None,
    });
    proto::bus::Sender::new(&session, run, proto::keys::transitions(run, 77))
        .put_raw(proto::wire::encode(run, &wild).expect("encodes"))
        .expect("injecting an out-of-bounds batch");
    let updates = learner_metric(&net, "ss_learner_updates_total");
    std::thread::sleep(Duration::from_secs(3));
    let mut l = l;
    for p in [&mut l, &mut c, &mut a] {
        if !p.alive() {
            let name = p.name.clone();
            fail(&format!("{name} died from injected frames"), &[p]);
        }
    }
    let rejected = [scrape(&net.learner_metrics), scrape(&cm), scrape(&am)].map(|t| metric(&t, "ss_messages_rejected_total"));
    assert!(
        rejected.iter().all(|&r| r > 0.0),
        "every process should count rejected frames (learner, clusterer, actor): {rejected:?} of {sent} sent"
    );
    let learner_text = scrape(&net.learner_metrics);
    for reason in ["truncated", "foreign", "schema", "foreign_run", "oversized", "unexpected_kind", "out_of_bounds"] {
        assert!(learner_text.contains(&format!("reason=\"{reason}\"")), "the learner has no rejected frame counted as {reason}");
    }
    if !wait_until(Duration::from_secs(20), || learner_metric(&net, "ss_learner_updates_total") > updates + 200.0) {
        fail("training stopped after the injection", &[&l, &a]);
    }
    // With the rejection counters (and their labels) present, every /metrics passes promtool.
    for (who, addr) in [("learner", &net.learner_metrics), ("clusterer", &cm), ("actor", &am)] {
        let body = scrape(addr);
        assert!(body.contains("# TYPE"), "{who}: /metrics answered no metrics");
        let mut child = std::process::Command::new("promtool")
            .args(["check", "metrics"])
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("promtool is installed by scripts/setup-deps.sh --oracle (Debian package prometheus)");
        std::io::Write::write_all(child.stdin.as_mut().expect("stdin"), body.as_bytes()).expect("feeding promtool");
        let out = child.wait_with_output().expect("promtool runs");
        assert!(
            out.status.success(),
            "promtool rejects the {who}'s metrics: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

#[test]
fn tls_and_credentials_from_the_deploy_configs_admit_the_right_user_only() {
    let _t = turn();
    let dir = scratch("tls");
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let zdir = dir.join("zenoh");
    std::fs::create_dir_all(&zdir).expect("zenoh folder");
    for f in ["router.template.json5", "client.json5", "gen-certs.sh", "gen-credentials.sh"] {
        let text = std::fs::read_to_string(repo.join("deploy/zenoh").join(f)).expect("deploy/zenoh file");
        std::fs::write(zdir.join(f), text.replace("/etc/zenoh", &zdir.display().to_string())).expect("copy");
    }
    assert!(sh(&format!("bash {}/gen-certs.sh localhost 127.0.0.1", zdir.display())), "gen-certs.sh failed (needs openssl)");
    // No password comes from the repository: the committed client config is refused as it is.
    let placeholder = Proc::start(
        &dir,
        "placeholder",
        &bin("actor"),
        &strings(&[
            "--env",
            "pendulum-v1",
            "--connect",
            "tls/localhost:1",
            "--zenoh-config",
            &zdir.join("client.json5").display().to_string(),
        ]),
    );
    let mut placeholder = placeholder;
    let refused = placeholder.wait_exit(Duration::from_secs(20)).is_some_and(|s| !s.success());
    assert!(refused && placeholder.log_text().contains("gen-credentials.sh"), "{}", placeholder.tail());
    assert!(sh(&format!("bash {}/gen-credentials.sh --actors 2", zdir.display())), "gen-credentials.sh failed");
    let good_config = std::fs::read_to_string(zdir.join("client-actor-1.json5")).expect("generated client config");
    let password = good_config.split("password: \"").nth(1).and_then(|r| r.split('"').next()).expect("a password").to_string();
    assert!(password.len() >= 32 && !good_config.contains(proto::bus::PLACEHOLDER_PASSWORD), "{good_config}");
    let bad = good_config.replace(&password, "wrong-password");
    std::fs::write(zdir.join("bad.json5"), bad).expect("bad config");
    let port = free_port();
    let m = format!("127.0.0.1:{}", free_port());
    let router = zdir.join("router.json5").display().to_string();
    let args = strings(&[
        "--listen",
        &format!("tls/127.0.0.1:{port}"),
        "--zenoh-config",
        &router,
        "--env",
        "pendulum-v1",
        "--out",
        &dir.join("run").display().to_string(),
        "--metrics",
        &m,
    ]);
    let l = Proc::start(&dir, "learner", &bin("learner"), &[args, strings(&[&["--steps", "100000000"], FAST].concat())].concat());
    let join = |name: &str, endpoint: String, config: Option<&str>, wait_s: u64| {
        let stats = dir.join(format!("{name}.json"));
        let mut a = strings(&[
            "--id",
            "1",
            "--env",
            "pendulum-v1",
            "--connect",
            &endpoint,
            "--max-steps",
            "300",
            "--stats-out",
            &stats.display().to_string(),
        ]);
        if let Some(c) = config {
            a.extend(strings(&["--zenoh-config", &zdir.join(c).display().to_string()]));
        }
        let mut p = Proc::start(&dir, name, &bin("actor"), &a);
        let done = p.wait_exit(Duration::from_secs(wait_s)).is_some_and(|s| s.success()) && stats.is_file();
        (done, p)
    };
    let (ok, good) = join("good", format!("tls/localhost:{port}"), Some("client-actor-1.json5"), 30);
    if !ok {
        fail("an actor with the right certificate authority and password could not train", &[&l, &good]);
    }
    // A refused actor retries its connection rather than exiting, so not finishing alone could be
    // a slow admitted one: the evidence is that none of its transitions reach the learner.
    std::thread::sleep(Duration::from_secs(2));
    let ingested = || metric(&scrape(&m), proto::telemetry::LEARNER_INGESTED);
    let before = ingested();
    assert!(before >= 300.0, "the admitted actor's 300 steps are not in the learner's count ({before})");
    let (joined, wrong) = join("wrong-password", format!("tls/localhost:{port}"), Some("bad.json5"), 8);
    assert!(!joined, "an actor with a wrong password was admitted\n{}", wrong.tail());
    let (joined, plain) = join("plain-tcp", format!("tcp/127.0.0.1:{port}"), None, 8);
    assert!(!joined, "an actor without TLS was admitted\n{}", plain.tail());
    let after = ingested();
    assert_eq!(
        after,
        before,
        "the learner ingested transitions while only refused actors ran\n{}\n{}",
        wrong.tail(),
        plain.tail()
    );

    // The clusterer, logged in as itself, reads transitions and serves a model that an actor uses.
    let tls = format!("tls/localhost:{port}");
    let c = Proc::start(
        &dir,
        "clusterer",
        &bin("clusterer"),
        &strings(&[
            "--connect",
            &tls,
            "--zenoh-config",
            &zdir.join("client-clusterer.json5").display().to_string(),
            "--ratio",
            "110",
            "--cluster-every",
            "300",
            "--cluster-size",
            "512",
            "--on-policy-degree",
            "256",
        ]),
    );
    let a = Proc::start(
        &dir,
        "softmax-actor",
        &bin("actor"),
        &strings(&[
            "--env",
            "pendulum-v1",
            "--connect",
            &tls,
            "--exploration",
            "softmax",
            "--id",
            "2",
            "--zenoh-config",
            &zdir.join("client-actor-2.json5").display().to_string(),
        ]),
    );
    if !wait_until(Duration::from_secs(90), || a.log_count("selective sampling with the clusterer's model") >= 1) {
        fail("under access control the actor never used the clusterer's model", &[&l, &c, &a]);
    }
    drop((a, c));

    // Access control: an actor's credentials cannot get weights to the other actors, nor put
    // transitions under another actor's id; the learner's and the owner's can.
    let id = std::fs::read_to_string(dir.join("run/run_id")).expect("run_id written");
    let run: proto::wire::RunId = id.parse().expect("run_id holds a run id");
    let link = proto::bus::Link::Connect(vec![format!("tls/localhost:{port}")]);
    let as_user = |user: &str| proto::bus::open(&link, Some(&zdir.join(format!("client-{user}.json5")))).expect("session");
    let (actor1, actor2, learner_user) = (as_user("actor-1"), as_user("actor-2"), as_user("learner"));
    use zenoh::Wait;
    // What `listener` hears on `key` after `allowed` and `denied` each put their name there.
    let hears = |listener: &zenoh::Session, key: String, allowed: (&zenoh::Session, &[u8]), denied: (&zenoh::Session, &[u8])| {
        let got: std::sync::Arc<Mutex<Vec<Vec<u8>>>> = Default::default();
        let sink = got.clone();
        let _sub = listener
            .declare_subscriber(&key)
            .callback(move |s| sink.lock().unwrap_or_else(|p| p.into_inner()).push(s.payload().to_bytes().to_vec()))
            .wait()
            .expect("subscriber");
        std::thread::sleep(Duration::from_millis(500));
        for _ in 0..5 {
            denied.0.put(&key, denied.1.to_vec()).wait().expect("put is sent; the router drops it");
            allowed.0.put(&key, allowed.1.to_vec()).wait().expect("put");
            std::thread::sleep(Duration::from_millis(100));
        }
        let arrived = wait_until(Duration::from_secs(5), || got.lock().unwrap().iter().any(|p| p == allowed.1));
        let leaked = got.lock().unwrap().iter().any(|p| p == denied.1);
        (arrived, leaked)
    };
    let (arrived, leaked) = hears(&actor2, proto::keys::weights(run), (&learner_user, b"learner"), (&actor1, b"rogue"));
    assert!(arrived, "the learner's weights did not arrive");
    assert!(!leaked, "an actor's credentials got weights to another actor");
    let (arrived, leaked) = hears(&learner_user, proto::keys::transitions(run, 2), (&actor2, b"owner"), (&actor1, b"impostor"));
    assert!(arrived, "actor 2's own transitions did not arrive");
    assert!(!leaked, "actor 1's credentials put transitions as actor 2");
}

#[test]
fn the_compose_file_validates() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let file = repo.join("deploy/docker-compose.yml");
    let ports = repo.join("deploy/docker-compose.ports.yml");
    // `docker compose` (v2) where the plugin exists, else Debian's docker-compose (v1).
    let v2 = std::process::Command::new("docker").args(["compose", "version"]).output().is_ok_and(|o| o.status.success());
    let mut cmd = if v2 {
        let mut c = std::process::Command::new("docker");
        c.arg("compose");
        c
    } else {
        std::process::Command::new("docker-compose")
    };
    let out = cmd
        .arg("-f")
        .arg(&file)
        .arg("-f")
        .arg(&ports)
        .args(["config", "-q"])
        .output()
        .expect("docker compose or docker-compose is installed by scripts/setup-deps.sh --oracle");
    assert!(
        out.status.success(),
        "{} with {} does not validate: {}",
        file.display(),
        ports.display(),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn sh(cmd: &str) -> bool {
    std::process::Command::new("sh").args(["-c", cmd]).status().is_ok_and(|s| s.success())
}

/// Tears the namespace down even when the test fails half way.
struct Netns(String);

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = sh(&format!("ip netns del {0} 2>/dev/null; ip link del {0}-h 2>/dev/null", self.0));
    }
}

#[test]
fn an_actor_cut_off_by_a_partition_resumes_after_it_heals_with_bounded_counted_drops() {
    let _t = turn();
    assert!(
        sh("[ \"$(id -u)\" = 0 ] && command -v ip >/dev/null"),
        "this test needs root and iproute2 (`ip netns`) to build a network namespace; run the suite as root"
    );
    let ns = Netns(format!("ss{}", std::process::id() % 100000));
    let (host, inner) = ("10.231.7.1", "10.231.7.2");
    let n = &ns.0;
    let setup = format!(
        "ip netns add {n} && ip link add {n}-h type veth peer name {n}-n && ip link set {n}-n netns {n} && \
         ip addr add {host}/24 dev {n}-h && ip link set {n}-h up && \
         ip netns exec {n} ip addr add {inner}/24 dev {n}-n && ip netns exec {n} ip link set {n}-n up && \
         ip netns exec {n} ip link set lo up"
    );
    assert!(sh(&setup), "cannot build the network namespace {n}");
    let dir = scratch("partition");
    let port = free_port();
    let net = Net { endpoint: format!("tcp/127.0.0.1:{port}"), learner_metrics: format!("127.0.0.1:{}", free_port()) };
    let far = format!("tcp/{host}:{port}");
    let listen = [&["--listen", &far][..], FAST, &["--steps", "100000000"]].concat();
    let mut l = learner(&dir, &net, &dir.join("run"), &listen);
    let mut near = actor(&dir, "actor-near", &net, 1, &[]);
    let mut cmd = std::process::Command::new("ip");
    cmd.args(["netns", "exec", n]).arg(bin("actor"));
    let far_metrics = format!("{inner}:{}", free_port());
    let far_args = strings(&[
        "--env",
        "pendulum-v1",
        "--connect",
        &far,
        "--id",
        "2",
        "--ack-timeout",
        "1",
        "--window",
        "2",
        "--metrics",
        &far_metrics.replace(inner, "0.0.0.0"),
    ]);
    let mut far_actor = Proc::start_with(&dir, "actor-far", cmd, &far_args);
    let far = |name: &str| metric(&scrape(&far_metrics), name);
    let live = || learner_metric(&net, "ss_learner_live_actors");
    if !wait_until(Duration::from_secs(60), || live() >= 2.0 && far("ss_actor_batches_sent_total") > 5.0) {
        fail("the far actor never reached the learner", &[&l, &far_actor]);
    }
    let cut = Instant::now();
    assert!(sh(&format!("ip link set {n}-h down")), "cannot cut the link");
    // Longer than zenoh's 10 s lease, so the session really breaks and must be re-established.
    let updates = learner_metric(&net, "ss_learner_updates_total");
    std::thread::sleep(Duration::from_secs(14));
    assert!(
        learner_metric(&net, "ss_learner_updates_total") > updates + 200.0,
        "the learner stopped training while one actor was cut off"
    );
    assert!(sh(&format!("ip link set {n}-h up")), "cannot heal the link");
    // Acks flow again once the far actor sends batches and its drop counter stands still.
    let recovered = wait_until(Duration::from_secs(40), || {
        let (sent, dropped) = (far("ss_actor_batches_sent_total"), far("ss_messages_dropped_total"));
        std::thread::sleep(Duration::from_secs(3));
        far("ss_actor_batches_sent_total") > sent + 3.0 && far("ss_messages_dropped_total") == dropped && live() >= 2.0
    });
    let partitioned_s = cut.elapsed().as_secs_f64();
    if !recovered {
        fail("the far actor did not resume after the partition healed", &[&l, &far_actor]);
    }
    for p in [&mut l, &mut near, &mut far_actor] {
        if !p.alive() {
            let name = p.name.clone();
            fail(&format!("{name} died during the partition"), &[p]);
        }
    }
    let dropped = far("ss_messages_dropped_total");
    // At most one window (2 batches) per ack timeout (1 s) while cut off, plus the window in flight.
    let bound = 2.0 * (partitioned_s / 1.0 + 2.0);
    assert!(dropped > 0.0, "the far actor counted no drops during a {partitioned_s:.0} s partition");
    assert!(dropped <= bound, "the far actor dropped {dropped} batches in {partitioned_s:.0} s (bound {bound:.0})");
}

/// Two actors on the lane-change camera feed a learner with an image encoder: the weights they
/// act with carry the encoder, their pictures fit the frames, and the traffic is counted by kind.
#[test]
fn two_picture_actors_train_a_learner_with_an_image_encoder() {
    let _t = turn();
    let dir = scratch("pictures");
    let net = Net::new();
    let out = dir.join("run");
    let pictures = ["--env", "lane-change-v0", "--env-config", "observation=image", "--env-config", "image_size=16"];
    let mut args = strings(&["--listen", &net.endpoint, "--out", &out.display().to_string(), "--metrics", &net.learner_metrics]);
    args.extend(strings(&pictures));
    args.extend(strings(&[
        "--steps",
        "1500",
        "--hidden",
        "32,32",
        "--batch-size",
        "32",
        "--learning-starts",
        "300",
        "--eval-every",
        "0",
        "--eval-episodes",
        "1",
        "--encoder-filters",
        "8",
        "--encoder-features",
        "16",
    ]));
    let mut l = Proc::start(&dir, "learner", &bin("learner"), &args);
    // Selective sampling on pictures: the clusterer embeds its buffer with the learner's
    // encoder, and the actors classify their candidates with the encoder the model names.
    let c = clusterer(&dir, "clusterer", &net, &["--cluster-every", "300", "--cluster-size", "256", "--on-policy-degree", "200"]);
    let actor_metrics: Vec<String> = (0..2).map(|_| format!("127.0.0.1:{}", free_port())).collect();
    let actors: Vec<Proc> = (0..2)
        .map(|i| {
            let mut a = strings(&["--connect", &net.endpoint, "--id", &i.to_string(), "--metrics", &actor_metrics[i]]);
            a.extend(strings(&pictures));
            a.extend(strings(&["--exploration", "softmax", "--candidates", "8"]));
            Proc::start(&dir, &format!("actor{i}"), &bin("actor"), &a)
        })
        .collect();
    // Mid-run: both actors act with published weights (which hold the encoder).
    let both_have_weights = || actor_metrics.iter().all(|m| metric(&scrape(m), "ss_actor_policy_version") >= 2.0);
    if !wait_until(Duration::from_secs(120), both_have_weights) {
        fail("the picture actors never acted with published weights", &[&l, &c, &actors[0], &actors[1]]);
    }
    let chose = || actor_metrics.iter().all(|m| metric(&scrape(m), "ss_actor_cluster_model_version") >= 1.0);
    if !wait_until(Duration::from_secs(120), chose) || c.log_count("cluster model published") == 0 {
        fail("the picture actors never received a cluster model", &[&l, &c, &actors[0], &actors[1]]);
    }
    for (a, m) in actors.iter().zip(&actor_metrics) {
        if !wait_until(Duration::from_secs(60), || a.log_count("selective sampling with the clusterer's model") > 0) {
            fail(&format!("{} never chose with the encoder the model was built on", a.name), &[&c, a]);
        }
        let rejected = scrape(m).lines().filter(|x| x.starts_with("ss_messages_rejected_total{key=\"cluster_model\"")).count();
        assert_eq!(rejected, 0, "{} refused a picture model", a.name);
    }
    let sent = |m: &str, kind: &str| -> f64 {
        scrape(m)
            .lines()
            .filter(|x| x.starts_with(&format!("ss_bytes_sent_total{{kind=\"{kind}\"}}")))
            .filter_map(|x| x.rsplit_once(' ')?.1.parse::<f64>().ok())
            .sum()
    };
    let steps = metric(&scrape(&actor_metrics[0]), "ss_actor_env_steps_total");
    let bytes = sent(&actor_metrics[0], "transitions");
    // Two 16×16×3 pictures (obs and next obs) per transition, as bytes (a quarter of their
    // f32s), and little else.
    let per_step = bytes / steps.max(1.0);
    assert!((2.0 * 768.0..2.0 * 768.0 * 1.25).contains(&per_step), "{bytes} transition bytes for {steps} steps");
    assert!(sent(&net.learner_metrics, "weights") > 0.0, "the learner's weights traffic is not counted");
    if !l.wait_exit(Duration::from_secs(300)).is_some_and(|s| s.success()) {
        fail("the picture learner did not finish", &[&l, &c, &actors[0], &actors[1]]);
    }
    let last = eval_rows(&out).last().map(|r| r.0);
    assert_eq!(last, Some(1500), "the picture run did not reach its final evaluation");
    let w = proto::nets::io::load(&out.join("checkpoint/weights.safetensors")).expect("the final checkpoint");
    assert!(w.contains_key("encoder.conv0.weight") && w.contains_key("encoder_target.conv0.weight"));
}
