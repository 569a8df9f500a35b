//! How a candidate action is valued, and how the features are weighted, so that candidates at one
//! state can be told apart (the paper's centroid values put most of them in one cluster).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// Where a candidate's value comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum Valuation {
    /// Its nearest centroid's mean η (paper Eq. 9).
    #[default]
    Cluster,
    /// The mean η of its `k` nearest clustering-buffer members in the (scaled, weighted) feature
    /// space: a k-NN regression of η that moves with the action at a fixed state.
    Knn(usize),
    /// Minus its mean distance to the `k` nearest expert members: closeness to what the expert
    /// did in the nearest states it visited (needs an expert part in the buffer).
    ExpertKnn(usize),
}

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("valuation '{0}' must be cluster, knn:K or expert-knn:K with K >= 1 (e.g. knn:16)")]
pub struct ValuationError(String);

impl FromStr for Valuation {
    type Err = ValuationError;
    fn from_str(s: &str) -> Result<Self, ValuationError> {
        match s.split_once(':') {
            None if s == "cluster" => Ok(Valuation::Cluster),
            Some((kind @ ("knn" | "expert-knn"), k)) => match k.parse::<usize>() {
                Ok(k) if k >= 1 && kind == "knn" => Ok(Valuation::Knn(k)),
                Ok(k) if k >= 1 => Ok(Valuation::ExpertKnn(k)),
                _ => Err(ValuationError(s.into())),
            },
            _ => Err(ValuationError(s.into())),
        }
    }
}

impl TryFrom<String> for Valuation {
    type Error = ValuationError;
    fn try_from(s: String) -> Result<Self, ValuationError> {
        s.parse()
    }
}

impl From<Valuation> for String {
    fn from(v: Valuation) -> String {
        v.to_string()
    }
}

impl fmt::Display for Valuation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Valuation::Cluster => f.write_str("cluster"),
            Valuation::Knn(k) => write!(f, "knn:{k}"),
            Valuation::ExpertKnn(k) => write!(f, "expert-knn:{k}"),
        }
    }
}

/// The share of the squared distance the action block carries, in (0, 1). After z-scoring each
/// dimension adds one unit on average, so an unweighted hopper point gives its 3 action
/// dimensions 3/14 of the distance; candidates that share a state then differ too little to
/// leave its cluster.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "f32", into = "f32")]
pub struct ActionWeight(f32);

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("action_weight must be in (0, 1), got {0}")]
pub struct ActionWeightError(f32);

impl TryFrom<f32> for ActionWeight {
    type Error = ActionWeightError;
    fn try_from(w: f32) -> Result<Self, ActionWeightError> {
        if w > 0.0 && w < 1.0 { Ok(ActionWeight(w)) } else { Err(ActionWeightError(w)) }
    }
}

impl From<ActionWeight> for f32 {
    fn from(w: ActionWeight) -> f32 {
        w.0
    }
}

impl FromStr for ActionWeight {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let w: f32 = s.parse().map_err(|_| format!("action_weight '{s}' is not a number"))?;
        ActionWeight::try_from(w).map_err(|e| e.to_string())
    }
}

impl ActionWeight {
    /// Per-dimension factors that give the action block this share of a unit-variance point's
    /// squared distance while keeping the total (`obs_dim + act_dim`), so distance thresholds
    /// keep their scale.
    pub fn factors(self, obs_dim: usize, act_dim: usize) -> (f32, f32) {
        let d = (obs_dim + act_dim) as f32;
        let w = self.0;
        (((1.0 - w) * d / obs_dim.max(1) as f32).sqrt(), (w * d / act_dim.max(1) as f32).sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_prints_its_forms() {
        assert_eq!("cluster".parse(), Ok(Valuation::Cluster));
        assert_eq!("knn:16".parse(), Ok(Valuation::Knn(16)));
        assert_eq!("expert-knn:4".parse(), Ok(Valuation::ExpertKnn(4)));
        assert_eq!(Valuation::ExpertKnn(4).to_string(), "expert-knn:4");
        for bad in ["knn:0", "knn", "knn:x", "nearest:3", "expert-knn:0", ""] {
            assert!(bad.parse::<Valuation>().is_err(), "{bad}");
        }
        assert_eq!(Valuation::Knn(8).to_string(), "knn:8");
        assert!("1.0".parse::<ActionWeight>().is_err() && "0".parse::<ActionWeight>().is_err());
        assert!("nan".parse::<ActionWeight>().is_err());
    }

    #[test]
    fn weights_give_the_action_block_its_share() {
        let (s, a) = ActionWeight(0.5).factors(11, 3);
        // Unit-variance dimensions: the blocks carry 11 s² and 3 a² of the squared distance.
        let (obs, act) = (11.0 * s * s, 3.0 * a * a);
        assert!((act / (obs + act) - 0.5).abs() < 1e-6 && (obs + act - 14.0).abs() < 1e-4);
        // The natural share is the identity.
        let (s, a) = ActionWeight(3.0 / 14.0).factors(11, 3);
        assert!((s - 1.0).abs() < 1e-6 && (a - 1.0).abs() < 1e-6);
    }
}
