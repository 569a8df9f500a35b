//! `lane-change-v0`: the paper's driving task (SPEC §7, Table 3) as a native environment, so
//! driving runs where no SVL simulator can be had.
//!
//! A two-lane road in the ego's direction, a double yellow line on its left and the opposite
//! lane beyond: a straight section, then a left curve. The ego starts in the right lane behind
//! a slow car and must reach a goal in the left lane of the curve: change lanes, then follow
//! the curve. The ego is a kinematic bicycle; the action is the simulator's (steering −1 full
//! left … +1 full right; accel (0, 1] throttle, [−1, 0) brake). Rewards and ends follow
//! Table 3 ([`super::table3`]); a collision is with the slow car or the kerb on the right, and
//! the opposite lane begins at the ego's centre across the double yellow line.
//!
//! Coordinates: x along the straight, y to the left (metres), heading counter-clockwise. The
//! road's reference line is the right lane's centre; (s, d) are arc length along it and the
//! offset to its left.

mod render;
mod traffic;

use std::f64::consts::PI;

use proto::{BoxSpace, EnvSpec};
use rand::{Rng, SeedableRng};

use super::options::EnvConfig;
pub use super::table3::Ending;
use super::table3::{GoalCounter, NEAR_GOAL, NEAR_GOAL_STEPS, Outcome};
use super::{Env, EnvError, EnvRng, PhysicsState, Step, check_action, check_state_field};

const ID: &str = "lane-change-v0";
/// Control period (s).
pub const DT: f64 = 0.1;
pub use super::table3::{LANE_WIDTH, MAX_SPEED};
/// Length of the straight section, then the curve's radius and angle (left turn).
const STRAIGHT: f64 = 60.0;
const RADIUS: f64 = 60.0;
const ARC: f64 = PI / 3.0;
/// The goal: on the curve, in the left lane.
const GOAL_S: f64 = STRAIGHT + 30.0;
const GOAL_D: f64 = LANE_WIDTH;
const WHEELBASE: f64 = 2.7;
const MAX_STEER: f64 = 0.5;
const MAX_THROTTLE: f64 = 3.0;
const MAX_BRAKE: f64 = 6.0;
const CAR_LENGTH: f64 = 4.6;
const CAR_WIDTH: f64 = 1.9;
/// The kerb on the right, and the double yellow line on the left, as offsets from the reference.
const KERB: f64 = -LANE_WIDTH / 2.0;
const YELLOW: f64 = 1.5 * LANE_WIDTH;
const MAX_STEPS: u32 = 400;
pub const OBS_DIM: usize = 13;

/// A point of the road in world coordinates and the reference line's heading there.
fn road_point(s: f64, d: f64) -> (f64, f64, f64) {
    let end = STRAIGHT + RADIUS * ARC;
    if s <= STRAIGHT {
        (s, d, 0.0)
    } else if s <= end {
        let phi = (s - STRAIGHT) / RADIUS;
        let r = RADIUS - d;
        (STRAIGHT + r * phi.sin(), RADIUS - r * phi.cos(), phi)
    } else {
        let (ex, ey, h) = road_point(end, 0.0);
        let t = s - end;
        (ex + t * h.cos() - d * h.sin(), ey + t * h.sin() + d * h.cos(), h)
    }
}

/// (s, d, reference heading) of a world point: the inverse of [`road_point`].
fn project(x: f64, y: f64) -> (f64, f64, f64) {
    let phi = (x - STRAIGHT).atan2(RADIUS - y);
    if x <= STRAIGHT || phi <= 0.0 {
        (x, y, 0.0)
    } else if phi <= ARC {
        (STRAIGHT + RADIUS * phi, RADIUS - (x - STRAIGHT).hypot(y - RADIUS), phi)
    } else {
        let end = STRAIGHT + RADIUS * ARC;
        let (ex, ey, h) = road_point(end, 0.0);
        let (dx, dy) = (x - ex, y - ey);
        (end + dx * h.cos() + dy * h.sin(), -dx * h.sin() + dy * h.cos(), h)
    }
}

fn curvature(s: f64) -> f64 {
    if s > STRAIGHT && s <= STRAIGHT + RADIUS * ARC { 1.0 / RADIUS } else { 0.0 }
}

fn wrap(a: f64) -> f64 {
    (a + PI).rem_euclid(2.0 * PI) - PI
}

/// Distance to the nearest centre of the ego's two lanes.
fn lane_distance(d: f64) -> f64 {
    d.abs().min((d - LANE_WIDTH).abs())
}

/// Everything that determines the future of an episode.
#[derive(Clone, Copy, Debug, PartialEq)]
struct World {
    x: f64,
    y: f64,
    heading: f64,
    speed: f64,
    lead_s: f64,
    lead_speed: f64,
    goal: GoalCounter,
}

pub use super::table3::Observation;

impl LaneChange {
    /// `observation` (vector or image) and `image_size` (64 by default, 128 as in the paper).
    /// and `traffic` (cars in the left lane, 0 by default, at most 8).
    pub fn from_config(config: &EnvConfig) -> Result<Self, EnvError> {
        let mut r = config.reader(ID, &["observation", "image_size", "traffic"]);
        let kind: String = r.get("observation", "vector".to_string())?;
        let size: u32 = r.get("image_size", 64)?;
        let cars: usize = r.get("traffic", 0)?;
        r.finish()?;
        let bad = |key: &str, message: String| EnvError::Option { env: ID, key: key.into(), message };
        let observation = Observation::parse(&kind, size, 512).map_err(|(key, message)| bad(key, message))?;
        if cars > traffic::MAX_CARS {
            return Err(bad("traffic", format!("{cars}: at most {} cars", traffic::MAX_CARS)));
        }
        let mut env = Self::with_observation(observation);
        env.cars = cars;
        if cars > 0 && observation == Observation::Vector {
            env.spec.observation = BoxSpace::unbounded(OBS_DIM + 4);
        }
        env.observe();
        Ok(env)
    }
}

pub struct LaneChange {
    spec: EnvSpec,
    rng: EnvRng,
    w: World,
    observation: Observation,
    /// Cars in the left lane per episode, and their state now.
    cars: usize,
    traffic: Vec<traffic::Car>,
    obs: Vec<f64>,
    info: [(&'static str, f64); 4],
    elapsed: u32,
}

impl Default for LaneChange {
    fn default() -> Self {
        Self::new()
    }
}

impl LaneChange {
    pub fn new() -> Self {
        Self::with_observation(Observation::Vector)
    }

    pub fn with_observation(observation: Observation) -> Self {
        let action = BoxSpace::new(vec![-1.0, -1.0], vec![1.0, 1.0]).expect("constant bounds are ordered");
        let space = match observation {
            Observation::Vector => BoxSpace::unbounded(OBS_DIM),
            Observation::Picture { size } => {
                let n = (size * size * 3) as usize;
                BoxSpace::new(vec![0.0; n], vec![255.0; n]).expect("constant bounds are ordered")
            }
        };
        let spec = EnvSpec { id: ID.to_string(), observation: space, action, max_episode_steps: MAX_STEPS };
        let (gx, gy, _) = road_point(GOAL_S, GOAL_D);
        let w = World {
            x: 0.0,
            y: 0.0,
            heading: 0.0,
            speed: 5.0,
            lead_s: 30.0,
            lead_speed: 3.0,
            goal: GoalCounter::new(gx.hypot(gy)),
        };
        let mut env = Self {
            spec,
            rng: super::new_rng(),
            w,
            observation,
            cars: 0,
            traffic: Vec::new(),
            obs: Vec::new(),
            info: [("lane_distance", 0.0), ("travelled", 0.0), ("goal_distance", 0.0), ("ending", 0.0)],
            elapsed: 0,
        };
        env.observe();
        env
    }

    fn goal_distance(&self) -> f64 {
        let (gx, gy, _) = road_point(GOAL_S, GOAL_D);
        (gx - self.w.x).hypot(gy - self.w.y)
    }

    /// The vector observation: pose relative to the road, speed, room to the kerb and the
    /// yellow line, the goal, the curve ahead and the slow car (13 values, each about unit scale).
    fn observe(&mut self) {
        if let Observation::Picture { size } = self.observation {
            return render::draw(&self.w, &self.traffic, size, &mut self.obs);
        }
        let w = &self.w;
        let (s, d, h) = project(w.x, w.y);
        let err = wrap(w.heading - h);
        let gap = ((w.lead_s - s) / 50.0).clamp(-1.0, 1.0);
        self.obs.clear();
        self.obs.extend([
            d / LANE_WIDTH,
            err.sin(),
            err.cos(),
            w.speed / MAX_SPEED,
            (d - KERB) / LANE_WIDTH,
            (YELLOW - d) / LANE_WIDTH,
            ((GOAL_S - s) / 100.0).clamp(-1.0, 1.5),
            (GOAL_D - d) / LANE_WIDTH,
            curvature(s + 10.0) * RADIUS,
            curvature(s + 25.0) * RADIUS,
            gap,
            // How much of the slow car (on the right lane's centre) is in the ego's path.
            ((CAR_WIDTH - d.abs()) / CAR_WIDTH).clamp(0.0, 1.0),
            (w.lead_speed - w.speed) / MAX_SPEED,
        ]);
        if self.cars > 0 {
            self.obs.extend(traffic::features(&self.traffic, s, w.speed, MAX_SPEED));
        }
    }

    fn collided(&self) -> bool {
        let (s, d, _) = project(self.w.x, self.w.y);
        let hit_car = (s - self.w.lead_s).abs() < CAR_LENGTH && d.abs() < CAR_WIDTH;
        hit_car || d - CAR_WIDTH / 2.0 < KERB || traffic::hits(&self.traffic, s, d)
    }

    /// A pure-pursuit driver that changes to the left lane, passes the slow car and slows for
    /// the goal: the scripted expert of the task, and a check that the task can be solved.
    pub fn scripted_action(&self) -> [f64; 2] {
        let w = &self.w;
        let (s, _, _) = project(w.x, w.y);
        let lookahead = (2.0 + 0.8 * w.speed).max(6.0);
        let (tx, ty, _) = road_point(s + lookahead, GOAL_D);
        let alpha = wrap((ty - w.y).atan2(tx - w.x) - w.heading);
        let steer = (2.0 * WHEELBASE * alpha.sin() / lookahead).atan();
        let target = if self.goal_distance() < 15.0 { 4.0 } else { 9.0 };
        let accel = ((target - w.speed) * 0.5).clamp(-1.0, 1.0);
        [(-steer / MAX_STEER).clamp(-1.0, 1.0), accel]
    }
}

impl Env for LaneChange {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn picture(&self) -> Option<super::Picture> {
        match self.observation {
            Observation::Picture { size } => {
                Some(super::Picture { height: size as usize, width: size as usize, channels: 3, frames: 1 })
            }
            Observation::Vector => None,
        }
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<&[f64], EnvError> {
        if let Some(seed) = seed {
            self.rng = EnvRng::seed_from_u64(seed);
        }
        let r = &mut self.rng;
        self.w = World {
            x: r.random_range(0.0..2.0),
            y: r.random_range(-0.2..0.2),
            heading: r.random_range(-0.03..0.03),
            speed: r.random_range(4.0..6.0),
            lead_s: r.random_range(25.0..35.0),
            lead_speed: r.random_range(2.0..4.0),
            goal: GoalCounter::new(0.0),
        };
        self.w.goal = GoalCounter::new(self.goal_distance());
        // Drawn after the rest, so that a run without traffic sees the same episodes as before.
        self.traffic = traffic::spawn(self.cars, &mut self.rng);
        self.elapsed = 0;
        self.observe();
        Ok(&self.obs)
    }

    fn step(&mut self, action: &[f64]) -> Result<Step<'_>, EnvError> {
        check_action(ID, action, 2)?;
        let steer = action[0].clamp(-1.0, 1.0);
        let accel = action[1].clamp(-1.0, 1.0);
        let a = if accel >= 0.0 { accel * MAX_THROTTLE } else { accel * MAX_BRAKE };
        // Positive steering turns right, which is clockwise here.
        let delta = -steer * MAX_STEER;
        if !self.traffic.is_empty() {
            // Everyone moves from the same moment: the traffic sees the ego where it was.
            let (s, d, _) = project(self.w.x, self.w.y);
            traffic::step(&mut self.traffic, traffic::in_left_lane(d).then_some((s, self.w.speed)), DT);
        }
        let w = &mut self.w;
        let (x0, y0) = (w.x, w.y);
        w.x += w.speed * w.heading.cos() * DT;
        w.y += w.speed * w.heading.sin() * DT;
        w.heading = wrap(w.heading + w.speed / WHEELBASE * delta.tan() * DT);
        w.speed = (w.speed + a * DT).clamp(0.0, MAX_SPEED);
        w.lead_s += w.lead_speed * DT;
        let travelled = (w.x - x0).hypot(w.y - y0);
        self.elapsed = self.elapsed.saturating_add(1);

        let (s, d, _) = project(self.w.x, self.w.y);
        let goal = self.goal_distance();
        let outcome = Outcome {
            collided: self.collided(),
            opposite_lane: d > YELLOW,
            lane_distance: lane_distance(d),
            travelled,
            goal_distance: goal,
            past_goal: s > GOAL_S + NEAR_GOAL,
        };
        let (reward, ending) = self.w.goal.reward(&outcome);
        self.info = [
            ("lane_distance", lane_distance(d)),
            ("travelled", travelled),
            ("goal_distance", goal),
            ("ending", Ending::info_value(ending)),
        ];
        self.observe();
        Ok(Step {
            obs: &self.obs,
            reward,
            terminated: ending.is_some(),
            truncated: ending.is_none() && self.elapsed >= MAX_STEPS,
            info: &self.info,
        })
    }

    /// `qpos` = [x, y, heading, slow car's s, steps within 5 m of the goal, last goal distance],
    /// then each traffic car's s and desired speed; `qvel` = [speed, slow car's speed], then each
    /// traffic car's speed. The goal counters decide future rewards, so they are state too.
    fn state(&self) -> PhysicsState {
        let w = &self.w;
        let mut qpos = vec![w.x, w.y, w.heading, w.lead_s, w.goal.near_steps as f64, w.goal.last_distance];
        let mut qvel = vec![w.speed, w.lead_speed];
        for c in &self.traffic {
            qpos.extend([c.s, c.desired]);
            qvel.push(c.speed);
        }
        PhysicsState { qpos, qvel }
    }

    fn set_state(&mut self, state: &PhysicsState) -> Result<&[f64], EnvError> {
        check_state_field(ID, "qpos", &state.qpos, 6 + 2 * self.cars)?;
        check_state_field(ID, "qvel", &state.qvel, 2 + self.cars)?;
        let (p, v) = (&state.qpos, &state.qvel);
        self.w = World {
            x: p[0],
            y: p[1],
            heading: p[2],
            lead_s: p[3],
            goal: GoalCounter { near_steps: p[4].clamp(0.0, NEAR_GOAL_STEPS as f64) as u32, last_distance: p[5] },
            speed: v[0].clamp(0.0, MAX_SPEED),
            lead_speed: v[1],
        };
        self.traffic = (0..self.cars)
            .map(|i| traffic::Car { s: p[6 + 2 * i], desired: p[7 + 2 * i].max(0.1), speed: v[2 + i].max(0.0) })
            .collect();
        self.elapsed = 0;
        self.observe();
        Ok(&self.obs)
    }

    fn elapsed_steps(&self) -> u32 {
        self.elapsed
    }

    snapshot_by_state!();

    fn scripted_action(&self) -> Option<Vec<f64>> {
        Some(LaneChange::scripted_action(self).to_vec())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(x: f64, y: f64, heading: f64, speed: f64) -> LaneChange {
        let mut env = LaneChange::new();
        let far = 1e6;
        let goal = env.goal_distance();
        env.set_state(&PhysicsState { qpos: vec![x, y, heading, far, 0.0, goal], qvel: vec![speed, 0.0] }).unwrap();
        env.w.goal.last_distance = env.goal_distance();
        env
    }

    #[test]
    fn the_road_projects_back_onto_itself() {
        for s in [0.0, 30.0, 59.9, 60.1, 75.0, 90.0, 122.0, 130.0, 150.0] {
            for d in [-1.0, 0.0, 2.0, LANE_WIDTH, 5.0] {
                let (x, y, h) = road_point(s, d);
                let (s2, d2, h2) = project(x, y);
                assert!((s - s2).abs() < 1e-9 && (d - d2).abs() < 1e-9 && (h - h2).abs() < 1e-12, "({s}, {d}) -> ({s2}, {d2})");
            }
        }
        // The curve turns left: at its end the road heads 60° to the left.
        assert!((road_point(STRAIGHT + RADIUS * ARC, 0.0).2 - PI / 3.0).abs() < 1e-12);
    }

    /// Table 3, one case at a time.
    #[test]
    fn each_reward_case_pays_what_table_3_says() {
        // Driving straight in the right lane, 0.5 m off its centre, at 10 m/s: 1 m travelled.
        let mut env = at(10.0, 0.5, 0.0, 10.0);
        let step = env.step(&[0.0, 0.0]).unwrap();
        assert!((step.reward - (-1.4 * 0.5 + 2.4 * 1.0)).abs() < 1e-9, "{}", step.reward);
        assert!(!step.terminated && !step.truncated);
        // Across the double yellow line: −30 and the end.
        let mut env = at(10.0, YELLOW - 0.05, 0.3, 10.0);
        let step = env.step(&[0.0, 0.0]).unwrap();
        assert_eq!((step.reward, step.terminated), (-30.0, true));
        assert_eq!(step.info[3].1, Ending::OppositeLane as u8 as f64 + 1.0);
        // Into the kerb on the right: a collision.
        let mut env = at(10.0, KERB + CAR_WIDTH / 2.0 + 0.05, -0.3, 10.0);
        let step = env.step(&[0.0, 0.0]).unwrap();
        assert_eq!((step.reward, step.terminated), (-30.0, true));
        // Into the slow car.
        let mut env = at(10.0, 0.0, 0.0, 10.0);
        env.w.lead_s = 15.0;
        let step = env.step(&[0.0, 0.0]).unwrap();
        assert_eq!((step.reward, step.terminated), (-30.0, true));
        assert_eq!(step.info[3].1, Ending::Collision as u8 as f64 + 1.0);
        // Closing in on the goal from 4 m: 400 / (d + 1) with factor 1.0.
        let (gx, gy, h) = road_point(GOAL_S - 4.0, GOAL_D);
        let mut env = at(gx, gy, h, 5.0);
        let step = env.step(&[0.0, 0.0]).unwrap();
        let d = step.info[2].1;
        assert!(d < 4.0 && d > 2.0);
        assert!((step.reward - 400.0 / (d + 1.0)).abs() < 1e-9 && !step.terminated);
        // Moving away inside 5 m: factor −0.5.
        let (gx, gy, h) = road_point(GOAL_S + 2.5, GOAL_D);
        let mut env = at(gx, gy, h, 5.0);
        let step = env.step(&[0.0, 0.0]).unwrap();
        let d = step.info[2].1;
        assert!((step.reward + 0.5 * 400.0 / (d + 1.0)).abs() < 1e-9, "{} at {d}", step.reward);
        // Lingering within 5 m ends the episode after 10 steps.
        let (gx, gy, h) = road_point(GOAL_S - 4.5, GOAL_D);
        let mut env = at(gx, gy, h, 0.0);
        for i in 1..=10 {
            let step = env.step(&[0.0, -1.0]).unwrap();
            assert_eq!(step.terminated, i == 10, "step {i}");
        }
        // Within 2 m: the goal, once, then the end.
        let (gx, gy, h) = road_point(GOAL_S - 2.5, GOAL_D);
        let mut env = at(gx, gy, h, 10.0);
        let step = env.step(&[0.0, 0.0]).unwrap();
        let d = step.info[2].1;
        assert!(d <= 2.0 && step.terminated && (step.reward - 400.0 / (d + 1.0)).abs() < 1e-9);
    }

    /// Speeding past the goal ends the episode instead of paying for the road beyond it.
    #[test]
    fn driving_past_the_goal_ends_the_episode() {
        let (x, y, h) = road_point(GOAL_S + NEAR_GOAL - 0.5, 0.0);
        let mut env = at(x, y, h, 10.0);
        let step = env.step(&[0.0, 0.0]).unwrap();
        assert!(step.terminated && step.reward > 0.0, "{}", step.reward);
        assert_eq!(step.info[3].1, Ending::MissedGoal as u8 as f64 + 1.0);
        // Standing still within 5 m earns nothing: the distance neither shrinks nor grows.
        let (gx, gy, h) = road_point(GOAL_S - 4.0, GOAL_D);
        let mut env = at(gx, gy, h, 0.0);
        assert_eq!(env.step(&[0.0, -1.0]).unwrap().reward, 0.0);
    }

    #[test]
    fn steering_right_turns_right_and_braking_stops() {
        let mut env = at(10.0, 0.0, 0.0, 10.0);
        for _ in 0..5 {
            env.step(&[0.5, 0.0]).unwrap();
        }
        assert!(env.w.heading < 0.0 && env.w.y < 0.0, "turned right: {:?}", env.w);
        for _ in 0..30 {
            env.step(&[0.0, -1.0]).unwrap();
        }
        assert_eq!(env.w.speed, 0.0);
    }

    #[test]
    fn the_scripted_driver_reaches_the_goal_on_every_seed() {
        let mut env = LaneChange::new();
        for seed in 0..20 {
            env.reset(Some(seed)).unwrap();
            let (mut ret, mut end) = (0.0, None);
            for _ in 0..MAX_STEPS {
                let a = env.scripted_action();
                let step = env.step(&a).unwrap();
                ret += step.reward;
                if step.terminated || step.truncated {
                    end = Some(step.info[3].1);
                    break;
                }
            }
            assert_eq!(end, Some(Ending::Goal as u8 as f64 + 1.0), "seed {seed}: return {ret}");
            assert!(ret > 900.0, "seed {seed}: return {ret}");
        }
    }

    #[test]
    fn traffic_in_the_left_lane_follows_the_ego_and_can_be_hit() {
        let opts: Vec<crate::env::EnvOption> = ["traffic=3".parse().unwrap()].to_vec();
        let config = EnvConfig::from_options(&opts).unwrap();
        let mut env = LaneChange::from_config(&config).unwrap();
        assert_eq!(env.spec().observation.dim(), OBS_DIM + 4);
        assert_eq!(env.reset(Some(4)).unwrap().len(), OBS_DIM + 4);
        let state = env.state();
        assert_eq!((state.qpos.len(), state.qvel.len()), (12, 5));
        // The state is the whole future: a copy set to it steps the same.
        let mut twin = LaneChange::from_config(&config).unwrap();
        twin.set_state(&state).unwrap();
        for _ in 0..30 {
            let a = env.step(&[-0.1, 0.5]).unwrap().obs.to_vec();
            assert_eq!(a, twin.step(&[-0.1, 0.5]).unwrap().obs.to_vec());
        }
        // The ego slow in the left lane, 15 m ahead of a car at 9 m/s: the car brakes behind it.
        let (lx, ly, h) = road_point(30.0, GOAL_D);
        let place = |env: &mut LaneChange, car_s: f64| {
            let p = vec![lx, ly, h, 1e6, 0.0, 50.0, car_s, 9.0, -500.0, 9.0, -600.0, 9.0];
            env.set_state(&PhysicsState { qpos: p, qvel: vec![2.0, 0.0, 9.0, 9.0, 9.0] }).unwrap();
        };
        place(&mut env, 15.0);
        for _ in 0..10 {
            env.step(&[0.0, 0.0]).unwrap();
        }
        assert!(env.traffic[0].speed < 7.0, "it braked: {:?}", env.traffic[0]);
        assert!(env.traffic[0].s < 30.0 - CAR_LENGTH, "and did not drive into the ego");
        // A car right beside the ego is a collision.
        place(&mut env, 29.0);
        let step = env.step(&[0.0, 0.0]).unwrap();
        assert_eq!((step.reward, step.info[3].1), (-30.0, Ending::info_value(Some(Ending::Collision))));
        let too_many = EnvConfig::from_options(&["traffic=9".parse().unwrap()]).unwrap();
        assert!(LaneChange::from_config(&too_many).err().unwrap().to_string().contains("traffic"));
    }

    #[test]
    fn the_time_limit_truncates_a_car_that_stands_still() {
        let mut env = LaneChange::new();
        env.reset(Some(1)).unwrap();
        env.w.lead_s = 1e6;
        for t in 1..=MAX_STEPS {
            let step = env.step(&[0.0, -1.0]).unwrap();
            assert!(!step.terminated);
            assert_eq!(step.truncated, t == MAX_STEPS);
        }
    }
}
