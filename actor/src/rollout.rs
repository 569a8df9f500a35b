//! One step of a set of envs with the [`Explorer`]'s actions: the loop body the synchronous
//! trainer and the distributed actor share, so that they produce the same transitions.

use anyhow::Context;
use proto::Transition;
use proto::cluster::ClusterModel;
use proto::nets::{Critics, TanhGaussian};

use crate::collect::{Collector, EpisodeEnd};
use crate::env::Env;
use crate::explore::{Decision, Explorer};
use crate::select::SelectConfig;

/// What one step of every env gave.
#[derive(Debug, Default)]
pub struct Stepped {
    /// One per env, except those whose simulator went away (their episode was lost).
    pub transitions: Vec<Transition>,
    /// The episodes that ended with this step.
    pub episodes: Vec<EpisodeEnd>,
    /// How each env's action was chosen.
    pub decisions: Vec<Decision>,
    /// Envs restarted after losing their simulator.
    pub restarts: usize,
    /// Seconds spent choosing the actions (the policy and the selection, not the envs).
    pub act_s: f64,
}

pub struct Rollout {
    collectors: Vec<Collector>,
    explorer: Explorer,
}

impl Rollout {
    /// `envs` envs from `make`, env `i` of actor `id` first reset with seed `seed + 7919·id + i`
    /// (actor 0's first env: the run's seed, as in the synchronous trainer).
    pub fn new(
        mut make: impl FnMut() -> anyhow::Result<Box<dyn Env>>,
        envs: usize,
        seed: u64,
        id: u32,
        select: SelectConfig,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(envs > 0, "at least one env is needed");
        let mut collectors = Vec::with_capacity(envs);
        for i in 0..envs {
            let env_seed = seed.wrapping_add(7919 * id as u64 + i as u64);
            let env = make()?;
            let id = env.spec().id.clone();
            collectors.push(Collector::new(env, env_seed).with_context(|| format!("starting {id}"))?);
        }
        Ok(Self { collectors, explorer: Explorer::new(select, seed, id) })
    }

    /// A rollout continuing from saved collectors and streams.
    pub fn from_parts(collectors: Vec<Collector>, explorer: Explorer) -> Self {
        Self { collectors, explorer }
    }

    pub fn collectors(&self) -> &[Collector] {
        &self.collectors
    }

    pub fn collectors_mut(&mut self) -> &mut [Collector] {
        &mut self.collectors
    }

    pub fn explorer(&self) -> &Explorer {
        &self.explorer
    }

    /// The envs' current observations, row after row.
    pub fn observations(&self) -> Vec<f32> {
        self.collectors.iter().flat_map(|c| c.obs().iter().copied()).collect()
    }

    /// Chooses an action for every env and steps it ([`Explorer::act`] for the arguments).
    pub fn step(
        &mut self,
        policy: Option<&TanhGaussian>,
        model: Option<&ClusterModel>,
        critic: Option<&Critics>,
        embed: Option<&proto::nets::Encoder>,
    ) -> anyhow::Result<Stepped> {
        let obs = self.observations();
        let envs: Vec<&dyn Env> = self.collectors.iter().map(|c| c.env()).collect();
        let clock = std::time::Instant::now();
        let (actions, decisions) = self.explorer.act(&envs, &obs, policy, model, critic, embed)?;
        let act_dim = actions.len() / self.collectors.len();
        let mut out = Stepped { decisions, act_s: clock.elapsed().as_secs_f64(), ..Stepped::default() };
        for (c, a) in self.collectors.iter_mut().zip(actions.chunks_exact(act_dim.max(1))) {
            // The env's name is only formatted on an error: this runs every step.
            let stepped = c.step_or_restart(a);
            match stepped.map_err(|e| anyhow::Error::new(e).context(format!("stepping {}", c.env().spec().id)))? {
                Some((t, end)) => {
                    out.transitions.push(t);
                    out.episodes.extend(end);
                }
                None => out.restarts += 1,
            }
        }
        Ok(out)
    }
}
