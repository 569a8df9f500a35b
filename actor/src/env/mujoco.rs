//! The MuJoCo side shared by every physics task: loading, state, stepping. A task says what to
//! observe and reward; [`MujocoEnv`] does the bookkeeping gymnasium's `MujocoEnv` + `TimeLimit` do.

use mujoco_rs::mujoco_c::{mj_version, mjVERSION_HEADER};
use mujoco_rs::wrappers::mj_model::MjtObjBase;
use mujoco_rs::wrappers::{MjData, MjModel};
use proto::{BoxSpace, EnvSpec};
use rand::SeedableRng;

use super::{Env, EnvError, EnvRng, EnvSnapshot, PhysicsState, Step, check_action, check_state_field};

/// A loaded model and its data, with the few operations the tasks need.
pub(crate) struct Sim {
    data: MjData<Box<MjModel>>,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    /// Only tasks that read `cfrc_ext` (ant) pay for `mj_rnePostConstraint`; it changes nothing
    /// else in the state, so skipping it elsewhere keeps parity and saves ~5 % of a step.
    post_constraint: bool,
}

/// MuJoCo writes warnings to `MUJOCO_LOG.TXT` in the working directory unless told otherwise;
/// route them to `tracing` instead. Its one routine warning, the `settotalmass` deprecation in
/// gymnasium's ant.xml, goes to debug.
fn route_mujoco_log(message: &mujoco_rs::wrappers::mj_logging::MjLogMessage) {
    use mujoco_rs::wrappers::mj_logging::MjtLogLevel;
    let text = message.subject();
    let warning = matches!(message.level(), MjtLogLevel::mjLOG_WARNING | MjtLogLevel::mjLOG_ERROR);
    if warning && !text.contains("deprecated") {
        tracing::warn!(target: "mujoco", "{text}");
    } else {
        tracing::debug!(target: "mujoco", "{text}");
    }
}

impl Sim {
    pub(crate) fn load(env: &'static str, xml: &str, post_constraint: bool) -> Result<Self, EnvError> {
        // mujoco-rs asserts (panics) on a version mismatch; check first so the user gets the fix.
        // SAFETY: mj_version only reads a constant of the loaded library.
        let got = unsafe { mj_version() } as u32;
        if got != mjVERSION_HEADER {
            return Err(EnvError::MujocoVersion { got, expected: mjVERSION_HEADER });
        }
        static LOG_HOOK: std::sync::Once = std::sync::Once::new();
        // SAFETY: the first model load of the process runs this before any simulation exists,
        // and `Once` holds every other loading thread until it has finished.
        LOG_HOOK.call_once(|| unsafe { mujoco_rs::logging::set_log_handler(route_mujoco_log) });
        let model = MjModel::from_xml_string(xml).map_err(|e| EnvError::Model { env, message: e.to_string() })?;
        let data = MjData::try_new(Box::new(model)).map_err(|e| EnvError::Model { env, message: e.to_string() })?;
        let init_qpos = data.qpos().to_vec();
        let init_qvel = data.qvel().to_vec();
        Ok(Self { data, init_qpos, init_qvel, post_constraint })
    }

    pub(crate) fn nq(&self) -> usize {
        self.init_qpos.len()
    }

    pub(crate) fn nv(&self) -> usize {
        self.init_qvel.len()
    }

    pub(crate) fn init_qpos(&self) -> &[f64] {
        &self.init_qpos
    }

    pub(crate) fn init_qvel(&self) -> &[f64] {
        &self.init_qvel
    }

    pub(crate) fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }

    pub(crate) fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    pub(crate) fn body_xpos(&self, body: usize) -> [f64; 3] {
        self.data.xpos()[body]
    }

    pub(crate) fn cfrc_ext(&self) -> &[[f64; 6]] {
        self.data.cfrc_ext()
    }

    pub(crate) fn timestep(&self) -> f64 {
        self.data.model().ffi().opt.timestep
    }

    pub(crate) fn action_space(&self) -> BoxSpace {
        let range = self.data.model().actuator_ctrlrange();
        // gymnasium stores the bounds as float32; round the same way so both report one space.
        let low = range.iter().map(|r| r[0] as f32 as f64).collect();
        let high = range.iter().map(|r| r[1] as f32 as f64).collect();
        BoxSpace::new(low, high).unwrap_or_else(|_| BoxSpace::unbounded(range.len()))
    }

    pub(crate) fn body_id(&self, env: &'static str, name: &str) -> Result<usize, EnvError> {
        self.data
            .model()
            .name_to_id(MjtObjBase::mjOBJ_BODY, name)
            .ok_or_else(|| EnvError::Model { env, message: format!("model has no body '{name}'") })
    }

    /// `mj_resetData`, as gymnasium's `reset` does before the task adds its noise.
    pub(crate) fn reset_data(&mut self) {
        self.data.reset();
    }

    /// gymnasium's `set_state`: copy, then `mj_forward` so derived quantities match the state.
    pub(crate) fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
    }

    pub(crate) fn warmstart(&self) -> &[f64] {
        self.data.qacc_warmstart()
    }

    pub(crate) fn set_warmstart(&mut self, w: &[f64]) {
        self.data.qacc_warmstart_mut().copy_from_slice(w);
    }

    /// gymnasium's `do_simulation`: set the controls, `frame_skip` × `mj_step`.
    pub(crate) fn step(&mut self, ctrl: &[f64], frame_skip: usize) {
        self.data.ctrl_mut().copy_from_slice(ctrl);
        for _ in 0..frame_skip {
            self.data.step();
        }
        if self.post_constraint {
            self.data.rne_post_constraint();
        }
    }
}

/// One physics task: what it observes, how it rewards, how it resets.
pub(crate) trait Task: Sized + Send + 'static {
    const ID: &'static str;
    const XML: &'static str;
    const FRAME_SKIP: usize;
    const OBS_DIM: usize;
    const MAX_EPISODE_STEPS: u32 = 1000;
    const POST_CONSTRAINT: bool = false;

    fn new(sim: &Sim) -> Result<Self, EnvError>;

    /// The noisy start state (gymnasium's `reset_model`), drawn after `mj_resetData`.
    fn reset_state(&self, sim: &Sim, rng: &mut EnvRng) -> PhysicsState;

    /// Steps the physics with `action` and returns `(reward, terminated)`, filling `info`.
    fn step(&mut self, sim: &mut Sim, action: &[f64], info: &mut Vec<(&'static str, f64)>) -> (f64, bool);

    fn observe(&self, sim: &Sim, obs: &mut [f64]);
}

/// A MuJoCo task with gymnasium's reset, state and time-limit semantics.
pub(crate) struct MujocoEnv<T: Task> {
    sim: Sim,
    task: T,
    spec: EnvSpec,
    rng: EnvRng,
    obs: Vec<f64>,
    info: Vec<(&'static str, f64)>,
    elapsed: u32,
}

impl<T: Task> MujocoEnv<T> {
    pub(crate) fn new() -> Result<Self, EnvError> {
        let sim = Sim::load(T::ID, T::XML, T::POST_CONSTRAINT)?;
        let task = T::new(&sim)?;
        let spec = super::spec(T::ID, T::OBS_DIM, sim.action_space(), T::MAX_EPISODE_STEPS);
        let mut env =
            Self { sim, task, spec, rng: super::new_rng(), obs: vec![0.0; T::OBS_DIM], info: Vec::with_capacity(16), elapsed: 0 };
        env.task.observe(&env.sim, &mut env.obs);
        Ok(env)
    }
}

impl<T: Task> Env for MujocoEnv<T> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<&[f64], EnvError> {
        if let Some(seed) = seed {
            self.rng = EnvRng::seed_from_u64(seed);
        }
        self.sim.reset_data();
        let start = self.task.reset_state(&self.sim, &mut self.rng);
        self.sim.set_state(&start.qpos, &start.qvel);
        self.elapsed = 0;
        self.task.observe(&self.sim, &mut self.obs);
        Ok(&self.obs)
    }

    fn step(&mut self, action: &[f64]) -> Result<Step<'_>, EnvError> {
        check_action(T::ID, action, self.spec.action.dim())?;
        self.info.clear();
        let (reward, terminated) = self.task.step(&mut self.sim, action, &mut self.info);
        self.task.observe(&self.sim, &mut self.obs);
        self.elapsed = self.elapsed.saturating_add(1);
        Ok(Step { obs: &self.obs, reward, terminated, truncated: self.elapsed >= self.spec.max_episode_steps, info: &self.info })
    }

    fn state(&self) -> PhysicsState {
        PhysicsState { qpos: self.sim.qpos().to_vec(), qvel: self.sim.qvel().to_vec() }
    }

    fn set_state(&mut self, state: &PhysicsState) -> Result<&[f64], EnvError> {
        check_state_field(T::ID, "qpos", &state.qpos, self.sim.nq())?;
        check_state_field(T::ID, "qvel", &state.qvel, self.sim.nv())?;
        self.sim.set_state(&state.qpos, &state.qvel);
        self.elapsed = 0;
        self.task.observe(&self.sim, &mut self.obs);
        Ok(&self.obs)
    }

    fn elapsed_steps(&self) -> u32 {
        self.elapsed
    }

    fn snapshot(&self) -> EnvSnapshot {
        EnvSnapshot {
            state: self.state(),
            warmstart: self.sim.warmstart().to_vec(),
            elapsed: self.elapsed,
            rng: self.rng.clone(),
            frames: Vec::new(),
        }
    }

    fn restore(&mut self, s: &EnvSnapshot) -> Result<(), EnvError> {
        check_state_field(T::ID, "warmstart", &s.warmstart, self.sim.nv())?;
        self.set_state(&s.state)?;
        self.sim.set_warmstart(&s.warmstart);
        self.elapsed = s.elapsed;
        self.rng = s.rng.clone();
        Ok(())
    }
}

/// `low + (high - low) * U[0, 1)` per element, numpy's `Generator.uniform`.
pub(crate) fn uniform_around(base: &[f64], scale: f64, rng: &mut EnvRng) -> Vec<f64> {
    use rand::Rng;
    base.iter().map(|b| b + (-scale + 2.0 * scale * rng.random::<f64>())).collect()
}

/// `base + scale * N(0, 1)` per element.
pub(crate) fn normal_around(base: &[f64], scale: f64, rng: &mut EnvRng) -> Vec<f64> {
    use rand::Rng;
    base.iter().map(|b| b + scale * rng.sample::<f64, _>(rand_distr::StandardNormal)).collect()
}

/// `x` velocity of the root, `(after - before) / dt`, as the locomotion tasks compute it.
pub(crate) fn forward_velocity(before: f64, after: f64, sim: &Sim, frame_skip: usize) -> f64 {
    (after - before) / (sim.timestep() * frame_skip as f64)
}
