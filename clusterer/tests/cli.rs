//! The clusterer binary refuses flags that would make a rebuild divide by zero or draw from
//! nothing, before it connects anywhere, and names the flag.

use std::process::Command;

#[test]
fn zero_sizes_are_refused_by_name() {
    for (flag, value) in [("--size", "0"), ("--cluster-every", "0"), ("--capacity", "0"), ("--action-weight", "1.2")] {
        let out =
            Command::new(env!("CARGO_BIN_EXE_clusterer")).args(["--connect", "tcp/127.0.0.1:9", flag, value]).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        let named = flag.trim_start_matches("--").replace('-', "_");
        assert!(!out.status.success() && (err.contains(flag) || err.contains(&named)), "{flag} {value}: {err}");
    }
    let out = Command::new(env!("CARGO_BIN_EXE_clusterer"))
        .args(["--connect", "tcp/127.0.0.1:9", "--valuation", "knn:0"])
        .output()
        .unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("knn:0"));
}
