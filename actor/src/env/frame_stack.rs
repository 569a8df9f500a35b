//! `--env-config frame_stack=K`: a picture env whose observation is its last K pictures, stacked
//! along the channels (oldest first, channels last as every picture here), so a policy that
//! sees one observation can read motion. At a reset every slot holds the first picture.

use super::{Env, EnvError, EnvSnapshot, PhysicsState, Picture, Step};
use proto::EnvSpec;
use proto::space::BoxSpace;

pub struct FrameStack {
    inner: Box<dyn Env>,
    k: usize,
    picture: Picture,
    spec: EnvSpec,
    /// The stacked observation: per pixel, K × the inner channels.
    obs: Vec<f64>,
    info: Vec<(&'static str, f64)>,
}

impl FrameStack {
    /// Stacks `k` pictures of `inner`, the env registered as `env` (named in errors).
    pub fn new(inner: Box<dyn Env>, k: usize, env: &'static str) -> Result<Self, EnvError> {
        let id = inner.spec().id.clone();
        let bad = |message: String| EnvError::Option { env, key: "frame_stack".into(), message };
        let Some(picture) = inner.picture() else {
            return Err(bad(format!("{id} observes a vector; frame_stack stacks pictures (e.g. observation=image)")));
        };
        if !(1..=16).contains(&k) {
            return Err(bad(format!("{k}: must be 1 to 16 pictures")));
        }
        let space = &inner.spec().observation;
        let c = picture.channels;
        let repeat =
            |v: &[f64]| -> Vec<f64> { v.chunks_exact(c).flat_map(|px| (0..k).flat_map(move |_| px.iter().copied())).collect() };
        let observation = BoxSpace::new(repeat(space.low()), repeat(space.high())).map_err(|e| bad(e.to_string()))?;
        let spec = EnvSpec { observation, ..inner.spec().clone() };
        let picture = Picture { channels: c * k, frames: picture.frames * k, ..picture };
        Ok(Self { inner, k, picture, spec, obs: Vec::new(), info: Vec::new() })
    }

    /// Every slot holds `frame`: the start of an episode.
    fn fill(&mut self, frame: &[f64]) {
        let (c, k) = (self.picture.channels / self.k, self.k);
        self.obs.clear();
        self.obs.extend(frame.chunks_exact(c).flat_map(|px| (0..k).flat_map(move |_| px.iter().copied())));
    }

    /// Drops each pixel's oldest picture and appends `frame`'s.
    fn push(&mut self, frame: &[f64]) {
        let c = self.picture.channels / self.k;
        let w = self.picture.channels;
        for (px, new) in self.obs.chunks_exact_mut(w).zip(frame.chunks_exact(c)) {
            px.copy_within(c.., 0);
            px[w - c..].copy_from_slice(new);
        }
    }
}

impl Env for FrameStack {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<&[f64], EnvError> {
        let frame = self.inner.reset(seed)?.to_vec();
        self.fill(&frame);
        Ok(&self.obs)
    }

    fn step(&mut self, action: &[f64]) -> Result<Step<'_>, EnvError> {
        let s = self.inner.step(action)?;
        let (reward, terminated, truncated) = (s.reward, s.terminated, s.truncated);
        let frame = s.obs.to_vec();
        self.info.clear();
        self.info.extend_from_slice(s.info);
        self.push(&frame);
        Ok(Step { obs: &self.obs, reward, terminated, truncated, info: &self.info })
    }

    fn state(&self) -> PhysicsState {
        self.inner.state()
    }

    /// A state has no past pictures: every slot holds the picture there, as at a reset.
    fn set_state(&mut self, state: &PhysicsState) -> Result<&[f64], EnvError> {
        let frame = self.inner.set_state(state)?.to_vec();
        self.fill(&frame);
        Ok(&self.obs)
    }

    fn elapsed_steps(&self) -> u32 {
        self.inner.elapsed_steps()
    }

    fn snapshot(&self) -> EnvSnapshot {
        EnvSnapshot { frames: self.obs.clone(), ..self.inner.snapshot() }
    }

    fn restore(&mut self, snapshot: &EnvSnapshot) -> Result<(), EnvError> {
        let want = self.spec.observation.dim();
        if snapshot.frames.len() != want || snapshot.frames.iter().any(|v| !v.is_finite()) {
            let what = format!("frame stack has {} values, expected {want}", snapshot.frames.len());
            return Err(EnvError::Saved { env: self.spec.id.clone(), what });
        }
        self.inner.restore(snapshot)?;
        self.obs.clone_from(&snapshot.frames);
        Ok(())
    }

    fn scripted_action(&self) -> Option<Vec<f64>> {
        self.inner.scripted_action()
    }

    fn exclusive(&self) -> bool {
        self.inner.exclusive()
    }

    fn picture(&self) -> Option<Picture> {
        Some(self.picture)
    }
}

#[cfg(test)]
mod tests {
    use crate::env::{EnvConfig, EnvOption, make_with};

    fn config(pairs: &[&str]) -> EnvConfig {
        let options: Vec<EnvOption> = pairs.iter().map(|p| p.parse().unwrap()).collect();
        EnvConfig::from_options(&options).unwrap()
    }

    /// A bad count names the env it was given for, not "frame_stack".
    #[test]
    fn a_bad_frame_stack_names_the_env() {
        let err = make_with("lane-change-v0", &config(&["observation=image", "frame_stack=two"])).err().unwrap().to_string();
        assert!(err.starts_with("lane-change-v0: --env-config frame_stack: 'two'"), "{err}");
        // The checks FrameStack itself makes, too.
        for (options, says) in
            [(&["frame_stack=2"][..], "observes a vector"), (&["observation=image", "frame_stack=40"], "1 to 16")]
        {
            let err = make_with("lane-change-v0", &config(options)).err().unwrap().to_string();
            assert!(err.starts_with("lane-change-v0: --env-config frame_stack: ") && err.contains(says), "{err}");
        }
    }

    /// Slot j of the stack at step t is the plain env's picture at t − (K − 1 − j), the first
    /// picture standing in before the episode began; a snapshot carries the stack.
    #[test]
    fn the_stack_holds_the_last_k_pictures_and_survives_a_snapshot() {
        let (k, c) = (3, 3);
        let mut stacked = make_with("lane-change-v0", &config(&["observation=image", "image_size=8", "frame_stack=3"])).unwrap();
        let mut plain = make_with("lane-change-v0", &config(&["observation=image", "image_size=8"])).unwrap();
        let p = stacked.picture().unwrap();
        assert_eq!((p.height, p.width, p.channels), (8, 8, 9));
        assert_eq!(stacked.spec().observation.dim(), 8 * 8 * 9);
        let mut history = vec![plain.reset(Some(5)).unwrap().to_vec()];
        let mut obs = stacked.reset(Some(5)).unwrap().to_vec();
        let check = |obs: &[f64], history: &[Vec<f64>]| {
            let t = history.len() - 1;
            for (px, stack) in obs.chunks_exact(k * c).enumerate() {
                for j in 0..k {
                    let past = &history[t.saturating_sub(k - 1 - j)];
                    assert_eq!(&stack[j * c..(j + 1) * c], &past[px * c..(px + 1) * c], "step {t} pixel {px} slot {j}");
                }
            }
        };
        check(&obs, &history);
        let mut twin = make_with("lane-change-v0", &config(&["observation=image", "image_size=8", "frame_stack=3"])).unwrap();
        twin.reset(Some(1)).unwrap();
        for t in 0..6 {
            let a = [0.3, if t % 2 == 0 { 1.0 } else { -0.2 }];
            let s = stacked.step(&a).unwrap();
            obs = s.obs.to_vec();
            history.push(plain.step(&a).unwrap().obs.to_vec());
            check(&obs, &history);
            if t == 2 {
                twin.restore(&stacked.snapshot()).unwrap();
            }
            if t > 2 {
                assert_eq!(twin.step(&a).unwrap().obs, &obs[..], "a restored stack steps the same");
            }
        }
        let mut short = stacked.snapshot();
        short.frames.pop();
        assert!(twin.restore(&short).is_err(), "a snapshot without the whole stack is refused");
        let err = make_with("hopper-v3", &config(&["frame_stack=2"])).err().unwrap().to_string();
        assert!(err.contains("frame_stack"), "{err}");
        let err = make_with("lane-change-v0", &config(&["frame_stack=2"])).err().unwrap().to_string();
        assert!(err.contains("observes a vector"), "{err}");
    }
}
