//! The driving task's reward and ends (SPEC §7, the paper's Table 3), shared by the native
//! `lane-change-v0` and the SVL Simulator env so that both pay exactly the same.
//!
//! Two choices Table 3 leaves open, made once here: an unchanged distance within 5 m of the
//! goal earns nothing (the table has factors only for "decrease" and "expand"), and driving
//! more than 5 m past the goal ends the episode with no penalty beyond the lost goal reward
//! (otherwise the road beyond pays 2.4 per metre for speeding past the goal).

/// The lane width (m) both envs scale their vector observation by (Shalun's lanes, and the
/// native road's, are 3.5 m).
pub const LANE_WIDTH: f64 = 3.5;
/// The speed (m/s) both envs scale speeds by.
pub const MAX_SPEED: f64 = 20.0;

/// What a driving agent sees, in both driving envs (`--env-config observation=…`): its state as
/// numbers, or a square RGB picture `size` pixels a side (lane-change's bird's-eye view, the
/// SVL ego camera; `image` and `camera` name it alike in both).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Observation {
    Vector,
    Picture { size: u32 },
}

impl Observation {
    /// The `observation` option with the picture's `image_size`, which must lie in
    /// 8..=`max_size`; an error names the option at fault.
    pub fn parse(kind: &str, size: u32, max_size: u32) -> Result<Self, (&'static str, String)> {
        match kind {
            "vector" => Ok(Self::Vector),
            "image" | "camera" if (8..=max_size).contains(&size) => Ok(Self::Picture { size }),
            "image" | "camera" => Err(("image_size", format!("{size}: must be 8 to {max_size} pixels"))),
            other => Err(("observation", format!("'{other}': expected 'vector' or 'image' (alike: 'camera')"))),
        }
    }
}

pub const NEAR_GOAL: f64 = 5.0;
pub const AT_GOAL: f64 = 2.0;
pub const NEAR_GOAL_STEPS: u32 = 10;
pub const CRASH: f64 = -30.0;
pub const LANE_COST: f64 = 1.4;
pub const PROGRESS_PAY: f64 = 2.4;

/// Why a step ended the episode, if it did. `as u8 + 1` is the `ending` info value (0: none).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Ending {
    Collision,
    OppositeLane,
    Goal,
    /// Ten steps within 5 m of the goal without reaching 2 m.
    NearGoalLimit,
    /// More than 5 m past the goal along the road.
    MissedGoal,
}

impl Ending {
    pub fn info_value(ending: Option<Ending>) -> f64 {
        ending.map_or(0.0, |e| e as u8 as f64 + 1.0)
    }
}

/// What one step did, measured by the env.
#[derive(Clone, Copy, Debug)]
pub struct Outcome {
    pub collided: bool,
    /// The ego crossed the double yellow line into the opposite lane.
    pub opposite_lane: bool,
    /// Metres to the centre of the nearest lane of the ego's direction.
    pub lane_distance: f64,
    /// Metres driven this step.
    pub travelled: f64,
    /// Metres to the goal after the step.
    pub goal_distance: f64,
    /// More than [`NEAR_GOAL`] metres past the goal along the road.
    pub past_goal: bool,
}

/// The counters Table 3's goal rule needs: they decide future rewards, so they are env state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GoalCounter {
    pub near_steps: u32,
    /// Distance to the goal after the last step.
    pub last_distance: f64,
}

impl GoalCounter {
    pub fn new(goal_distance: f64) -> Self {
        Self { near_steps: 0, last_distance: goal_distance }
    }

    /// The step's reward and, if it ended the episode, why.
    pub fn reward(&mut self, o: &Outcome) -> (f64, Option<Ending>) {
        let goal = o.goal_distance;
        let out = if o.collided {
            (CRASH, Some(Ending::Collision))
        } else if o.opposite_lane {
            (CRASH, Some(Ending::OppositeLane))
        } else if goal <= AT_GOAL {
            (400.0 / (goal + 1.0), Some(Ending::Goal))
        } else if goal <= NEAR_GOAL {
            self.near_steps += 1;
            let sign = match goal.partial_cmp(&self.last_distance) {
                Some(std::cmp::Ordering::Less) => 1.0,
                Some(std::cmp::Ordering::Greater) => -0.5,
                _ => 0.0,
            };
            let end = (self.near_steps >= NEAR_GOAL_STEPS).then_some(Ending::NearGoalLimit);
            (sign * 400.0 / (goal + 1.0), end)
        } else {
            let missed = o.past_goal.then_some(Ending::MissedGoal);
            (-LANE_COST * o.lane_distance + PROGRESS_PAY * o.travelled, missed)
        };
        self.last_distance = goal;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn driving(goal_distance: f64) -> Outcome {
        Outcome { collided: false, opposite_lane: false, lane_distance: 0.5, travelled: 1.0, goal_distance, past_goal: false }
    }

    #[test]
    fn crashes_come_before_the_goal_and_the_goal_before_the_lane_terms() {
        let mut g = GoalCounter::new(50.0);
        assert_eq!(g.reward(&Outcome { collided: true, ..driving(1.0) }), (CRASH, Some(Ending::Collision)));
        assert_eq!(g.reward(&Outcome { opposite_lane: true, ..driving(1.0) }), (CRASH, Some(Ending::OppositeLane)));
        assert_eq!(g.reward(&driving(1.0)), (200.0, Some(Ending::Goal)));
        let (r, end) = GoalCounter::new(50.0).reward(&driving(40.0));
        assert!((r - (-1.4 * 0.5 + 2.4)).abs() < 1e-12 && end.is_none());
        assert_eq!(GoalCounter::new(50.0).reward(&Outcome { past_goal: true, ..driving(40.0) }).1, Some(Ending::MissedGoal));
    }

    #[test]
    fn near_the_goal_closing_pays_moving_away_costs_half_and_ten_steps_end_it() {
        let mut g = GoalCounter::new(6.0);
        assert_eq!(g.reward(&driving(4.0)), (80.0, None));
        assert_eq!(g.reward(&driving(4.0)), (0.0, None));
        assert_eq!(g.reward(&driving(4.5)), (-0.5 * 400.0 / 5.5, None));
        for _ in 3..9 {
            assert!(g.reward(&driving(4.5)).1.is_none());
        }
        assert_eq!((g.near_steps, g.reward(&driving(4.5)).1), (9, Some(Ending::NearGoalLimit)));
    }
}
