//! The SVL Simulator's message shapes (SPEC §7), written from the protocol's description.
//! Vectors are Unity's: left-handed, y up, z forward at yaw 0, yaw (rotation.y) in degrees
//! clockwise seen from above.

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Vec3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Vec3 {
    pub const fn new(x: f64, y: f64, z: f64) -> Self {
        Self { x, y, z }
    }

    /// Distance in the ground plane (x, z): heights differ on real maps and are not driving.
    pub fn ground_distance(self, o: Vec3) -> f64 {
        (self.x - o.x).hypot(self.z - o.z)
    }

    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub position: Vec3,
    /// Euler angles in degrees; `y` is the yaw.
    pub rotation: Vec3,
}

impl Transform {
    /// The unit vector the transform faces, in the ground plane.
    pub fn forward(&self) -> (f64, f64) {
        let yaw = self.rotation.y.to_radians();
        (yaw.sin(), yaw.cos())
    }

    /// The unit vector to its right, in the ground plane.
    pub fn right(&self) -> (f64, f64) {
        let yaw = self.rotation.y.to_radians();
        (yaw.cos(), -yaw.sin())
    }
}

/// An agent's state as `agent/state/get` answers and `agent/state/set` takes it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    pub transform: Transform,
    pub velocity: Vec3,
    pub angular_velocity: Vec3,
}

impl AgentState {
    pub fn speed(&self) -> f64 {
        self.velocity.x.hypot(self.velocity.z)
    }

    pub fn is_finite(&self) -> bool {
        [self.transform.position, self.transform.rotation, self.velocity, self.angular_velocity].iter().all(|v| v.is_finite())
    }
}

/// `vehicle/apply_control`'s control; the simulator drives with steering and throttle − braking.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Control {
    pub steering: f64,
    pub throttle: f64,
    pub braking: f64,
    pub reverse: bool,
    pub handbrake: bool,
}

impl Control {
    /// The task's 2-d action: steering −1 (full left) … 1, accel (0, 1] throttle with no brake,
    /// [−1, 0) brake with no throttle.
    pub fn from_action(steering: f64, accel: f64) -> Self {
        let accel = accel.clamp(-1.0, 1.0);
        Self {
            steering: steering.clamp(-1.0, 1.0),
            throttle: accel.max(0.0),
            braking: (-accel).max(0.0),
            reverse: false,
            handbrake: false,
        }
    }
}

/// What pauses a `simulator/run`. Only collisions matter to the task; the rest are read so that
/// a batch of them parses, and skipped.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Event {
    Collision {
        agent: String,
        #[serde(default)]
        other: Option<String>,
        #[serde(default)]
        contact: Option<Vec3>,
    },
    #[serde(other)]
    Other,
}

/// `simulator/run`'s and `simulator/continue`'s result: null when the run is over, else the
/// events that paused it.
#[derive(Debug, Deserialize)]
pub struct Events {
    pub events: Vec<Event>,
}

/// A sensor as `vehicle/sensors/get` lists it.
#[derive(Clone, Debug, Deserialize)]
pub struct Sensor {
    pub uid: String,
    pub name: String,
    #[serde(rename = "type")]
    pub kind: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaw_is_clockwise_from_z_in_degrees() {
        let t = Transform { position: Vec3::default(), rotation: Vec3::new(0.0, 90.0, 0.0) };
        let (fx, fz) = t.forward();
        assert!((fx - 1.0).abs() < 1e-12 && fz.abs() < 1e-12, "yaw 90 faces +x");
        let (rx, rz) = t.right();
        assert!(rx.abs() < 1e-12 && (rz + 1.0).abs() < 1e-12, "and its right is -z");
    }

    #[test]
    fn the_accel_value_splits_into_throttle_or_brake() {
        assert_eq!(Control::from_action(0.3, 0.5), Control { steering: 0.3, throttle: 0.5, ..Default::default() });
        assert_eq!(Control::from_action(-2.0, -0.25), Control { steering: -1.0, braking: 0.25, ..Default::default() });
    }

    #[test]
    fn events_parse_and_unknown_kinds_are_skipped() {
        let e: Events = serde_json::from_str(
            r#"{"events": [{"type": "collision", "agent": "a1", "other": null, "contact": {"x": 1, "y": 0, "z": 2}},
                           {"type": "lane_change", "agent": "a1"}, {"type": "custom", "agent": "a1", "kind": "k", "context": {}}]}"#,
        )
        .unwrap();
        assert_eq!(e.events[0], Event::Collision { agent: "a1".into(), other: None, contact: Some(Vec3::new(1.0, 0.0, 2.0)) });
        assert_eq!(e.events[1..], [Event::Other, Event::Other]);
    }
}
