//! The env side of the training loop: step with a chosen action, hand back a transition, reset
//! at episode ends. The same collector serves the synchronous trainer and the distributed actor.

use proto::Transition;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::env::{Env, EnvError, EnvSnapshot};

/// A finished episode.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeEnd {
    pub episode_return: f64,
    pub length: u32,
}

/// What a checkpoint keeps of a collector mid-episode.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CollectorState {
    pub env: EnvSnapshot,
    pub obs: Vec<f32>,
    pub episode_return: f64,
    pub episode_len: u32,
    pub episodes: u64,
}

pub struct Collector {
    env: Box<dyn Env>,
    obs: Vec<f32>,
    episode_return: f64,
    episode_len: u32,
    episodes: u64,
}

impl Collector {
    /// Starts the first episode from `reset(Some(seed))`.
    pub fn new(mut env: Box<dyn Env>, seed: u64) -> Result<Self, EnvError> {
        let obs = env.reset(Some(seed))?.iter().map(|&v| v as f32).collect();
        Ok(Self { env, obs, episode_return: 0.0, episode_len: 0, episodes: 0 })
    }

    /// [`Collector::step`], except that a transient env error ([`EnvError::is_transient`]: its
    /// simulator went away) loses the episode in progress instead of the run: `None`, and a new
    /// episode has started (its reset reconnects with backoff and fails for good only after its
    /// retries). The transitions already handed out stay valid; the lost episode is not counted.
    pub fn step_or_restart(&mut self, action: &[f32]) -> Result<Option<(Transition, Option<EpisodeEnd>)>, EnvError> {
        match self.step(action) {
            Ok(out) => Ok(Some(out)),
            Err(e) if e.is_transient() => {
                tracing::warn!(env = %self.env.spec().id, error = %e, "episode lost; reconnecting");
                self.restart()?;
                Ok(None)
            }
            Err(e) => Err(e),
        }
    }

    /// Drops the episode in progress and starts a new one.
    pub fn restart(&mut self) -> Result<(), EnvError> {
        self.obs = self.env.reset(None)?.iter().map(|&v| v as f32).collect();
        self.episode_return = 0.0;
        self.episode_len = 0;
        Ok(())
    }

    pub fn env(&self) -> &dyn Env {
        self.env.as_ref()
    }

    /// Runs `f` on this env (an evaluation where the env is [`Env::exclusive`]), then starts
    /// a new training episode: the one in progress is cut, its transitions stay valid.
    pub fn borrow_env<T>(&mut self, f: impl FnOnce(&mut dyn Env) -> T) -> Result<T, EnvError> {
        let out = f(self.env.as_mut());
        self.restart()?;
        Ok(out)
    }

    /// The observation the next action answers.
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// Applies `action`, returns the transition and, at an episode end, the episode's return
    /// (the env is then already reset for the next one).
    pub fn step(&mut self, action: &[f32]) -> Result<(Transition, Option<EpisodeEnd>), EnvError> {
        let a64: Vec<f64> = action.iter().map(|&v| v as f64).collect();
        let step = self.env.step(&a64)?;
        let next_obs: Vec<f32> = step.obs.iter().map(|&v| v as f32).collect();
        let (reward, terminated, truncated) = (step.reward, step.terminated, step.truncated);
        self.episode_return += reward;
        self.episode_len = self.episode_len.saturating_add(1);
        let obs = std::mem::replace(&mut self.obs, next_obs.clone());
        let transition = Transition { obs, action: action.to_vec(), reward: reward as f32, next_obs, terminated, truncated };
        let end = if terminated || truncated {
            let end = EpisodeEnd { episode_return: self.episode_return, length: self.episode_len };
            self.obs = self.env.reset(None)?.iter().map(|&v| v as f32).collect();
            self.episode_return = 0.0;
            self.episode_len = 0;
            self.episodes += 1;
            Some(end)
        } else {
            None
        };
        Ok((transition, end))
    }

    pub fn save(&self) -> CollectorState {
        CollectorState {
            env: self.env.snapshot(),
            obs: self.obs.clone(),
            episode_return: self.episode_return,
            episode_len: self.episode_len,
            episodes: self.episodes,
        }
    }

    pub fn restore(&mut self, s: &CollectorState) -> Result<(), EnvError> {
        // Checked here, not at the next step: a wrong-sized observation would reach the policy.
        let want = self.env.spec().observation.dim();
        if s.obs.len() != want || s.obs.iter().any(|v| !v.is_finite()) || !s.episode_return.is_finite() {
            let what =
                format!("obs has {} values (expected {want}), finite: {}", s.obs.len(), s.obs.iter().all(|v| v.is_finite()));
            return Err(EnvError::Saved { env: self.env.spec().id.clone(), what });
        }
        self.env.restore(&s.env)?;
        self.obs = s.obs.clone();
        self.episode_return = s.episode_return;
        self.episode_len = s.episode_len;
        self.episodes = s.episodes;
        Ok(())
    }
}

/// A uniform random action inside the bounds: the warm-up before learning starts.
pub fn uniform_action(env: &dyn Env, rng: &mut impl Rng) -> Vec<f32> {
    let space = &env.spec().action;
    space.low().iter().zip(space.high()).map(|(&l, &h)| rng.random_range(l..=h) as f32).collect()
}
