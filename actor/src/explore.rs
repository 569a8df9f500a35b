//! How a collector picks its actions, with the random streams it draws from: uniform actions
//! while there is no policy to act with, then a policy sample, or selective sampling's choice
//! among policy samples ([`crate::select`]). The synchronous trainer and the distributed actor
//! both act through [`Explorer`], so from the same weights and seeds they make the same choices.

use std::borrow::Cow;

use proto::cluster::ClusterModel;
use proto::nets::{Critics, Encoder, TanhGaussian};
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
        critic: Option<&Critics>,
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
            let mut cands = Cow::Borrowed(&candidates[i * m * a..(i + 1) * m * a]);
            if let Some(model) = model.filter(|_| self.cfg.proposals > 0) {
                // A model's actions are stepped as they are, so they are held to the env's box.
                let space = &envs[i].spec().action;
                let proposed = model.propose(state, self.cfg.proposals);
                cands.to_mut().extend(proposed.chunks_exact(a).flat_map(|p| {
                    p.iter().zip(space.low().iter().zip(space.high())).map(|(&v, (&l, &h))| v.clamp(l as f32, h as f32))
                }));
            }
            let n_cands = cands.len() / a;
            let q = match mode {
                Exploration::ArgmaxQ => {
                    // The critics read what the policy reads: a picture's features.
                    let base = policy.features(row.to_vec(), 1);
                    let rows: Vec<f32> = (0..n_cands).flat_map(|_| base.iter().copied()).collect();
                    Some(critic.ok_or(NeedsCritic)?.value(&rows, &cands, n_cands))
                }
                _ => None,
            };
            let mut choice = choose(&self.cfg, state, &cands, a, model, q.as_deref(), &mut self.select_rng);
            choice.proposed = choice.index >= m;
            actions.extend_from_slice(&cands[choice.index * a..(choice.index + 1) * a]);
            decisions.push(Decision::Chosen(choice));
        }
        Ok((actions, decisions))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::cluster::Proposals;
    use proto::nets::NetSpec;

    /// An expert who always pushed the pendulum's torque to 5 (clamped to the box's 2).
    fn expert_model(obs_dim: usize) -> ClusterModel {
        let n = 8;
        ClusterModel {
            version: 1,
            env_steps: 0,
            obs_dim,
            act_dim: 1,
            scaler: None,
            centroids: vec![0.0; obs_dim + 1],
            values: vec![0.0],
            expert_fraction_top5: 1.0,
            eta_std: 0.0,
            build_s: 0.25,
            neighbours: None,
            proposals: Some(Proposals { states: (0..n * obs_dim).map(|i| i as f32 * 0.1).collect(), actions: vec![5.0; n] }),
            encoder_version: None,
        }
    }

    /// The exploration half of IBRL: the critic picks between the policy's one sample and the
    /// expert's nearest action, and the diagnostics know which it took.
    #[test]
    fn the_critic_chooses_between_the_policy_and_the_expert_proposal() {
        let env = crate::env::make("pendulum-v1").unwrap();
        let spec = NetSpec::for_env(env.spec(), vec![16, 16], Default::default());
        let mut init = stream(7, 0);
        let policy = TanhGaussian::init(&spec, &mut init).unwrap();
        let critic = Critics::init(&spec, &mut init).unwrap();
        let model = expert_model(spec.obs_dim);
        let cfg = SelectConfig { mode: Exploration::ArgmaxQ, candidates: 1, proposals: 1, ..SelectConfig::default() };
        let mut explorer = Explorer::new(cfg, 3, 0);
        let mut twin = explorer.clone();
        let mut state = stream(9, 1);
        let (mut proposed, n) = (0, 200);
        for _ in 0..n {
            let obs: Vec<f32> = (0..spec.obs_dim).map(|_| rand::Rng::random_range(&mut state, -1.0f32..1.0)).collect();
            // The same draw the explorer makes, to know what the policy offered.
            let sample = policy.sample_repeated(&obs, 1, &mut twin.explore_rng);
            let (action, decisions) =
                explorer.act(&[env.as_ref()], &obs, Some(&policy), Some(&model), Some(&critic), None).unwrap();
            let q = critic.value(&[obs.clone(), obs.clone()].concat(), &[sample[0], 2.0], 2);
            let Decision::Chosen(choice) = &decisions[0] else { panic!("{decisions:?}") };
            assert_eq!(choice.proposed, q[1] > q[0], "q {q:?}, chose {action:?}");
            assert_eq!(action[0], if choice.proposed { 2.0 } else { sample[0] }, "a proposal is held to the box");
            proposed += usize::from(choice.proposed);
        }
        assert!(proposed > 0 && proposed < n, "a random critic takes either sometimes: {proposed}/{n}");
        // No model yet (before the first rebuild): the policy's sample alone.
        let (_, decisions) = explorer.act(&[env.as_ref()], &[0.0; 3], Some(&policy), None, Some(&critic), None).unwrap();
        assert!(matches!(&decisions[0], Decision::Chosen(c) if !c.proposed && c.index == 0));
    }
}
