//! The optimiser against one written by others: optax.adam through the oracle venv, whose
//! update is torch.optim.Adam's (CleanRL's optimiser). PyPI's torch needs gigabytes of CUDA
//! wheels and its CPU-only index is not reachable from CI, so optax stands in for it.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

use learner::adam::{Adam, AdamConfig};

/// Gradients of every scale Adam meets: ordinary ones, and ones so small that where ε is added
/// (outside the square root, after the bias correction) decides the step.
fn gradients(steps: usize, n: usize) -> Vec<Vec<f32>> {
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut uniform = move || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    };
    (0..steps).map(|t| (0..n).map(|i| uniform() * if i % 3 == 0 { 1e-7 } else { 0.5 + t as f32 * 0.1 }).collect()).collect()
}

#[test]
fn adam_matches_optax_step_for_step() {
    let (n, steps) = (48, 12);
    let config = AdamConfig { lr: 3e-3, ..AdamConfig::with_lr(3e-3) };
    let params: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
    let grads = gradients(steps, n);
    let mut ours = Adam::new(config.clone(), &[n]);
    let mut p = params.clone();
    let mut trajectory = Vec::new();
    for g in &grads {
        ours.begin_step();
        ours.update(0, &mut p, g);
        trajectory.push(p.clone());
    }
    let case = serde_json::json!({
        "lr": config.lr, "beta1": config.beta1, "beta2": config.beta2, "eps": config.eps,
        "params": params, "grads": grads,
    });
    let py = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/venv/bin/python");
    assert!(py.is_file(), "{} is missing: run `scripts/setup-deps.sh --oracle`", py.display());
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/oracle/adam_check.py");
    let mut child =
        Command::new(py).arg(script).stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    child.stdin.take().unwrap().write_all(case.to_string().as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "optax failed: {}", String::from_utf8_lossy(&out.stderr));
    let theirs: Vec<Vec<f32>> = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(theirs.len(), steps);
    for (t, (a, b)) in trajectory.iter().zip(&theirs).enumerate() {
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            // f32 arithmetic in another order: a few ulps of the parameter, far below one
            // step's size (lr = 3e-3).
            assert!((x - y).abs() <= 2e-6 * x.abs().max(1.0), "step {t}, parameter {i}: ours {x}, optax {y}");
        }
    }
    // The comparison can tell: ε inside the square root moves the tiny-gradient parameters.
    let moved = trajectory[steps - 1].iter().zip(&params).step_by(3).all(|(x, p0)| (x - p0).abs() > 1e-4);
    assert!(moved, "the tiny gradients take full steps (ε is small beside their √v)");
}
