//! gymnasium `Pendulum-v1` in plain Rust: the fast, physics-free task for learning tests.

use std::f64::consts::PI;

use proto::{BoxSpace, EnvSpec};
use rand::{Rng, SeedableRng};

use super::{Env, EnvError, EnvRng, PhysicsState, Step, check_action, check_state_field};

const ID: &str = "pendulum-v1";
const MAX_SPEED: f64 = 8.0;
const MAX_TORQUE: f64 = 2.0;
const DT: f64 = 0.05;
const G: f64 = 10.0;
const M: f64 = 1.0;
const L: f64 = 1.0;

pub struct Pendulum {
    spec: EnvSpec,
    rng: EnvRng,
    theta: f64,
    theta_dot: f64,
    obs: [f64; 3],
    info: [(&'static str, f64); 1],
    elapsed: u32,
}

impl Default for Pendulum {
    fn default() -> Self {
        Self::new()
    }
}

impl Pendulum {
    pub fn new() -> Self {
        let action = BoxSpace::new(vec![-MAX_TORQUE], vec![MAX_TORQUE]).expect("constant bounds are ordered");
        let observation =
            BoxSpace::new(vec![-1.0, -1.0, -MAX_SPEED], vec![1.0, 1.0, MAX_SPEED]).expect("constant bounds are ordered");
        let spec = EnvSpec { id: ID.to_string(), observation, action, max_episode_steps: 200 };
        let mut env =
            Self { spec, rng: super::new_rng(), theta: 0.0, theta_dot: 0.0, obs: [0.0; 3], info: [("torque", 0.0)], elapsed: 0 };
        env.observe();
        env
    }

    /// gymnasium returns float32 observations; round the same way so values match exactly.
    fn observe(&mut self) {
        self.obs = [self.theta.cos() as f32 as f64, self.theta.sin() as f32 as f64, self.theta_dot as f32 as f64];
    }
}

fn angle_normalize(x: f64) -> f64 {
    // Python's `%` is a floored modulo; for a positive divisor that is `rem_euclid`.
    (x + PI).rem_euclid(2.0 * PI) - PI
}

impl Env for Pendulum {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<&[f64], EnvError> {
        if let Some(seed) = seed {
            self.rng = EnvRng::seed_from_u64(seed);
        }
        self.theta = -PI + 2.0 * PI * self.rng.random::<f64>();
        self.theta_dot = -1.0 + 2.0 * self.rng.random::<f64>();
        self.elapsed = 0;
        self.observe();
        Ok(&self.obs)
    }

    fn step(&mut self, action: &[f64]) -> Result<Step<'_>, EnvError> {
        check_action(ID, action, 1)?;
        let u = action[0].clamp(-MAX_TORQUE, MAX_TORQUE);
        let th = self.theta;
        let thdot = self.theta_dot;
        let costs = angle_normalize(th).powi(2) + 0.1 * (thdot * thdot) + 0.001 * (u * u);
        let new_thdot = thdot + (3.0 * G / (2.0 * L) * th.sin() + 3.0 / (M * (L * L)) * u) * DT;
        let new_thdot = new_thdot.clamp(-MAX_SPEED, MAX_SPEED);
        self.theta = th + new_thdot * DT;
        self.theta_dot = new_thdot;
        self.elapsed = self.elapsed.saturating_add(1);
        self.info[0].1 = u;
        self.observe();
        Ok(Step {
            obs: &self.obs,
            reward: -costs,
            terminated: false,
            truncated: self.elapsed >= self.spec.max_episode_steps,
            info: &self.info,
        })
    }

    fn state(&self) -> PhysicsState {
        PhysicsState { qpos: vec![self.theta], qvel: vec![self.theta_dot] }
    }

    fn set_state(&mut self, state: &PhysicsState) -> Result<&[f64], EnvError> {
        check_state_field(ID, "qpos", &state.qpos, 1)?;
        check_state_field(ID, "qvel", &state.qvel, 1)?;
        self.theta = state.qpos[0];
        self.theta_dot = state.qvel[0];
        self.elapsed = 0;
        self.observe();
        Ok(&self.obs)
    }

    fn elapsed_steps(&self) -> u32 {
        self.elapsed
    }

    snapshot_by_state!();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angle_normalize_matches_python_modulo() {
        // Python: ((x + pi) % (2*pi)) - pi
        assert!((angle_normalize(3.0 * PI / 2.0) - (-PI / 2.0)).abs() < 1e-12);
        assert!((angle_normalize(-3.0 * PI / 2.0) - (PI / 2.0)).abs() < 1e-12);
        assert_eq!(angle_normalize(0.0), 0.0);
    }

    #[test]
    fn hanging_still_costs_pi_squared() {
        let mut env = Pendulum::new();
        env.set_state(&PhysicsState { qpos: vec![PI], qvel: vec![0.0] }).unwrap();
        let r = env.step(&[0.0]).unwrap().reward;
        assert!((r + PI * PI).abs() < 1e-9, "{r}");
    }
}
