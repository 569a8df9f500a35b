//! How a collector picks its actions, with the random streams it draws from: uniform actions
//! while there is no policy to act with, then a policy sample, or selective sampling's choice
//! among policy samples ([`crate::select`]). The synchronous trainer and the distributed actor
//! both act through [`Explorer`], so from the same weights and seeds they make the same choices.

use proto::cluster::ClusterModel;
use proto::nets::{Encoder, TanhGaussian, TwinQ};
use rand::SeedableRng;

use crate::collect::uniform_action;
use crate::env::Env;
use crate::select::{Choice, Exploration, SelectConfig, choose};

pub type Rng64 = rand_pcg::Pcg64;

/// The independent stream `stream` of run `seed`.
pub fn stream(seed: u64, stream: u64) -> Rng64 {
    Rng64::seed_from_u64(seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

/// Warm-up actions and policy samples (the candidates too).
pub const STREAM_EXPLORE: u64 = 2;
/// Selective sampling's draws among the candidates.
pub const STREAM_SELECT: u64 = 6;

/// The seed actor `id` of a run seeded `seed` derives its streams from. Actor 0 uses the run's
/// own seed, so that one actor reproduces the synchronous trainer's data exactly.
pub fn actor_seed(seed: u64, id: u32) -> u64 {
    // An odd constant other than the streams' one, so actor and stream offsets never cancel.
    seed.wrapping_add((id as u64).wrapping_mul(0xD1B5_4A32_D192_ED03))
}

/// What a step's choice did, for the diagnostics.
#[derive(Clone, Debug, PartialEq)]
pub enum Decision {
    /// Uniform over the action space: no policy yet.
    Uniform,
    /// One policy sample: plain SAC, or a guided mode with no model to guide it (`fallback`).
    Sample { fallback: bool },
    /// A choice among policy samples.
    Chosen(Choice),
}

/// Asked for the critic-scored mode without a critic to score with.
#[derive(Debug, thiserror::Error)]
#[error("--exploration argmax-q needs the critic, which only the learner holds; use softmax, argmax-group or sac")]
pub struct NeedsCritic;

#[derive(Clone, Debug)]
pub struct Explorer {
    cfg: SelectConfig,
    explore_rng: Rng64,
    select_rng: Rng64,
}

impl Explorer {
    /// The streams of actor `id` of run `seed` ([`actor_seed`]).
    pub fn new(cfg: SelectConfig, seed: u64, id: u32) -> Self {
        let s = actor_seed(seed, id);
        Self { cfg, explore_rng: stream(s, STREAM_EXPLORE), select_rng: stream(s, STREAM_SELECT) }
    }

    /// An explorer continuing from saved streams.
    pub fn resume(cfg: SelectConfig, explore_rng: Rng64, select_rng: Rng64) -> Self {
        Self { cfg, explore_rng, select_rng }
    }

    pub fn config(&self) -> &SelectConfig {
        &self.cfg
    }

    /// The streams' states, `(explore, select)`, for a checkpoint.
    pub fn streams(&self) -> (&Rng64, &Rng64) {
        (&self.explore_rng, &self.select_rng)
    }

    /// One action per env, each `act_dim` long, for the envs' observations `obs` (row after
    /// row). `policy: None` acts uniformly; `critic` is needed only by arg-max-Q. `embed` is
    /// the encoder a picture model's clusters were built with: candidates are classified with
    /// its features of the observation.
    pub fn act(
        &mut self,
        envs: &[&dyn Env],
        obs: &[f32],
        policy: Option<&TanhGaussian>,
        model: Option<&ClusterModel>,
        critic: Option<&TwinQ>,
        embed: Option<&Encoder>,
    ) -> Result<(Vec<f32>, Vec<Decision>), NeedsCritic> {
        let n = envs.len();
        let Some(policy) = policy else {
            let actions = envs.iter().flat_map(|e| uniform_action(*e, &mut self.explore_rng)).collect();
            return Ok((actions, vec![Decision::Uniform; n]));
        };
        let mode = self.cfg.mode;
        let guided = mode == Exploration::ArgmaxQ || (mode.uses_clusters() && model.is_some());
        if !guided {
            let fallback = mode.uses_clusters();
            return Ok((policy.sample(obs.to_vec(), n, &mut self.explore_rng), vec![Decision::Sample { fallback }; n]));
        }
        let (a, o, m) = (policy.act_dim(), policy.obs_dim(), self.cfg.candidates);
        // Every env's candidates in one pass of the policy.
        let candidates = policy.sample_repeated(obs, m, &mut self.explore_rng);
        let embedded = embed.map(|e| e.encode(obs, n));
        let mut actions = Vec::with_capacity(n * a);
        let mut decisions = Vec::with_capacity(n);
        for (i, row) in obs.chunks_exact(o).enumerate() {
            let f = embedded.as_ref().map(|e| e.len() / n.max(1));
            let state = match (&embedded, f) {
                (Some(e), Some(f)) => &e[i * f..(i + 1) * f],
                _ => row,
            };
            let cands = &candidates[i * m * a..(i + 1) * m * a];
            let q = match mode {
                Exploration::ArgmaxQ => {
                    // The critics read what the policy reads: a picture's features.
                    let base = policy.features(row.to_vec(), 1);
                    let rows: Vec<f32> = (0..m).flat_map(|_| base.iter().copied()).collect();
                    Some(critic.ok_or(NeedsCritic)?.q_min(&rows, cands, m))
                }
                _ => None,
            };
            let choice = choose(&self.cfg, state, cands, a, model, q.as_deref(), &mut self.select_rng);
            actions.extend_from_slice(&cands[choice.index * a..(choice.index + 1) * a]);
            decisions.push(Decision::Chosen(choice));
        }
        Ok((actions, decisions))
    }
}
