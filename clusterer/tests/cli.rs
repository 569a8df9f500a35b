//! The clusterer binary refuses flags that would make a rebuild divide by zero or draw from
//! nothing, before it connects anywhere, and names the flag.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Runs the clusterer with `args` and returns its stderr; a process still running after 20 s
/// went on to wait for a learner, which means the flag was not refused.
fn refused(args: &[&str]) -> String {
    let mut child = Command::new(env!("CARGO_BIN_EXE_clusterer"))
        .args(["--connect", "tcp/127.0.0.1:9"])
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if start.elapsed() > Duration::from_secs(20) {
            let _ = child.kill();
            panic!("{args:?}: still running after 20 s instead of refusing the flag");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    assert!(!status.success(), "{args:?}: exited 0");
    err
}

#[test]
fn bad_flags_are_refused_by_name() {
    for (flag, value) in [
        ("--cluster-size", "0"),
        ("--on-policy-degree", "0"),
        ("--cluster-every", "0"),
        ("--capacity", "0"),
        ("--action-weight", "1.2"),
        ("--ratio", "1x2"),
    ] {
        let err = refused(&[flag, value]);
        let named = flag.trim_start_matches("--").replace('-', "_");
        assert!(err.contains(flag) || err.contains(&named), "{flag} {value}: {err}");
    }
    assert!(refused(&["--valuation", "knn:0"]).contains("knn:0"));
    let err = refused(&["--ratio", "110", "--valuation", "expert-knn:8"]);
    assert!(err.contains("expert-knn:8") && err.contains("110"), "{err}");
    assert!(refused(&["--ratio", "112"]).contains("--expert-dataset"));
}
