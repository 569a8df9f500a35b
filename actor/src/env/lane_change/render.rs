//! The image observation: an egocentric bird's-eye view (ahead is up, the ego near the bottom
//! centre), as highway-env and most driving benchmarks draw it. A front camera would need a
//! 3-d renderer for the same information (where the road, the lines, the slow car and the goal
//! are); this costs one road projection per pixel.

use super::traffic::Car;
use super::{CAR_LENGTH, CAR_WIDTH, GOAL_D, GOAL_S, KERB, LANE_WIDTH, World, YELLOW, project, road_point};

/// Metres the picture spans, side to side and bottom to top.
const SPAN: f64 = 48.0;
/// The ego's row, as a share of the height from the top: most of the view is ahead.
const EGO_ROW: f64 = 7.0 / 8.0;

const GRASS: [u8; 3] = [40, 110, 40];
const KERB_STONE: [u8; 3] = [200, 200, 200];
const ROAD: [u8; 3] = [80, 80, 80];
const ONCOMING: [u8; 3] = [60, 60, 60];
const DASH: [u8; 3] = [230, 230, 230];
const YELLOW_LINE: [u8; 3] = [230, 200, 40];
const EGO: [u8; 3] = [220, 40, 40];
const SLOW_CAR: [u8; 3] = [40, 80, 220];
const GOAL: [u8; 3] = [40, 230, 80];
const TRAFFIC: [u8; 3] = [240, 140, 20];

/// Fills `out` with `size`² RGB values (0..255, row-major HWC).
pub(super) fn draw(w: &World, traffic: &[Car], size: u32, out: &mut Vec<f64>) {
    let n = size as usize;
    out.clear();
    out.reserve(n * n * 3);
    let m = SPAN / size as f64;
    let (cos, sin) = (w.heading.cos(), w.heading.sin());
    let (gx, gy, _) = road_point(GOAL_S, GOAL_D);
    for r in 0..n {
        let ahead = (size as f64 * EGO_ROW - r as f64 - 0.5) * m;
        for c in 0..n {
            let left = (size as f64 / 2.0 - c as f64 - 0.5) * m;
            let colour = if ahead.abs() < CAR_LENGTH / 2.0 && left.abs() < CAR_WIDTH / 2.0 {
                EGO
            } else {
                let x = w.x + ahead * cos - left * sin;
                let y = w.y + ahead * sin + left * cos;
                ground(w, traffic, x, y, gx, gy, m)
            };
            out.extend(colour.map(f64::from));
        }
    }
}

/// `m`: metres per pixel; the lines are drawn at least a pixel wide so that a small picture
/// cannot miss them between two pixel centres.
fn ground(w: &World, traffic: &[Car], x: f64, y: f64, gx: f64, gy: f64, m: f64) -> [u8; 3] {
    let line = (m / 2.0).max(0.15);
    if (x - gx).hypot(y - gy) < 1.2 {
        return GOAL;
    }
    let (s, d, _) = project(x, y);
    if (s - w.lead_s).abs() < CAR_LENGTH / 2.0 && d.abs() < CAR_WIDTH / 2.0 {
        SLOW_CAR
    } else if traffic.iter().any(|c| (s - c.s).abs() < CAR_LENGTH / 2.0 && (d - LANE_WIDTH).abs() < CAR_WIDTH / 2.0) {
        TRAFFIC
    } else if d < KERB - 2.0 * line || d > YELLOW + 2.0 * LANE_WIDTH {
        GRASS
    } else if d < KERB {
        KERB_STONE
    } else if (d - YELLOW).abs() < line {
        YELLOW_LINE
    } else if d > YELLOW {
        ONCOMING
    } else if (d - LANE_WIDTH / 2.0).abs() < line * 0.8 && s.rem_euclid(6.0) < 3.0 {
        DASH
    } else {
        ROAD
    }
}

#[cfg(test)]
mod tests {
    use super::super::{EnvConfig, LaneChange};
    use super::*;
    use crate::env::Env;

    fn pixel(obs: &[f64], size: usize, r: usize, c: usize) -> [u8; 3] {
        let i = (r * size + c) * 3;
        [obs[i] as u8, obs[i + 1] as u8, obs[i + 2] as u8]
    }

    fn colours(obs: &[f64]) -> Vec<[u8; 3]> {
        obs.chunks_exact(3).map(|p| [p[0] as u8, p[1] as u8, p[2] as u8]).collect()
    }

    #[test]
    fn the_picture_shows_the_ego_the_lines_the_slow_car_and_later_the_goal() {
        let opts: Vec<crate::env::EnvOption> =
            ["observation=image", "image_size=64"].iter().map(|s| s.parse().unwrap()).collect();
        let mut env = LaneChange::from_config(&EnvConfig::from_options(&opts).unwrap()).unwrap();
        assert_eq!(env.spec().observation.dim(), 64 * 64 * 3);
        let obs = env.reset(Some(0)).unwrap().to_vec();
        assert_eq!(obs.len(), 64 * 64 * 3);
        assert_eq!(pixel(&obs, 64, 56, 32), EGO, "the ego at the bottom centre");
        let seen = colours(&obs);
        for (what, c) in [
            ("yellow line", YELLOW_LINE),
            ("kerb", KERB_STONE),
            ("dashes", DASH),
            ("slow car", SLOW_CAR),
            ("oncoming lanes", ONCOMING),
        ] {
            assert!(seen.contains(&c), "{what} missing");
        }
        assert!(!seen.contains(&GOAL), "the goal is 90 m away");
        // The scripted driver's episode: the goal comes into view before the end.
        let mut goal_seen = false;
        for _ in 0..400 {
            let a = env.scripted_action();
            let step = env.step(&a).unwrap();
            goal_seen |= colours(step.obs).contains(&GOAL);
            if step.terminated || step.truncated {
                break;
            }
        }
        assert!(goal_seen);
        let bad: Vec<crate::env::EnvOption> = ["observation=image", "image_size=4"].iter().map(|s| s.parse().unwrap()).collect();
        let err = LaneChange::from_config(&EnvConfig::from_options(&bad).unwrap()).err().unwrap().to_string();
        assert!(err.contains("image_size") && err.contains("lane-change-v0"), "{err}");
    }
}
