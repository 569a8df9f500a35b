//! Observation and action spaces: what an actor tells a learner about its environment.

use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SpaceError {
    #[error("space bounds have different lengths: low has {low}, high has {high}")]
    LengthMismatch { low: usize, high: usize },
    #[error("space bound {index} is invalid: low {low} > high {high} or NaN")]
    BadBound { index: usize, low: f64, high: f64 },
}

/// A box `[low, high]` in R^n. Bounds may be infinite, never NaN, and `low <= high`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawBox", into = "RawBox")]
pub struct BoxSpace {
    low: Vec<f64>,
    high: Vec<f64>,
}

#[derive(Serialize, Deserialize)]
struct RawBox {
    low: Vec<f64>,
    high: Vec<f64>,
}

impl TryFrom<RawBox> for BoxSpace {
    type Error = SpaceError;
    fn try_from(raw: RawBox) -> Result<Self, SpaceError> {
        BoxSpace::new(raw.low, raw.high)
    }
}

impl From<BoxSpace> for RawBox {
    fn from(b: BoxSpace) -> Self {
        RawBox { low: b.low, high: b.high }
    }
}

impl BoxSpace {
    pub fn new(low: Vec<f64>, high: Vec<f64>) -> Result<Self, SpaceError> {
        if low.len() != high.len() {
            return Err(SpaceError::LengthMismatch { low: low.len(), high: high.len() });
        }
        for (index, (&l, &h)) in low.iter().zip(&high).enumerate() {
            // `!(l <= h)` is also true when either is NaN.
            if !(l <= h) {
                return Err(SpaceError::BadBound { index, low: l, high: h });
            }
        }
        Ok(Self { low, high })
    }

    /// The unbounded box, as gymnasium's MuJoCo observation spaces are.
    pub fn unbounded(dim: usize) -> Self {
        Self { low: vec![f64::NEG_INFINITY; dim], high: vec![f64::INFINITY; dim] }
    }

    pub fn dim(&self) -> usize {
        self.low.len()
    }

    pub fn low(&self) -> &[f64] {
        &self.low
    }

    pub fn high(&self) -> &[f64] {
        &self.high
    }

    pub fn contains(&self, x: &[f64]) -> bool {
        x.len() == self.dim() && x.iter().zip(&self.low).zip(&self.high).all(|((&v, &l), &h)| l <= v && v <= h)
    }
}

/// What a learner needs to know to build networks for an environment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvSpec {
    /// The command-line name, e.g. `hopper-v3`.
    pub id: String,
    pub observation: BoxSpace,
    pub action: BoxSpace,
    /// Steps after which an episode is truncated (gymnasium's TimeLimit).
    pub max_episode_steps: u32,
}

#[cfg(test)]
mod tests;
