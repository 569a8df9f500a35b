//! Experience as it travels from actors to the learner.

use serde::{Deserialize, Serialize};

/// One environment step. `next_obs` is the observation the step produced, even when the episode
/// ended there (the auto-reset observation is never stored in its place).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    #[serde(with = "observation")]
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: f32,
    #[serde(with = "observation")]
    pub next_obs: Vec<f32>,
    /// The episode ended in a terminal state: no bootstrapping from `next_obs`.
    pub terminated: bool,
    /// The time limit ended the episode: `next_obs` is still bootstrapped from.
    pub truncated: bool,
}

impl Transition {
    /// The first value of `obs` or `next_obs` that is not a picture's byte (`nets::is_pixel`),
    /// with the field's name: the one test that both the picture replay and the learner's
    /// check of a peer's batch apply, so the second rejects exactly what the first would refuse.
    pub fn not_picture(&self) -> Option<(&'static str, f32)> {
        [("obs", &self.obs), ("next_obs", &self.next_obs)]
            .into_iter()
            .find_map(|(field, values)| values.iter().find(|&&v| !crate::nets::is_pixel(v)).map(|&v| (field, v)))
    }
}

/// An observation on the wire: a picture's whole numbers 0–255 as one byte each, a quarter of
/// their f32s (a 64×64×3 picture: 12 KiB, not 48), anything else as f32. Lossless either way,
/// and decided per observation, so no side needs to know which env it is.
mod observation {
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    enum Packed<'a> {
        F32(std::borrow::Cow<'a, [f32]>),
        U8(Vec<u8>),
    }

    pub fn serialize<S: Serializer>(v: &[f32], s: S) -> Result<S::Ok, S::Error> {
        // The picture replay's test (`nets::is_pixel`: whole and in range), and not −0, so the
        // byte gives back the very bits.
        if !v.is_empty() && v.iter().all(|&x| crate::nets::is_pixel(x) && x.is_sign_positive()) {
            Packed::U8(v.iter().map(|&x| x as u8).collect()).serialize(s)
        } else {
            Packed::F32(std::borrow::Cow::Borrowed(v)).serialize(s)
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        Ok(match Packed::deserialize(d)? {
            Packed::F32(v) => v.into_owned(),
            Packed::U8(v) => v.into_iter().map(f32::from).collect(),
        })
    }
}
