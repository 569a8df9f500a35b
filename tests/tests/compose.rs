//! The docker-compose cluster run for real: images built without a registry
//! (`deploy/build-images.sh`), the learner, the clusterer, 2 actors and Prometheus brought up on
//! a network of their own that reaches nowhere else, training seen through Prometheus's HTTP API,
//! an actor killed and brought back by its restart policy, the learner restarted from its volume's
//! checkpoint, and everything torn down. Starts Docker's daemon when none runs, and stops it at the end (CI must start
//! what its tests need); `scripts/setup-deps.sh --oracle` installs Debian's `docker.io`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;

use system_tests::{bin, http_get, metric, scrape, scratch, wait_until};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn run(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap_or_else(|e| panic!("cannot run {cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn docker(args: &[&str]) -> String {
    String::from_utf8_lossy(&run(Command::new("docker").args(args)).stdout).trim().to_string()
}

fn engine_answers() -> bool {
    Command::new("docker").arg("info").stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok_and(|s| s.success())
}

/// A Docker daemon this test started, stopped when the test ends (passed or not): a test
/// stops what it started. An engine that was already answering is left alone.
struct Engine(Option<std::process::Child>);

impl Drop for Engine {
    fn drop(&mut self) {
        let Some(child) = self.0.as_mut() else { return };
        // SIGTERM lets dockerd stop its containerd and remove its pid file; kill only if it hangs.
        let _ = Command::new("kill").args(["-TERM", &child.id().to_string()]).status();
        let deadline = std::time::Instant::now() + Duration::from_secs(30);
        while std::time::Instant::now() < deadline {
            if child.try_wait().ok().flatten().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        let _ = child.kill();
        let _ = child.wait();
    }
}

/// Starts `dockerd` when no engine answers, for the length of the test.
fn ensure_engine(dir: &Path) -> Engine {
    if engine_answers() {
        return Engine(None);
    }
    let has_dockerd = Command::new("sh").args(["-c", "command -v dockerd"]).output().is_ok_and(|o| o.status.success());
    assert!(
        has_dockerd,
        "no Docker engine answers and dockerd is missing: run scripts/setup-deps.sh --oracle (installs docker.io)"
    );
    let log = std::fs::File::create(dir.join("dockerd.log")).expect("dockerd log");
    let err = log.try_clone().expect("dockerd log");
    let child = Command::new("dockerd")
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err)
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start dockerd: {e}"));
    let engine = Engine(Some(child));
    assert!(wait_until(Duration::from_secs(60), engine_answers), "dockerd started but did not answer within 60 s");
    engine
}

/// `docker compose` (v2) where the plugin exists, else Debian's docker-compose (v1).
fn compose_cmd() -> Command {
    let v2 = Command::new("docker").args(["compose", "version"]).output().is_ok_and(|o| o.status.success());
    if v2 {
        let mut c = Command::new("docker");
        c.arg("compose");
        c
    } else {
        Command::new("docker-compose")
    }
}

/// One compose project; `down -v` when dropped, so a failing test leaves nothing behind either.
struct Cluster {
    project: String,
    files: Vec<PathBuf>,
}

impl Cluster {
    fn compose(&self) -> Command {
        let mut c = compose_cmd();
        c.arg("-p").arg(&self.project);
        for f in &self.files {
            c.arg("-f").arg(f);
        }
        c.envs([
            ("ENV", "hopper-v3"),
            ("STEPS", "1000000"),
            ("CHECKPOINT_EVERY", "2000"),
            ("EVAL_EVERY", "2000"),
            ("RUST_LOG", "info"),
        ]);
        c
    }

    fn container(&self, service: &str, index: u32) -> String {
        let names = docker(&[
            "ps",
            "-a",
            "--filter",
            &format!("label=com.docker.compose.project={}", self.project),
            "--filter",
            &format!("label=com.docker.compose.service={service}"),
            "--filter",
            &format!("label=com.docker.compose.container-number={index}"),
            "--format",
            "{{.Names}}",
        ]);
        names.lines().next().unwrap_or_else(|| panic!("no container {index} of service {service}")).to_string()
    }

    fn ip(&self, service: &str) -> String {
        docker(&["inspect", "-f", "{{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}", &self.container(service, 1)])
    }

    fn logs(&self, service: &str) -> String {
        let out = self.compose().args(["logs", "--no-color", service]).output().expect("compose logs");
        String::from_utf8_lossy(&out.stdout).to_string()
    }

    fn leftovers(&self) -> String {
        let label = format!("label=com.docker.compose.project={}", self.project);
        let mut left = String::new();
        for (what, list, name) in [
            ("container", ["ps", "-a"], "{{.Names}}"),
            ("network", ["network", "ls"], "{{.Name}}"),
            ("volume", ["volume", "ls"], "{{.Name}}"),
        ] {
            let names = docker(&[list[0], list[1], "--filter", &label, "--format", name]);
            if !names.is_empty() {
                left += &format!("{what}: {names}\n");
            }
        }
        left
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = self.compose().args(["down", "-v", "--remove-orphans", "-t", "30"]).output();
    }
}

fn url_encode(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// The result vector of an instant query, or None when Prometheus did not answer with success.
fn query(prom: &str, expr: &str) -> Option<Vec<serde_json::Value>> {
    let body = http_get(prom, &format!("/api/v1/query?query={}", url_encode(expr)));
    let v: serde_json::Value = serde_json::from_str(&body).ok()?;
    (v["status"] == "success").then(|| v["data"]["result"].as_array().cloned()).flatten()
}

/// Every `"expr"` string in the Grafana dashboard JSON.
fn dashboard_exprs(v: &serde_json::Value, out: &mut Vec<String>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                match (k.as_str(), x) {
                    ("expr", serde_json::Value::String(e)) => out.push(e.clone()),
                    _ => dashboard_exprs(x, out),
                }
            }
        }
        serde_json::Value::Array(a) => a.iter().for_each(|x| dashboard_exprs(x, out)),
        _ => {}
    }
}

#[test]
fn the_compose_cluster_trains_survives_kills_and_restarts_and_leaves_nothing_behind() {
    let dir = scratch("compose");
    let _engine = ensure_engine(&dir);
    let bins = bin("learner").parent().expect("target folder").to_path_buf();
    run(Command::new(repo().join("deploy/build-images.sh")).arg("--bin-dir").arg(&bins));

    // The project's default network is internal: no route out of the host, no published port.
    let isolated = dir.join("isolated.yml");
    std::fs::write(&isolated, "version: \"3.8\"\nnetworks:\n  default:\n    internal: true\n").expect("override file");
    let cluster = Cluster {
        project: format!("sscompose{}", std::process::id()),
        files: vec![repo().join("deploy/docker-compose.yml"), isolated],
    };
    run(cluster.compose().args(["up", "-d", "--no-build", "--scale", "actor=2"]));

    let prom = format!("{}:9090", cluster.ip("prometheus"));
    let learner = || format!("{}:9100", cluster.ip("learner"));

    // Every target up: the learner, the clusterer and both actor replicas (found through DNS).
    let mut targets = String::new();
    let all_up = wait_until(Duration::from_secs(120), || {
        targets = http_get(&prom, "/api/v1/targets?state=active");
        let v: serde_json::Value = serde_json::from_str(&targets).unwrap_or_default();
        let active = v["data"]["activeTargets"].as_array().cloned().unwrap_or_default();
        let up = |job: &str| active.iter().filter(|t| t["labels"]["job"] == job && t["health"] == "up").count();
        active.len() == 4 && up("learner") == 1 && up("clusterer") == 1 && up("actor") == 2
    });
    assert!(all_up, "not every scrape target is up after 120 s: {targets}");

    // Every PromQL expression of the dashboard returns data once training runs (past
    // learning_starts, an evaluation and a cluster rebuild).
    let dash: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(repo().join("deploy/grafana/dashboards/selective-sampling.json")).expect("dashboard"),
    )
    .expect("dashboard JSON");
    let mut exprs = Vec::new();
    dashboard_exprs(&dash, &mut exprs);
    assert!(exprs.len() >= 10, "the dashboard has only {} expressions", exprs.len());
    let mut empty = exprs.clone();
    wait_until(Duration::from_secs(300), || {
        empty.retain(|e| query(&prom, e).is_none_or(|r| r.is_empty()));
        empty.is_empty()
    });
    assert!(
        empty.is_empty(),
        "dashboard expressions with no data after 300 s: {empty:?}\nlearner log:\n{}",
        cluster.logs("learner")
    );
    let updates = query(&prom, "ss_learner_updates_total").unwrap_or_default();
    let updated = updates.first().and_then(|r| r["value"][1].as_str()).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    assert!(updated > 0.0, "Prometheus saw no learner update: {updates:?}");

    // An actor crashes (SIGKILL to its process, as the OOM killer would; `docker kill` is a
    // manual stop to Docker 20.10, which no restart policy undoes): the policy brings it back
    // and the learner keeps training.
    let actor1 = cluster.container("actor", 1);
    let steps = |addr: &str| metric(&scrape(addr), "ss_learner_env_steps_total");
    let before = steps(&learner());
    let pid = docker(&["inspect", "-f", "{{.State.Pid}}", &actor1]);
    run(Command::new("kill").args(["-KILL", &pid]));
    let back = wait_until(Duration::from_secs(60), || {
        docker(&["inspect", "-f", "{{.RestartCount}} {{.State.Running}}", &actor1])
            .split_once(' ')
            .is_some_and(|(n, running)| n.parse::<u32>().is_ok_and(|n| n >= 1) && running == "true")
    });
    assert!(back, "the killed actor was not restarted: {}", docker(&["inspect", "-f", "{{json .State}}", &actor1]));
    assert!(
        wait_until(Duration::from_secs(60), || steps(&learner()) > before + 200.0),
        "the learner stopped training after an actor was killed ({before} steps then, {} now)",
        steps(&learner())
    );
    assert!(
        wait_until(Duration::from_secs(60), || metric(&scrape(&learner()), "ss_learner_live_actors") == 2.0),
        "the restarted actor did not rejoin"
    );

    // The learner restarted (SIGTERM, so it checkpoints): it resumes from its volume and the
    // actors rejoin by themselves.
    docker(&["restart", "-t", "60", &cluster.container("learner", 1)]);
    assert!(
        wait_until(Duration::from_secs(60), || cluster.logs("learner").contains("resuming from the checkpoint")),
        "the restarted learner did not resume from its checkpoint:\n{}",
        cluster.logs("learner")
    );
    let rejoined = wait_until(Duration::from_secs(90), || {
        let m = scrape(&learner());
        metric(&m, "ss_learner_live_actors") == 2.0 && metric(&m, "ss_learner_transitions_ingested_total") > 0.0
    });
    assert!(rejoined, "the actors did not rejoin the restarted learner:\n{}", cluster.logs("learner"));

    run(cluster.compose().args(["down", "-v", "--remove-orphans", "-t", "30"]));
    let left = cluster.leftovers();
    assert!(left.is_empty(), "compose down left things behind:\n{left}");
}
