//! Evaluation: the deterministic policy (tanh of the mean) on a separate env instance.

use anyhow::Context;
use proto::nets::TanhGaussian;

use crate::env::Env;

/// Returns of `episodes` episodes, episode `i` starting from `reset(Some(seed + i))`, so every
/// evaluation of a run faces the same start states.
pub fn evaluate(env: &mut dyn Env, policy: &TanhGaussian, episodes: u32, seed: u64) -> anyhow::Result<Vec<f64>> {
    let mut returns = Vec::with_capacity(episodes as usize);
    for i in 0..episodes {
        let mut obs: Vec<f32> = env.reset(Some(seed.wrapping_add(u64::from(i))))?.iter().map(|&v| v as f32).collect();
        let mut total = 0.0;
        loop {
            let action: Vec<f64> = policy.mode(&obs, 1).into_iter().map(f64::from).collect();
            let step = env.step(&action)?;
            total += step.reward;
            if step.done() {
                break;
            }
            obs.clear();
            obs.extend(step.obs.iter().map(|&v| v as f32));
        }
        returns.push(total);
    }
    Ok(returns)
}

/// Who acts in a recording.
#[derive(Clone, Copy)]
pub enum Driver<'a> {
    /// A trained policy's deterministic action (tanh of the mean).
    Policy(&'a TanhGaussian),
    /// The env's own scripted expert ([`Env::scripted_action`]).
    Scripted,
}

/// Rolls `driver` out for `episodes` episodes (episode `i` from `reset(Some(seed + i))`) and
/// keeps everything as a dataset.
pub fn record(env: &mut dyn Env, driver: Driver, episodes: u32, seed: u64) -> anyhow::Result<crate::dataset::Dataset> {
    let (obs_dim, act_dim) = (env.spec().observation.dim(), env.spec().action.dim());
    let mut out = Vec::with_capacity(episodes as usize);
    let started = std::time::Instant::now();
    for i in 0..episodes {
        let s = seed.wrapping_add(u64::from(i));
        let mut ep = crate::dataset::Episode {
            observations: env.reset(Some(s))?.to_vec(),
            actions: Vec::new(),
            rewards: Vec::new(),
            terminations: Vec::new(),
            truncations: Vec::new(),
            seed: Some(s),
        };
        loop {
            let last = &ep.observations[ep.observations.len() - obs_dim..];
            let obs: Vec<f32> = last.iter().map(|&v| v as f32).collect();
            // Stored as f32, so the env is stepped with exactly what the dataset says.
            let action: Vec<f32> = match driver {
                Driver::Policy(policy) => policy.mode(&obs, 1),
                Driver::Scripted => env
                    .scripted_action()
                    .with_context(|| format!("{} has no scripted expert", env.spec().id))?
                    .into_iter()
                    .map(|v| v as f32)
                    .collect(),
            };
            let a64: Vec<f64> = action.iter().map(|&v| v as f64).collect();
            let step = env.step(&a64)?;
            ep.observations.extend_from_slice(step.obs);
            ep.actions.extend_from_slice(&action);
            ep.rewards.push(step.reward);
            ep.terminations.push(step.terminated);
            ep.truncations.push(step.truncated);
            if step.done() {
                break;
            }
        }
        // Recording pictures, or many episodes, takes a while: one line an episode, with an ETA.
        let done = i + 1;
        let per = started.elapsed().as_secs_f64() / f64::from(done);
        let ret: f64 = ep.rewards.iter().sum();
        eprintln!(
            "record: episode {done}/{episodes}, {} steps, return {ret:.1}, ETA {:.0}s",
            ep.len(),
            per * f64::from(episodes - done)
        );
        out.push(ep);
    }
    Ok(crate::dataset::Dataset { obs_dim, act_dim, episodes: out, env_id: Some(env.spec().id.clone()) })
}
