//! Merge heights of every linkage method against scipy's `linkage` on the same points.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use clusterer::linkage::{Linkage, merge_heights};

#[derive(serde::Deserialize)]
struct Points {
    dim: usize,
    points: Vec<f64>,
}

fn check(n: usize, dim: usize, seed: u64) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let py = root.join(".deps/venv/bin/python");
    assert!(py.is_file(), "{} is missing: run `scripts/setup-deps.sh --oracle`", py.display());
    let dir = std::env::temp_dir().join(format!("scipy-{n}-{dim}-{seed}-{}", std::process::id()));
    let status = Command::new(&py)
        .arg(root.join("tests/oracle/linkage_heights.py"))
        .args(["--n", &n.to_string(), "--dim", &dim.to_string(), "--seed", &seed.to_string(), "--out"])
        .arg(&dir)
        .status()
        .unwrap();
    assert!(status.success(), "oracle failed");
    let pts: Points = serde_json::from_str(&std::fs::read_to_string(dir.join("points.json")).unwrap()).unwrap();
    let want: BTreeMap<String, Vec<f64>> =
        serde_json::from_str(&std::fs::read_to_string(dir.join("heights.json")).unwrap()).unwrap();
    // The oracle writes float32-representable values, so this cast loses nothing.
    let points: Vec<f32> = pts.points.iter().map(|&v| v as f32).collect();
    assert!(points.iter().zip(&pts.points).all(|(a, b)| *a as f64 == *b));
    for (name, linkage) in
        [("ward", Linkage::Ward), ("average", Linkage::Average), ("complete", Linkage::Complete), ("single", Linkage::Single)]
    {
        let got = merge_heights(&points, pts.dim, linkage);
        let want = &want[name];
        assert_eq!(got.len(), want.len());
        let worst = got.iter().zip(want).map(|(g, w)| (g - w).abs() / w.abs().max(1e-300)).fold(0.0f64, nan_max);
        assert!(worst <= 1e-9, "{name} (n={n}, d={dim}): max relative difference {worst:e}");
        println!("{name} n={n} d={dim}: max relative difference {worst:.2e}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `f64::max` would drop a NaN height and report 0; this one keeps it, so the check fails.
fn nan_max(m: f64, e: f64) -> f64 {
    if m.is_nan() || e.is_nan() { f64::NAN } else { m.max(e) }
}

#[test]
fn merge_heights_match_scipy_hopper_sized() {
    check(400, 14, 0);
}

#[test]
fn merge_heights_match_scipy_ant_sized() {
    check(300, 119, 1);
}
