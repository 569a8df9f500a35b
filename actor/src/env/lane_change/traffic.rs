//! Optional traffic in the left lane (`--env-config traffic=N`): cars that follow the
//! Intelligent Driver Model (Treiber, Hennecke & Helbing 2000) behind whoever is ahead of them
//! in that lane, the ego included once it is there. The lane change then needs a gap.

use rand::Rng;

use super::{CAR_LENGTH, CAR_WIDTH, LANE_WIDTH};
use crate::env::EnvRng;

pub const MAX_CARS: usize = 8;
/// IDM's maximum acceleration and comfortable braking (m/s²), jam distance (m), time headway (s):
/// the textbook values for city traffic.
const A_MAX: f64 = 1.5;
const B: f64 = 2.0;
const S0: f64 = 2.0;
const HEADWAY: f64 = 1.5;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Car {
    /// Arc length along the road; the car keeps the left lane's centre.
    pub s: f64,
    pub speed: f64,
    /// IDM's desired speed.
    pub desired: f64,
}

/// IDM's acceleration at `speed` with `gap` metres (bumper to bumper) to a leader closing at
/// `closing` m/s (own speed minus the leader's).
fn idm(speed: f64, desired: f64, gap: f64, closing: f64) -> f64 {
    let free = 1.0 - (speed / desired).powi(4);
    if !gap.is_finite() {
        return A_MAX * free;
    }
    let wanted = S0 + (speed * HEADWAY + speed * closing / (2.0 * (A_MAX * B).sqrt())).max(0.0);
    A_MAX * (free - (wanted / gap.max(0.1)).powi(2))
}

/// `n` cars spread along the left lane around the ego's start, 25 m apart give or take 5.
pub fn spawn(n: usize, rng: &mut EnvRng) -> Vec<Car> {
    (0..n)
        .map(|i| {
            let desired = rng.random_range(7.0..10.0);
            Car { s: -30.0 + 25.0 * i as f64 + rng.random_range(-5.0..5.0), speed: desired * rng.random_range(0.8..1.0), desired }
        })
        .collect()
}

/// Is a point `(s, d)` of the road in the left lane, as far as the traffic is concerned?
pub fn in_left_lane(d: f64) -> bool {
    d > LANE_WIDTH / 2.0
}

/// One step of every car: accelerations from the same moment, then integration. `ego` is the
/// ego's `(s, speed)` when it is in the left lane.
pub fn step(cars: &mut [Car], ego: Option<(f64, f64)>, dt: f64) {
    let accels: Vec<f64> = cars
        .iter()
        .map(|c| {
            let others = cars.iter().filter(|o| o.s > c.s).map(|o| (o.s, o.speed));
            let leader = others.chain(ego.filter(|e| e.0 > c.s)).min_by(|a, b| a.0.total_cmp(&b.0));
            match leader {
                Some((s, v)) => idm(c.speed, c.desired, s - c.s - CAR_LENGTH, c.speed - v),
                None => idm(c.speed, c.desired, f64::INFINITY, 0.0),
            }
        })
        .collect();
    for (c, a) in cars.iter_mut().zip(accels) {
        c.s += c.speed * dt;
        c.speed = (c.speed + a * dt).max(0.0);
    }
}

/// Does the ego at `(s, d)` touch a car?
pub fn hits(cars: &[Car], s: f64, d: f64) -> bool {
    cars.iter().any(|c| (s - c.s).abs() < CAR_LENGTH && (d - LANE_WIDTH).abs() < CAR_WIDTH)
}

/// Four observation values: the nearest car ahead and behind in the left lane, each as its gap
/// (/50 m, clamped to ±1) and its speed relative to the ego's (/20 m/s); ±1 and 0 when none.
pub fn features(cars: &[Car], s: f64, speed: f64, max_speed: f64) -> [f64; 4] {
    let ahead = cars.iter().filter(|c| c.s >= s).min_by(|a, b| a.s.total_cmp(&b.s));
    let behind = cars.iter().filter(|c| c.s < s).max_by(|a, b| a.s.total_cmp(&b.s));
    let f = |c: Option<&Car>, none: f64| {
        c.map_or((none, 0.0), |c| (((c.s - s) / 50.0).clamp(-1.0, 1.0), (c.speed - speed) / max_speed))
    };
    let (a, b) = (f(ahead, 1.0), f(behind, -1.0));
    [a.0, a.1, b.0, b.1]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idm_cruises_free_and_brakes_behind_a_slow_leader() {
        assert!((idm(0.0, 10.0, f64::INFINITY, 0.0) - A_MAX).abs() < 1e-12, "full throttle from rest");
        assert!(idm(10.0, 10.0, f64::INFINITY, 0.0).abs() < 1e-12, "no acceleration at the desired speed");
        assert!(idm(10.0, 10.0, 8.0, 5.0) < -B, "hard braking closing in on a near leader");
        let mut cars = vec![Car { s: 0.0, speed: 9.0, desired: 9.0 }];
        let free = {
            let mut c = cars.clone();
            step(&mut c, None, 0.1);
            c[0].speed
        };
        step(&mut cars, Some((12.0, 2.0)), 0.1);
        assert!(cars[0].speed < free - 0.2, "an ego 12 m ahead at 2 m/s makes it brake: {} vs {free}", cars[0].speed);
    }
}
