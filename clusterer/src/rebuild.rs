//! The rebuild driver: when a cluster model is due, and the draw → value → build sequence that
//! makes one. The synchronous trainer and the clusterer service both run their rebuilds through
//! [`Rebuilder`]; they differ only in where the experience comes from and how η is computed.

use std::num::NonZeroU64;

use proto::cluster::ClusterModel;
use rand::Rng;

use crate::build::{self, BuildStats, ClusterConfig, Members, Pool};

/// Env steps at which a model is built: the first at `first`, then at every multiple of `every`.
///
/// The schedule is a function of the step alone, so a resumed run rebuilds where the
/// uninterrupted one would have, with nothing extra in the checkpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Schedule {
    pub first: u64,
    pub every: NonZeroU64,
}

impl Schedule {
    /// The first step ≥ `step` at which a model is due.
    pub fn next_at_or_after(&self, step: u64) -> u64 {
        if step <= self.first {
            return self.first;
        }
        step.div_ceil(self.every.get()).saturating_mul(self.every.get())
    }
}

/// What went wrong in a rebuild: the draw, the η the caller computed, or the build.
#[derive(Debug, thiserror::Error)]
pub enum RebuildError {
    #[error(transparent)]
    Build(#[from] build::BuildError),
    #[error("computing the members' assessment values: {0:#}")]
    Eta(anyhow::Error),
}

/// One model's worth of results.
pub struct Rebuilt {
    pub model: ClusterModel,
    pub stats: BuildStats,
}

/// Owns the buffer configuration, the schedule, the model version and the rebuilds' RNG.
pub struct Rebuilder<R> {
    cfg: ClusterConfig,
    schedule: Schedule,
    /// Models need at least this many experience items (the clusterer waits for its on-policy
    /// window; the trainer only for a non-empty replay).
    min_items: usize,
    next: u64,
    version: u64,
    rng: R,
}

impl<R: Rng> Rebuilder<R> {
    /// A driver that is at `step` with `version` models built so far (0, 0 for a new run).
    pub fn new(cfg: ClusterConfig, schedule: Schedule, min_items: usize, step: u64, version: u64, rng: R) -> Self {
        let next = schedule.next_at_or_after(step);
        Self { cfg, schedule, min_items: min_items.max(1), next, version, rng }
    }

    /// Models built so far (the version of the latest).
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The rebuilds' RNG, for checkpoints and for η computations that sample.
    pub fn rng(&self) -> &R {
        &self.rng
    }

    /// Whether a model is due at env step `step` with `items` experience items at hand.
    pub fn due(&self, step: u64, items: usize) -> bool {
        step >= self.next && items >= self.min_items
    }

    /// Draws the buffer from `pool` (and `expert`), values its members with `eta` (which may
    /// also rewrite their rows, e.g. pictures into their embedding: the model's observation
    /// part is then whatever `members.dim - act_dim` it leaves), and builds the model of the
    /// next version, as of env step `step`.
    pub fn rebuild(
        &mut self,
        step: u64,
        dims: (usize, usize),
        pool: &dyn Pool,
        expert: Option<&dyn Pool>,
        eta: impl FnOnce(&mut Members, &mut R) -> anyhow::Result<Vec<f32>>,
    ) -> Result<Rebuilt, RebuildError> {
        let (obs_dim, act_dim) = dims;
        let mut members = build::draw(&self.cfg, obs_dim + act_dim, pool, expert, &mut self.rng)?;
        let values = eta(&mut members, &mut self.rng).map_err(RebuildError::Eta)?;
        let features = members.dim.saturating_sub(act_dim);
        let (model, stats) = build::build(&self.cfg, &members, &values, features, self.version + 1, step, &mut self.rng)?;
        self.version = self.version.saturating_add(1);
        self.next = self.schedule.next_at_or_after(step + 1);
        Ok(Rebuilt { model, stats })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn the_schedule_starts_at_first_then_follows_multiples_of_every() {
        let s = Schedule { first: 1500, every: NonZeroU64::new(1000).unwrap() };
        assert_eq!(s.next_at_or_after(0), 1500);
        assert_eq!(s.next_at_or_after(1500), 1500);
        assert_eq!(s.next_at_or_after(1501), 2000);
        assert_eq!(s.next_at_or_after(2000), 2000);
        assert_eq!(s.next_at_or_after(2001), 3000);
    }

    #[test]
    fn a_rebuild_numbers_its_model_and_moves_the_schedule_on() {
        let cfg = ClusterConfig {
            size: 64,
            ratio: "110".parse().unwrap(),
            on_policy_degree: 32,
            count: crate::linkage::ClusterCount::Fixed { n: 4 },
            ..ClusterConfig::default()
        };
        let transitions: Vec<proto::Transition> = (0..100)
            .map(|i| proto::Transition {
                obs: vec![i as f32, (i % 7) as f32],
                action: vec![0.5],
                reward: i as f32,
                next_obs: vec![0.0; 2],
                terminated: false,
                truncated: false,
            })
            .collect();
        let rows = crate::build::Rows::from_transitions(&transitions);
        let schedule = Schedule { first: 100, every: NonZeroU64::new(50).unwrap() };
        let mut r = Rebuilder::new(cfg, schedule, 32, 0, 0, rand_pcg::Pcg64::seed_from_u64(1));
        assert!(!r.due(99, 100));
        assert!(!r.due(100, 31), "too little experience");
        assert!(r.due(100, 100));
        let built = r.rebuild(100, (2, 1), &rows, None, |m, _| Ok(m.rewards.clone())).unwrap();
        assert_eq!((built.model.version, r.version()), (1, 1));
        assert!(!r.due(100, 100) && !r.due(149, 100) && r.due(150, 100));
        let err = r.rebuild(150, (2, 1), &rows, None, |_, _| Ok(vec![0.0; 3])).err().unwrap();
        assert!(err.to_string().contains("3 assessment values"), "{err}");
        assert_eq!(r.version(), 1, "a failed rebuild does not use up a version");
        let err = r.rebuild(150, (2, 1), &rows, None, |_, _| anyhow::bail!("critic is NaN")).err().unwrap();
        assert!(err.to_string().contains("critic is NaN"), "{err}");
    }
}
