//! Env throughput with random actions: what the Rust layer costs over raw MuJoCo.
//! `scripts/bench-envs.sh` runs it beside gymnasium and raw `mj_step` from Python.

use std::time::Instant;

use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::env::{self, PhysicsState};

#[derive(Debug, Serialize)]
pub struct EnvBench {
    pub env: String,
    pub steps: u64,
    pub episodes: usize,
    /// Through [`env::Env`]: reset, step, observation, reward, termination.
    pub env_steps_per_s: f64,
    /// The same episodes (start states, actions) as bare `frame_skip × mj_step`; `None` for
    /// pendulum, which has no physics engine.
    pub raw_steps_per_s: Option<f64>,
}

/// Runs `steps` uniform random actions through `name`, resetting at episode ends, and the same
/// episodes as bare physics. Actions and the episode schedule are fixed before either
/// clock starts, so only stepping is timed.
pub fn bench_env(name: &str, config: &env::EnvConfig, steps: u64, seed: u64, repeats: usize) -> anyhow::Result<EnvBench> {
    let mut env = env::make_with(name, config)?;
    let space = env.spec().action.clone();
    let dim = space.dim();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let actions: Vec<f64> =
        (0..steps as usize * dim).map(|i| rng.random_range(space.low()[i % dim]..=space.high()[i % dim])).collect();

    // Untimed pass: the episodes as (start state, length).
    let mut episodes: Vec<(PhysicsState, usize)> = Vec::new();
    env.reset(Some(seed))?;
    let mut start = (env.state(), 0);
    for a in actions.chunks_exact(dim) {
        start.1 += 1;
        if env.step(a)?.done() {
            env.reset(None)?;
            episodes.push(std::mem::replace(&mut start, (env.state(), 0)));
        }
    }
    episodes.push(start);

    // The two are timed alternately, best of `repeats` each, so a slow moment of the machine
    // (frequency, another process) cannot fall on one side only.
    let mut raw = env::raw_sim(name)?;
    let (mut env_s, mut raw_s) = (f64::INFINITY, raw.as_ref().map(|_| f64::INFINITY));
    for _ in 0..repeats.max(1) {
        env.reset(Some(seed))?;
        let clock = Instant::now();
        for a in actions.chunks_exact(dim) {
            if env.step(a)?.done() {
                env.reset(None)?;
            }
        }
        env_s = env_s.min(clock.elapsed().as_secs_f64());
        if let (Some((sim, frame_skip)), Some(best)) = (raw.as_mut(), raw_s.as_mut()) {
            let clock = Instant::now();
            let mut t = 0;
            for (state, len) in &episodes {
                sim.reset_data();
                sim.set_state(&state.qpos, &state.qvel);
                for a in actions[t * dim..(t + len) * dim].chunks_exact(dim) {
                    sim.step(a, *frame_skip);
                }
                t += len;
            }
            *best = best.min(clock.elapsed().as_secs_f64());
        }
    }
    Ok(EnvBench {
        env: name.to_string(),
        steps,
        episodes: episodes.len(),
        env_steps_per_s: steps as f64 / env_s,
        raw_steps_per_s: raw_s.map(|s| steps as f64 / s),
    })
}
