//! `lgsvl-shalun-v0`: the paper's driving task (SPEC §7, Table 3) on a running SVL Simulator
//! (2021.x), through its WebSocket API with a client written from the protocol.
//!
//! No SVL Simulator could be run where this was written (LG stopped it in 2022 and its builds
//! need LG's cloud service); the tests drive it against a stand-in server that follows the
//! protocol. Each episode resets the scene, spawns the ego at the map's spawn point (the right
//! lane of a straight on Shalun) with a small seeded jitter, and asks for collision events.
//! A step applies the control, runs the simulation for one control period (continuing every
//! pause for events), and reads the ego's state and the nearest lane centre
//! (`map/point_on_lane`); "into the opposite lane" is that lane heading more than 90° from the
//! ego's, as the API has no call for the double yellow line.

mod client;
pub mod protocol;

use std::path::PathBuf;
use std::time::Duration;

use proto::{BoxSpace, EnvSpec};
use rand::{Rng, SeedableRng};
use serde_json::{Value, json};

pub use client::{Client, SvlError};
use protocol::{AgentState, Control, Event, Sensor, Transform, Vec3};

use super::options::EnvConfig;
pub use super::table3::Observation;
use super::table3::{Ending, GoalCounter, LANE_WIDTH, MAX_SPEED, NEAR_GOAL, NEAR_GOAL_STEPS, Outcome};
use super::{Env, EnvError, EnvRng, PhysicsState, Step, check_action, check_state_field};

pub const ID: &str = "lgsvl-shalun-v0";
pub const VECTOR_DIM: usize = 7;
/// `simulator/load_scene` loads a map: far slower than any other command.
const LOAD_WAIT: Duration = Duration::from_secs(300);

const KEYS: &[&str] = &[
    "url",
    "scene",
    "scene_seed",
    "vehicle",
    "spawn",
    "goal",
    "observation",
    "camera",
    "camera_folder",
    "sim_camera_folder",
    "image_size",
    "time_step",
    "max_steps",
    "timeout",
    "reconnect",
];

/// The goal as metres forward and to the left of the spawn point: Shalun's own coordinates
/// could not be read here (no map), and a relative goal serves any map.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Goal {
    pub forward: f64,
    pub left: f64,
}

impl std::str::FromStr for Goal {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let (f, l) = s.split_once(',').ok_or("expected FORWARD,LEFT in metres from the spawn point")?;
        let (forward, left) =
            (f.trim().parse::<f64>().map_err(|e| e.to_string())?, l.trim().parse::<f64>().map_err(|e| e.to_string())?);
        if !(forward.is_finite() && left.is_finite()) {
            return Err("must be finite".into());
        }
        Ok(Self { forward, left })
    }
}

/// The env's `--env-config` options, each with its default.
#[derive(Clone, Debug)]
pub struct SvlOptions {
    /// Default `ws://$LGSVL__SIMULATOR_HOST:$LGSVL__SIMULATOR_PORT/`, else `ws://localhost:8181/`.
    pub url: String,
    pub scene: String,
    pub scene_seed: u64,
    pub vehicle: String,
    pub spawn: usize,
    pub goal: Goal,
    pub observation: Observation,
    /// The camera sensor's name on the vehicle.
    pub camera: String,
    /// Where this process reads the frames the simulator saves.
    pub camera_folder: Option<PathBuf>,
    /// The same folder as the simulator's host names it (default: `camera_folder`).
    pub sim_camera_folder: Option<String>,
    pub image_size: u32,
    /// Seconds of simulation per step.
    pub time_step: f64,
    pub max_steps: u32,
    /// Seconds to wait for any reply but a scene load.
    pub timeout: f64,
    /// Connection attempts after a loss, with backoff from 0.5 s doubling to 8 s.
    pub reconnect: u32,
}

impl SvlOptions {
    pub fn parse(config: &EnvConfig) -> Result<Self, EnvError> {
        let bad = |key: &str, message: &str| EnvError::Option { env: ID, key: key.to_string(), message: message.to_string() };
        let host = std::env::var("LGSVL__SIMULATOR_HOST").unwrap_or_else(|_| "localhost".into());
        let port = std::env::var("LGSVL__SIMULATOR_PORT").unwrap_or_else(|_| "8181".into());
        let mut r = config.reader(ID, KEYS);
        let o = Self {
            url: r.get("url", format!("ws://{host}:{port}/"))?,
            scene: r.get("scene", "Shalun".to_string())?,
            scene_seed: r.get("scene_seed", 0)?,
            vehicle: r.get("vehicle", "Lincoln2017MKZ".to_string())?,
            spawn: r.get("spawn", 0)?,
            goal: r.get("goal", Goal { forward: 90.0, left: LANE_WIDTH })?,
            observation: Observation::Vector,
            camera: r.get("camera", "Main Camera".to_string())?,
            camera_folder: r.get("camera_folder", String::new()).map(|s| (!s.is_empty()).then(|| PathBuf::from(s)))?,
            sim_camera_folder: r.get("sim_camera_folder", String::new()).map(|s| (!s.is_empty()).then_some(s))?,
            image_size: r.get("image_size", 128)?,
            time_step: r.get("time_step", 0.1)?,
            max_steps: r.get("max_steps", 400)?,
            timeout: r.get("timeout", 30.0)?,
            reconnect: r.get("reconnect", 5)?,
        };
        let kind: String = r.get("observation", "vector".to_string())?;
        r.finish()?;
        let mut o = o;
        o.observation = Observation::parse(&kind, o.image_size, 1024).map_err(|(key, message)| bad(key, &message))?;
        if !o.url.starts_with("ws://") {
            return Err(bad("url", &format!("'{}' is not a ws:// address", o.url)));
        }
        if !(o.time_step > 0.0 && o.time_step <= 10.0) {
            return Err(bad("time_step", "must be in (0, 10] seconds"));
        }
        if !(o.timeout > 0.0 && o.timeout <= 3600.0) {
            return Err(bad("timeout", "must be in (0, 3600] seconds"));
        }
        if !(8..=1024).contains(&o.image_size) {
            return Err(bad("image_size", "must be 8 to 1024 pixels"));
        }
        if o.max_steps == 0 {
            return Err(bad("max_steps", "must be at least 1"));
        }
        if o.observation != Observation::Vector && o.camera_folder.is_none() {
            return Err(bad("camera_folder", "observation=camera needs the folder the simulator saves frames into"));
        }
        Ok(o)
    }

    pub fn obs_dim(&self) -> usize {
        match self.observation {
            Observation::Vector => VECTOR_DIM,
            Observation::Picture { size } => (size * size * 3) as usize,
        }
    }
}

pub struct SvlEnv {
    opts: SvlOptions,
    spec: EnvSpec,
    client: Option<Client>,
    /// This connection's ego and camera, set by a reset.
    ego: Option<String>,
    camera: Option<String>,
    scene_loaded: bool,
    goal: Vec3,
    counter: GoalCounter,
    state: AgentState,
    lane: Transform,
    obs: Vec<f64>,
    info: [(&'static str, f64); 4],
    elapsed: u32,
    rng: EnvRng,
}

fn wrap_degrees(a: f64) -> f64 {
    (a + 180.0).rem_euclid(360.0) - 180.0
}

impl SvlEnv {
    /// Connects at the first reset, so that building the env (for its spec) needs no simulator.
    pub fn new(opts: SvlOptions) -> Self {
        let action = BoxSpace::new(vec![-1.0, -1.0], vec![1.0, 1.0]).expect("constant bounds are ordered");
        let observation = match opts.observation {
            Observation::Vector => BoxSpace::unbounded(VECTOR_DIM),
            Observation::Picture { .. } => {
                let n = opts.obs_dim();
                BoxSpace::new(vec![0.0; n], vec![255.0; n]).expect("constant bounds are ordered")
            }
        };
        let spec = EnvSpec { id: ID.to_string(), observation, action, max_episode_steps: opts.max_steps };
        Self {
            obs: vec![0.0; opts.obs_dim()],
            opts,
            spec,
            client: None,
            ego: None,
            camera: None,
            scene_loaded: false,
            goal: Vec3::default(),
            counter: GoalCounter::new(0.0),
            state: AgentState::default(),
            lane: Transform::default(),
            info: [("lane_distance", 0.0), ("travelled", 0.0), ("goal_distance", 0.0), ("ending", 0.0)],
            elapsed: 0,
            rng: super::new_rng(),
        }
    }

    /// The connection, made if there is none (a reset retries with backoff).
    fn client(&mut self) -> Result<&mut Client, SvlError> {
        if self.client.is_none() {
            self.client = Some(Client::connect(&self.opts.url, Duration::from_secs_f64(self.opts.timeout))?);
            self.ego = None;
            self.camera = None;
            self.scene_loaded = false;
        }
        Ok(self.client.as_mut().expect("connected above"))
    }

    /// Runs `f` on the connection; any error that may be the connection's drops it, so the
    /// next reset starts a new one.
    fn with_client<T>(&mut self, f: impl FnOnce(&mut Self) -> Result<T, SvlError>) -> Result<T, EnvError> {
        let out = f(self);
        if out.as_ref().is_err_and(SvlError::is_transient) {
            self.client = None;
        }
        Ok(out?)
    }

    fn request(&mut self, command: &str, arguments: Value) -> Result<Value, SvlError> {
        self.client()?.request(command, arguments)
    }

    fn parse<T: serde::de::DeserializeOwned>(&self, command: &str, v: &Value) -> Result<T, SvlError> {
        T::deserialize(v).map_err(|e| self.setup_malformed(command, v, e))
    }

    fn setup_malformed(&self, command: &str, v: &Value, why: impl std::fmt::Display) -> SvlError {
        let reply = v.to_string();
        match &self.client {
            Some(c) => c.malformed(command, &reply, why),
            None => SvlError::Malformed { url: self.opts.url.clone(), command: command.into(), why: why.to_string(), reply },
        }
    }

    fn start_episode(&mut self) -> Result<(), SvlError> {
        if !self.scene_loaded {
            let current = self.request("simulator/current_scene", json!({}))?;
            if current.as_str() != Some(self.opts.scene.as_str()) {
                let args = json!({"scene": self.opts.scene, "seed": self.opts.scene_seed});
                self.client()?.request_within("simulator/load_scene", args, LOAD_WAIT)?;
            }
            self.scene_loaded = true;
        }
        self.request("simulator/reset", json!({}))?;
        let spawns: Vec<Transform> = {
            let v = self.request("map/spawn/get", json!({}))?;
            self.parse("map/spawn/get", &v)?
        };
        let spawn = *spawns.get(self.opts.spawn).ok_or_else(|| SvlError::Setup {
            url: self.opts.url.clone(),
            message: format!(
                "the map has {} spawn points; --env-config spawn={} is not one of them",
                spawns.len(),
                self.opts.spawn
            ),
        })?;
        let (fx, fz) = spawn.forward();
        let (rx, rz) = spawn.right();
        let goal = &self.opts.goal;
        self.goal = Vec3::new(
            spawn.position.x + goal.forward * fx - goal.left * rx,
            spawn.position.y,
            spawn.position.z + goal.forward * fz - goal.left * rz,
        );
        // The seeded jitter of the native task: ±0.2 m sideways, ±1.7° of heading.
        let side = self.rng.random_range(-0.2..0.2);
        let mut start = spawn;
        start.position.x += side * rx;
        start.position.z += side * rz;
        start.rotation.y += self.rng.random_range(-1.7..1.7);
        let state = AgentState { transform: start, ..Default::default() };
        let args = json!({"name": self.opts.vehicle, "type": 1, "state": state, "color": {"x": -1, "y": -1, "z": -1}});
        let uid = self.request("simulator/add_agent", args)?;
        let uid = uid
            .as_str()
            .map(str::to_string)
            .ok_or_else(|| self.setup_malformed("simulator/add_agent", &uid, "not an agent uid"))?;
        // Without this the simulator reports no collisions for the agent.
        self.request("agent/on_collision", json!({"uid": uid}))?;
        self.camera = None;
        if self.opts.observation != Observation::Vector {
            let sensors: Vec<Sensor> = {
                let v = self.request("vehicle/sensors/get", json!({"uid": uid}))?;
                self.parse("vehicle/sensors/get", &v)?
            };
            let cam = sensors.iter().find(|s| s.name == self.opts.camera && s.kind.contains("camera"));
            let Some(cam) = cam else {
                let names: Vec<String> = sensors.iter().map(|s| format!("'{}' ({})", s.name, s.kind)).collect();
                return Err(SvlError::Setup {
                    url: self.opts.url.clone(),
                    message: format!(
                        "vehicle '{}' has no camera '{}'; its sensors: {}",
                        self.opts.vehicle,
                        self.opts.camera,
                        names.join(", ")
                    ),
                });
            };
            self.camera = Some(cam.uid.clone());
        }
        self.ego = Some(uid);
        self.observe()?;
        self.counter = GoalCounter::new(self.state.transform.position.ground_distance(self.goal));
        self.elapsed = 0;
        Ok(())
    }

    fn ego(&self) -> Result<String, SvlError> {
        self.ego.clone().ok_or_else(|| SvlError::Lost {
            url: self.opts.url.clone(),
            command: "vehicle/apply_control".into(),
            message: "no ego on this connection (an earlier error dropped it): reset first".into(),
        })
    }

    /// Reads the ego's state, the lane under it and the camera, and builds the observation.
    fn observe(&mut self) -> Result<(), SvlError> {
        let uid = self.ego()?;
        let v = self.request("agent/state/get", json!({"uid": uid}))?;
        let state: AgentState = self.parse("agent/state/get", &v)?;
        if !state.is_finite() {
            return Err(self.setup_malformed("agent/state/get", &v, "a state that is not finite"));
        }
        let v = self.request("map/point_on_lane", json!({"point": state.transform.position}))?;
        self.lane = self.parse("map/point_on_lane", &v)?;
        self.state = state;
        match self.opts.observation {
            Observation::Vector => self.vector_obs(),
            Observation::Picture { .. } => self.camera_obs()?,
        }
        Ok(())
    }

    fn vector_obs(&mut self) {
        let (s, lane) = (&self.state.transform, &self.lane);
        let (dx, dz) = (s.position.x - lane.position.x, s.position.z - lane.position.z);
        let (rx, rz) = lane.right();
        let offset_right = dx * rx + dz * rz;
        let err = wrap_degrees(s.rotation.y - lane.rotation.y).to_radians();
        let (fx, fz) = s.forward();
        let (ex, ez) = s.right();
        let (gx, gz) = (self.goal.x - s.position.x, self.goal.z - s.position.z);
        self.obs.clear();
        self.obs.extend([
            -offset_right / LANE_WIDTH,
            err.sin(),
            err.cos(),
            self.state.speed() / MAX_SPEED,
            ((gx * fx + gz * fz) / 100.0).clamp(-1.0, 1.5),
            (-(gx * ex + gz * ez) / LANE_WIDTH).clamp(-3.0, 3.0),
            self.state.angular_velocity.y,
        ]);
    }

    fn camera_obs(&mut self) -> Result<(), SvlError> {
        let (Some(cam), Some(local)) = (self.camera.clone(), self.opts.camera_folder.clone()) else {
            return Err(SvlError::Setup { url: self.opts.url.clone(), message: "no camera on this ego".into() });
        };
        let name = format!("{ID}-{}-{}.jpg", std::process::id(), cam.replace(['/', '\\'], "_"));
        let sim_folder = self.opts.sim_camera_folder.clone().unwrap_or_else(|| local.display().to_string());
        let path = format!("{}/{name}", sim_folder.trim_end_matches('/'));
        let saved = self.request("sensor/camera/save", json!({"uid": cam, "path": path, "quality": 75, "compression": 6}))?;
        if saved != Value::Bool(true) {
            return Err(SvlError::Refused {
                url: self.opts.url.clone(),
                command: "sensor/camera/save".into(),
                message: format!("answered {saved} for {path}"),
            });
        }
        let file = local.join(&name);
        let setup = |message: String| SvlError::Setup { url: self.opts.url.clone(), message };
        let bytes = std::fs::read(&file).map_err(|e| {
            setup(format!("the frame saved to {path} is not at {} ({e}): camera_folder must be the folder the simulator writes as sim_camera_folder", file.display()))
        })?;
        let img = image::load_from_memory_with_format(&bytes, image::ImageFormat::Jpeg)
            .map_err(|e| setup(format!("{}: not a JPEG frame: {e}", file.display())))?;
        let n = self.opts.image_size;
        let rgb = img.resize_exact(n, n, image::imageops::FilterType::Triangle).to_rgb8();
        self.obs.clear();
        self.obs.extend(rgb.as_raw().iter().map(|&v| f64::from(v)));
        Ok(())
    }

    fn drive(&mut self, action: &[f64]) -> Result<(f64, Option<Ending>), SvlError> {
        let uid = self.ego()?;
        let control = Control::from_action(action[0], action[1]);
        self.request("vehicle/apply_control", json!({"uid": uid, "sticky": true, "control": control}))?;
        let time_step = self.opts.time_step;
        let events = self.client()?.run(time_step, None)?;
        let collided = events.iter().any(|e| matches!(e, Event::Collision { agent, .. } if *agent == uid));
        let before = self.state.transform.position;
        self.observe()?;
        let pos = self.state.transform.position;
        let (lx, lz) = self.lane.forward();
        let goal_distance = pos.ground_distance(self.goal);
        let outcome = Outcome {
            collided,
            opposite_lane: wrap_degrees(self.state.transform.rotation.y - self.lane.rotation.y).abs() > 90.0,
            lane_distance: pos.ground_distance(self.lane.position),
            travelled: pos.ground_distance(before),
            goal_distance,
            past_goal: (pos.x - self.goal.x) * lx + (pos.z - self.goal.z) * lz > NEAR_GOAL,
        };
        let (reward, ending) = self.counter.reward(&outcome);
        self.info = [
            ("lane_distance", outcome.lane_distance),
            ("travelled", outcome.travelled),
            ("goal_distance", goal_distance),
            ("ending", Ending::info_value(ending)),
        ];
        Ok((reward, ending))
    }

    fn place(&mut self, state: AgentState) -> Result<(), SvlError> {
        if self.ego.is_none() {
            self.start_episode()?;
        }
        let uid = self.ego()?;
        self.request("agent/state/set", json!({"uid": uid, "state": state}))?;
        self.observe()
    }
}

impl Env for SvlEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Reconnects first if the connection was lost. A transient failure anywhere in the reset
    /// (no simulator yet, its previous client not yet let go, a drop mid-reset) is retried on
    /// a new connection with backoff from 0.5 s, doubling to 8 s, `reconnect` times.
    fn reset(&mut self, seed: Option<u64>) -> Result<&[f64], EnvError> {
        if let Some(seed) = seed {
            self.rng = EnvRng::seed_from_u64(seed);
        }
        let rng = self.rng.clone();
        let mut wait = Duration::from_millis(500);
        for attempt in 0.. {
            self.rng = rng.clone();
            match self.with_client(Self::start_episode) {
                Ok(()) => break,
                Err(e) if e.is_transient() && attempt < self.opts.reconnect => {
                    tracing::warn!(url = %self.opts.url, attempt, error = %e, "simulator unavailable; retrying");
                    std::thread::sleep(wait);
                    wait = (wait * 2).min(Duration::from_secs(8));
                }
                Err(e) => return Err(e),
            }
        }
        Ok(&self.obs)
    }

    fn step(&mut self, action: &[f64]) -> Result<Step<'_>, EnvError> {
        check_action(ID, action, 2)?;
        let (reward, ending) = self.with_client(|env| env.drive(action))?;
        self.elapsed += 1;
        Ok(Step {
            obs: &self.obs,
            reward,
            terminated: ending.is_some(),
            truncated: ending.is_none() && self.elapsed >= self.opts.max_steps,
            info: &self.info,
        })
    }

    /// `qpos` = [position xyz, rotation xyz, steps within 5 m of the goal, last goal distance],
    /// `qvel` = [velocity xyz, angular velocity xyz], as last read from the simulator.
    fn state(&self) -> PhysicsState {
        let t = &self.state.transform;
        let (v, w) = (self.state.velocity, self.state.angular_velocity);
        PhysicsState {
            qpos: vec![
                t.position.x,
                t.position.y,
                t.position.z,
                t.rotation.x,
                t.rotation.y,
                t.rotation.z,
                self.counter.near_steps as f64,
                self.counter.last_distance,
            ],
            qvel: vec![v.x, v.y, v.z, w.x, w.y, w.z],
        }
    }

    fn set_state(&mut self, state: &PhysicsState) -> Result<&[f64], EnvError> {
        check_state_field(ID, "qpos", &state.qpos, 8)?;
        check_state_field(ID, "qvel", &state.qvel, 6)?;
        let (p, v) = (&state.qpos, &state.qvel);
        let agent = AgentState {
            transform: Transform { position: Vec3::new(p[0], p[1], p[2]), rotation: Vec3::new(p[3], p[4], p[5]) },
            velocity: Vec3::new(v[0], v[1], v[2]),
            angular_velocity: Vec3::new(v[3], v[4], v[5]),
        };
        self.with_client(|env| env.place(agent))?;
        self.counter = GoalCounter { near_steps: p[6].clamp(0.0, NEAR_GOAL_STEPS as f64) as u32, last_distance: p[7] };
        self.elapsed = 0;
        Ok(&self.obs)
    }

    fn elapsed_steps(&self) -> u32 {
        self.elapsed
    }

    snapshot_by_state!();

    fn exclusive(&self) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn options(pairs: &[&str]) -> Result<SvlOptions, EnvError> {
        let opts: Vec<super::super::EnvOption> = pairs.iter().map(|p| p.parse().unwrap()).collect();
        SvlOptions::parse(&EnvConfig::from_options(&opts).unwrap())
    }

    #[test]
    fn options_default_and_bad_ones_are_named() {
        let o = options(&[]).unwrap();
        assert_eq!((o.scene.as_str(), o.time_step, o.max_steps, o.obs_dim()), ("Shalun", 0.1, 400, VECTOR_DIM));
        for (bad, key) in [
            (&["time_step=0"][..], "time_step"),
            (&["url=http://x/"], "url"),
            (&["observation=lidar"], "observation"),
            (&["observation=camera"], "camera_folder"),
            (&["goal=90"], "goal"),
            (&["image_size=4"], "image_size"),
            (&["speed=3"], "speed"),
        ] {
            let err = options(bad).unwrap_err().to_string();
            assert!(err.contains(key) && err.contains(ID), "{bad:?}: {err}");
        }
        let cam = options(&["observation=camera", "camera_folder=/tmp", "image_size=64"]).unwrap();
        assert_eq!(SvlEnv::new(cam).spec().observation.dim(), 64 * 64 * 3);
    }

    #[test]
    fn no_simulator_is_a_transient_error_that_names_the_address() {
        let mut env = SvlEnv::new(options(&["url=ws://127.0.0.1:9/", "reconnect=0", "timeout=1"]).unwrap());
        let err = env.reset(Some(0)).unwrap_err();
        assert!(err.is_transient() && err.to_string().contains("ws://127.0.0.1:9/"), "{err}");
    }
}
