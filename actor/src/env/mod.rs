//! Environments. One trait, [`Env`]; each task in its own module with gymnasium's semantics.
//!
//! Every MuJoCo task reproduces gymnasium 1.4's `*-v4` class with default arguments (`ant-v3` is
//! `Ant-v4` with `use_contact_forces=True`) on the same MuJoCo build and model XML, so identical
//! states and actions give identical observations and rewards. The parity tests hold them to it.

/// `snapshot` and `restore` for an env whose whole future is its `state()`, its `elapsed`
/// counter and its reset `rng` (fields of those names; no solver warm start to keep).
macro_rules! snapshot_by_state {
    () => {
        fn snapshot(&self) -> $crate::env::EnvSnapshot {
            $crate::env::EnvSnapshot {
                state: self.state(),
                warmstart: Vec::new(),
                elapsed: self.elapsed,
                rng: self.rng.clone(),
                frames: Vec::new(),
            }
        }

        fn restore(&mut self, s: &$crate::env::EnvSnapshot) -> Result<(), $crate::env::EnvError> {
            self.set_state(&s.state)?;
            self.elapsed = s.elapsed;
            self.rng = s.rng.clone();
            Ok(())
        }
    };
}

mod ant;
pub mod frame_stack;
pub mod gym;
mod half_cheetah;
mod hopper;
pub mod lane_change;
pub(crate) mod mujoco;
mod numpy;
pub mod options;
mod pendulum;
mod planar;
mod reacher;
pub mod svl;
pub mod table3;
mod walker2d;

use proto::{BoxSpace, EnvSpec};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

pub use options::{EnvConfig, EnvOption};
pub use pendulum::Pendulum;

/// One built-in env: its command-line name, how it is built from its options, and its bare
/// MuJoCo simulation with its frame skip (for `actor bench`'s raw `mj_step` speed), if any.
struct Registered {
    name: &'static str,
    build: fn(&'static str, &EnvConfig) -> Result<Box<dyn Env>, EnvError>,
    raw_sim: fn() -> Result<Option<(mujoco::Sim, usize)>, EnvError>,
}

fn mujoco_env<T: mujoco::Task>(name: &'static str, config: &EnvConfig) -> Result<Box<dyn Env>, EnvError> {
    config.expect_none(name)?;
    Ok(Box::new(mujoco::MujocoEnv::<T>::new()?))
}

fn mujoco_sim<T: mujoco::Task>() -> Result<Option<(mujoco::Sim, usize)>, EnvError> {
    Ok(Some((mujoco::Sim::load(T::ID, T::XML, false)?, T::FRAME_SKIP)))
}

fn no_sim() -> Result<Option<(mujoco::Sim, usize)>, EnvError> {
    Ok(None)
}

fn pendulum_env(name: &'static str, config: &EnvConfig) -> Result<Box<dyn Env>, EnvError> {
    config.expect_none(name)?;
    Ok(Box::new(Pendulum::new()))
}

fn lane_change_env(_: &'static str, config: &EnvConfig) -> Result<Box<dyn Env>, EnvError> {
    Ok(Box::new(lane_change::LaneChange::from_config(config)?))
}

fn svl_env(_: &'static str, config: &EnvConfig) -> Result<Box<dyn Env>, EnvError> {
    Ok(Box::new(svl::SvlEnv::new(svl::SvlOptions::parse(config)?)))
}

/// Every built-in env, the one list of them (`gym:ID` envs are built from their prefix).
const REGISTRY: [Registered; 8] = [
    Registered { name: "hopper-v3", build: mujoco_env::<hopper::Hopper>, raw_sim: mujoco_sim::<hopper::Hopper> },
    Registered {
        name: "halfcheetah-v3",
        build: mujoco_env::<half_cheetah::HalfCheetah>,
        raw_sim: mujoco_sim::<half_cheetah::HalfCheetah>,
    },
    Registered { name: "walker2d-v3", build: mujoco_env::<walker2d::Walker2d>, raw_sim: mujoco_sim::<walker2d::Walker2d> },
    Registered { name: "ant-v3", build: mujoco_env::<ant::Ant>, raw_sim: mujoco_sim::<ant::Ant> },
    Registered { name: "reacher-v2", build: mujoco_env::<reacher::Reacher>, raw_sim: mujoco_sim::<reacher::Reacher> },
    Registered { name: "pendulum-v1", build: pendulum_env, raw_sim: no_sim },
    Registered { name: "lane-change-v0", build: lane_change_env, raw_sim: no_sim },
    Registered { name: svl::ID, build: svl_env, raw_sim: no_sim },
];

/// The names accepted on the command line.
pub const ENV_NAMES: [&str; REGISTRY.len()] = {
    let mut names = [""; REGISTRY.len()];
    let mut i = 0;
    while i < names.len() {
        names[i] = REGISTRY[i].name;
        i += 1;
    }
    names
};

fn registered(name: &str) -> Result<&'static Registered, EnvError> {
    REGISTRY.iter().find(|r| r.name == name).ok_or_else(|| EnvError::UnknownEnv { name: name.to_string() })
}

/// The RNG behind reset noise. Pcg64 is small, fast, and its state serialises for checkpoints.
pub type EnvRng = rand_pcg::Pcg64;

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("unknown environment '{name}'; valid names: {}, or gym:ID for a Python gymnasium env", ENV_NAMES.join(", "))]
    UnknownEnv { name: String },
    #[error("{env}: action has {got} values, expected {expected}")]
    ActionLength { env: &'static str, got: usize, expected: usize },
    #[error("{env}: action[{index}] is {value}; actions must be finite")]
    ActionNotFinite { env: &'static str, index: usize, value: f64 },
    #[error("{env}: state field '{field}' has {got} values, expected {expected}")]
    StateLength { env: &'static str, field: &'static str, got: usize, expected: usize },
    #[error("{env}: state field '{field}'[{index}] is {value}; state values must be finite")]
    StateNotFinite { env: &'static str, field: &'static str, index: usize, value: f64 },
    #[error("MuJoCo library reports version {got}, this build needs {expected}: run `scripts/setup-deps.sh`")]
    MujocoVersion { got: u32, expected: u32 },
    #[error("{env}: MuJoCo could not load the model: {message}")]
    Model { env: &'static str, message: String },
    #[error("{env}: --env-config {key}: {message}")]
    Option { env: &'static str, key: String, message: String },
    #[error("{env}: the saved episode in progress does not fit: {what}")]
    Saved { env: String, what: String },
    #[error(transparent)]
    Simulator(#[from] svl::SvlError),
    #[error("{env}: {message}")]
    Bridge { env: String, message: String, transient: bool },
}

impl EnvError {
    /// The env's simulator went away or stopped answering: resetting (which reconnects) may
    /// continue the run, where every other error would only repeat.
    pub fn is_transient(&self) -> bool {
        match self {
            EnvError::Simulator(e) => e.is_transient(),
            EnvError::Bridge { transient, .. } => *transient,
            _ => false,
        }
    }
}

/// The full physics state that determines the future: joint positions and velocities.
/// Reacher's goal is part of `qpos` (its last two entries), as in MuJoCo's model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhysicsState {
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
}

/// Everything a checkpoint needs to continue an episode where it stopped.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EnvSnapshot {
    pub state: PhysicsState,
    /// MuJoCo's constraint-solver warm start (`qacc_warmstart`); empty for pendulum.
    pub warmstart: Vec<f64>,
    pub elapsed: u32,
    pub rng: EnvRng,
    /// A frame-stacked env's past pictures (its whole observation); empty otherwise.
    #[serde(default)]
    pub frames: Vec<f64>,
}

/// What one step returns. Borrowed from the environment so that stepping allocates nothing.
#[derive(Debug)]
pub struct Step<'a> {
    pub obs: &'a [f64],
    pub reward: f64,
    /// The task ended (fell over): bootstrapping must stop here.
    pub terminated: bool,
    /// The time limit cut the episode: the value of `obs` still counts.
    pub truncated: bool,
    /// Reward components and other diagnostics, by name.
    pub info: &'a [(&'static str, f64)],
}

impl Step<'_> {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

pub trait Env: Send {
    fn spec(&self) -> &EnvSpec;

    /// Starts an episode. `Some(seed)` reseeds the reset-noise RNG (as gymnasium's `reset(seed=)`),
    /// `None` continues it. Only an env behind a simulator process can fail here.
    fn reset(&mut self, seed: Option<u64>) -> Result<&[f64], EnvError>;

    /// Advances one step. Actions outside the bounds are accepted (MuJoCo clamps controls,
    /// the cost uses the raw action, as gymnasium does); wrong length or non-finite values are errors.
    fn step(&mut self, action: &[f64]) -> Result<Step<'_>, EnvError>;

    /// The current physics state.
    fn state(&self) -> PhysicsState;

    /// Puts the physics in `state`, restarts the time limit, and returns the observation there.
    fn set_state(&mut self, state: &PhysicsState) -> Result<&[f64], EnvError>;

    /// Steps taken since the last reset or `set_state`.
    fn elapsed_steps(&self) -> u32;

    /// State, solver warm start, time-limit counter and reset RNG.
    fn snapshot(&self) -> EnvSnapshot;

    /// Continues from `snapshot`. Observations that read positions MuJoCo derives during a step
    /// (reacher's fingertip, ant's contact forces) are recomputed here, so for those two tasks
    /// the first step after a restore can differ from the uninterrupted run at round-off level.
    fn restore(&mut self, snapshot: &EnvSnapshot) -> Result<(), EnvError>;

    /// The task's scripted expert, where it has one: the action it takes now (it may read the
    /// full state, not just the observation).
    fn scripted_action(&self) -> Option<Vec<f64>> {
        None
    }

    /// Its simulator serves one client, so no second instance (for evaluation) can run beside
    /// this one: evaluation then borrows this instance.
    fn exclusive(&self) -> bool {
        false
    }

    /// The observation is a picture, `height × width × channels` values in 0–255, channels
    /// last: learners put an image encoder in front of their networks, and replays store it
    /// as bytes.
    fn picture(&self) -> Option<Picture> {
        None
    }
}

/// The shape of a picture observation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Picture {
    pub height: usize,
    pub width: usize,
    /// All of a pixel's values: `frames` pictures' channels, one after the other.
    pub channels: usize,
    /// Pictures stacked in the channels (`frame_stack=K`: K), each `channels / frames` wide.
    pub frames: usize,
}

/// Builds an environment by its command-line name, with no options.
pub fn make(name: &str) -> Result<Box<dyn Env>, EnvError> {
    make_with(name, &EnvConfig::default())
}

/// Checks the name and the options without building the env, which for the SVL Simulator
/// would connect to it.
pub fn check(name: &str, config: &EnvConfig) -> Result<(), EnvError> {
    match name {
        svl::ID => svl::SvlOptions::parse(config).map(drop),
        _ if name.starts_with(gym::PREFIX) => gym::GymOptions::parse(name, config).map(drop),
        _ => make_with(name, config).map(drop),
    }
}

/// Builds an environment by its command-line name with its `--env-config` options.
pub fn make_with(name: &str, config: &EnvConfig) -> Result<Box<dyn Env>, EnvError> {
    if name.starts_with(gym::PREFIX) {
        return Ok(Box::new(gym::GymEnv::new(gym::GymOptions::parse(name, config)?)?));
    }
    let entry = registered(name)?;
    let known = entry.name;
    // The simulator's options are its own (it renders and stacks nothing here).
    if known == svl::ID {
        return (entry.build)(known, config);
    }
    // Any picture env stacks frames; the option is the wrapper's, not the env's.
    let (stack, config) = config.without("frame_stack");
    if let Some(k) = stack {
        let k = k.parse::<usize>().map_err(|e| EnvError::Option {
            env: known,
            key: "frame_stack".into(),
            message: format!("'{k}': {e}"),
        })?;
        return Ok(Box::new(frame_stack::FrameStack::new(make_with(name, &config)?, k, known)?));
    }
    (entry.build)(known, &config)
}

/// The bare simulation behind a MuJoCo env and its frame skip, for measuring raw `mj_step` speed.
pub(crate) fn raw_sim(name: &str) -> Result<Option<(mujoco::Sim, usize)>, EnvError> {
    if name.starts_with(gym::PREFIX) {
        return Ok(None);
    }
    (registered(name)?.raw_sim)()
}

pub(crate) fn new_rng() -> EnvRng {
    EnvRng::seed_from_u64(0)
}

pub(crate) fn check_action(env: &'static str, action: &[f64], expected: usize) -> Result<(), EnvError> {
    if action.len() != expected {
        return Err(EnvError::ActionLength { env, got: action.len(), expected });
    }
    match action.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(EnvError::ActionNotFinite { env, index, value: action[index] }),
        None => Ok(()),
    }
}

pub(crate) fn check_state_field(env: &'static str, field: &'static str, values: &[f64], expected: usize) -> Result<(), EnvError> {
    if values.len() != expected {
        return Err(EnvError::StateLength { env, field, got: values.len(), expected });
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(EnvError::StateNotFinite { env, field, index, value: values[index] }),
        None => Ok(()),
    }
}

pub(crate) fn spec(id: &str, obs_dim: usize, action: BoxSpace, max_episode_steps: u32) -> EnvSpec {
    EnvSpec { id: id.to_string(), observation: BoxSpace::unbounded(obs_dim), action, max_episode_steps }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The envs that run in-process (the SVL one needs a simulator: `actor/tests/svl.rs`).
    fn native() -> impl Iterator<Item = &'static str> {
        ENV_NAMES.into_iter().filter(|&n| n != svl::ID)
    }

    #[test]
    fn unknown_name_lists_valid_names() {
        let err = make("hopper-v9").err().expect("must fail").to_string();
        for name in ENV_NAMES {
            assert!(err.contains(name), "{err}");
        }
        assert!(err.contains("hopper-v9"));
    }

    #[test]
    fn every_env_has_paper_dimensions() {
        // SPEC Table 1, plus pendulum and the driving task's vector observation.
        let dims = [(11, 3), (17, 6), (17, 6), (111, 8), (11, 2), (3, 1), (13, 2)];
        // A zip would quietly leave out an env added to the registry without its dimensions here.
        assert_eq!(native().count(), dims.len(), "every native env needs its dimensions here");
        for (name, (obs, act)) in native().zip(dims) {
            let mut env = make(name).expect(name);
            assert_eq!(env.spec().observation.dim(), obs, "{name}");
            assert_eq!(env.spec().action.dim(), act, "{name}");
            assert_eq!(env.reset(Some(1)).unwrap().len(), obs, "{name}");
            let zero = vec![0.0; act];
            let step = env.step(&zero).expect(name);
            assert_eq!(step.obs.len(), obs);
            assert!(step.reward.is_finite());
        }
    }

    #[test]
    fn env_options_are_checked_by_name_without_connecting() {
        let c = EnvConfig::from_options(&["url=ws://127.0.0.1:9/".parse().unwrap()]).unwrap();
        check(svl::ID, &c).unwrap();
        let err = check("hopper-v3", &c).unwrap_err().to_string();
        assert!(err.contains("hopper-v3") && err.contains("url") && err.contains("takes no"), "{err}");
        let err = check("hoper-v3", &EnvConfig::default()).unwrap_err().to_string();
        assert!(err.contains("lgsvl-shalun-v0"), "{err}");
    }

    #[test]
    fn bad_actions_are_errors_not_panics() {
        for name in native() {
            let mut env = make(name).unwrap();
            let n = env.spec().action.dim();
            env.reset(Some(0)).unwrap();
            let err = env.step(&vec![0.0; n + 1]).err().expect("wrong length must fail");
            assert!(matches!(err, EnvError::ActionLength { got, expected, .. } if got == n + 1 && expected == n));
            let mut a = vec![0.0; n];
            a[n - 1] = f64::NAN;
            assert!(matches!(env.step(&a), Err(EnvError::ActionNotFinite { index, .. }) if index == n - 1));
            a[n - 1] = f64::INFINITY;
            assert!(env.step(&a).is_err());
            // A rejected action must not have advanced the episode.
            assert_eq!(env.elapsed_steps(), 0, "{name}");
        }
    }

    #[test]
    fn same_seed_same_episode_and_set_state_round_trips() {
        for name in native() {
            let mut a = make(name).unwrap();
            let mut b = make(name).unwrap();
            assert_eq!(a.reset(Some(7)).unwrap(), b.reset(Some(7)).unwrap(), "{name}");
            let s = a.state();
            let act = vec![0.3; a.spec().action.dim()];
            let ra: Vec<f64> = a.step(&act).unwrap().obs.to_vec();
            let obs_b = b.set_state(&s).unwrap().to_vec();
            assert_eq!(obs_b.len(), a.spec().observation.dim());
            let rb: Vec<f64> = b.step(&act).unwrap().obs.to_vec();
            assert_eq!(ra, rb, "{name}");
            // A different seed gives a different start.
            let s7 = a.reset(Some(7)).unwrap().to_vec();
            assert_ne!(s7, a.reset(Some(8)).unwrap().to_vec(), "{name}");
        }
    }

    #[test]
    fn bad_state_names_the_field() {
        let mut env = make("hopper-v3").unwrap();
        let mut s = env.state();
        s.qvel.pop();
        let err = env.set_state(&s).err().unwrap();
        assert!(matches!(err, EnvError::StateLength { field: "qvel", got: 5, expected: 6, .. }), "{err}");
        let mut s = env.state();
        s.qpos[2] = f64::NAN;
        assert!(matches!(env.set_state(&s), Err(EnvError::StateNotFinite { field: "qpos", index: 2, .. })));
    }

    #[test]
    fn restore_continues_the_episode() {
        for name in ["hopper-v3", "pendulum-v1", "lane-change-v0"] {
            let mut a = make(name).unwrap();
            a.reset(Some(5)).unwrap();
            let act = vec![0.2; a.spec().action.dim()];
            for _ in 0..10 {
                a.step(&act).unwrap();
            }
            let snap = a.snapshot();
            let mut b = make(name).unwrap();
            b.restore(&snap).unwrap();
            assert_eq!(b.elapsed_steps(), 10);
            for _ in 0..20 {
                let sa = a.step(&act).unwrap();
                let (oa, ra) = (sa.obs.to_vec(), sa.reward);
                let sb = b.step(&act).unwrap();
                assert_eq!((oa.as_slice(), ra), (sb.obs, sb.reward), "{name}");
            }
            assert_eq!(a.reset(None).unwrap(), b.reset(None).unwrap(), "{name}: reset RNG restored");
        }
    }

    #[test]
    fn time_limit_truncates() {
        let mut env = make("reacher-v2").unwrap();
        env.reset(Some(3)).unwrap();
        for t in 1..=50 {
            let step = env.step(&[0.0, 0.0]).unwrap();
            assert_eq!(step.truncated, t == 50, "step {t}");
            assert!(!step.terminated);
        }
    }
}
