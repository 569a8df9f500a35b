//! Picture observations with each frame kept once, as DrQ-v2's replay does: a stacked
//! observation (`frame_stack=K`) is K references to stored frames, and a transition's `obs` and
//! `next_obs` share the K − 1 frames they have in common, as consecutive transitions share
//! theirs. A 64×64×3 frame is 12 KiB; with K = 3 a transition then costs about one frame and
//! 2K ids, where two stacked observations as bytes cost 6 frames.
//!
//! Frames are found again by their bytes, not by the env's word: each new frame is compared
//! with the ones the transition is expected to share (the last transition's `next_obs`, its own
//! `obs`), then with the newest few stored. A frame that matches none is stored anew, so
//! interleaved senders (several actors) cost memory, never correctness.

use std::collections::VecDeque;

/// Where a picture's frames lie: `pixels` positions, each `frames` groups of `channels`
/// values, one group a frame (the layout of `actor`'s frame stack).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameLayout {
    pub pixels: usize,
    pub channels: usize,
    pub frames: usize,
}

impl FrameLayout {
    pub fn obs_dim(&self) -> usize {
        self.pixels * self.channels * self.frames
    }

    /// Values (bytes) in one frame.
    pub fn frame_len(&self) -> usize {
        self.pixels * self.channels
    }

    /// Frame `f` of the stacked observation `obs`, as bytes (values are whole numbers 0–255).
    fn split(&self, obs: &[f32], f: usize, out: &mut Vec<u8>) {
        let (c, stride) = (self.channels, self.channels * self.frames);
        out.clear();
        out.extend(obs.chunks_exact(stride).flat_map(|px| px[f * c..(f + 1) * c].iter().map(|&x| x as u8)));
    }
}

/// Frames newer than this many back are searched for a match beyond the expected ones.
const SEARCH: usize = 8;

/// The stored frames, oldest first, each with the number of observations that refer to it.
#[derive(Clone, Debug)]
pub struct FrameStore {
    layout: FrameLayout,
    /// Id of `frames[0]`; ids only grow.
    first_id: u64,
    frames: VecDeque<Vec<u8>>,
    refs: VecDeque<u32>,
}

impl FrameStore {
    pub fn new(layout: FrameLayout) -> Self {
        Self { layout, first_id: 0, frames: VecDeque::new(), refs: VecDeque::new() }
    }

    pub fn layout(&self) -> FrameLayout {
        self.layout
    }

    /// Frames held (including, briefly, unreferenced ones behind a referenced older one).
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Bytes of picture data held.
    pub fn bytes(&self) -> usize {
        self.frames.len() * self.layout.frame_len()
    }

    fn frame(&self, id: u64) -> &[u8] {
        &self.frames[(id - self.first_id) as usize]
    }

    /// Adds the frames of `obs`, reusing a stored frame with the same bytes (those in `hints`
    /// first, then the newest few), and returns their ids, one per frame, each referenced once
    /// more.
    pub fn insert(&mut self, obs: &[f32], hints: &[u64], scratch: &mut Vec<u8>) -> Vec<u64> {
        let mut ids = Vec::with_capacity(self.layout.frames);
        for f in 0..self.layout.frames {
            self.layout.split(obs, f, scratch);
            let newest = self.first_id + self.frames.len() as u64;
            let recent = (newest.saturating_sub(SEARCH as u64).max(self.first_id)..newest).rev();
            let found = hints
                .iter()
                .copied()
                .chain(ids.iter().copied())
                .chain(recent)
                .find(|&id| id >= self.first_id && id < newest && self.frame(id) == &scratch[..]);
            let id = match found {
                Some(id) => id,
                None => {
                    self.frames.push_back(scratch.clone());
                    self.refs.push_back(0);
                    newest
                }
            };
            self.refs[(id - self.first_id) as usize] += 1;
            ids.push(id);
        }
        ids
    }

    /// One reference fewer to each of `ids`; frames at the front that nothing refers to go.
    pub fn release(&mut self, ids: &[u64]) {
        for &id in ids {
            let r = &mut self.refs[(id - self.first_id) as usize];
            *r = r.saturating_sub(1);
        }
        while self.refs.front() == Some(&0) {
            self.refs.pop_front();
            self.frames.pop_front();
            self.first_id += 1;
        }
    }

    /// The frames as one `len × frame_len` byte array, and the id of the first: what a
    /// checkpoint keeps, with the slots' ids relative to it.
    pub fn export(&self) -> (Vec<u8>, u64) {
        (self.frames.iter().flatten().copied().collect(), self.first_id)
    }

    /// The store [`FrameStore::export`] wrote, referred to by `ids` (relative to its first
    /// frame); refused whole if an id points past the frames or the bytes are not whole frames.
    pub fn import(layout: FrameLayout, bytes: &[u8], ids: &[u64]) -> Result<Self, String> {
        let len = layout.frame_len();
        if len == 0 || bytes.len() % len != 0 {
            return Err(format!("{} bytes of frames are not whole {len}-byte frames", bytes.len()));
        }
        let frames: VecDeque<Vec<u8>> = bytes.chunks_exact(len).map(<[u8]>::to_vec).collect();
        let mut refs = VecDeque::from(vec![0u32; frames.len()]);
        for &id in ids {
            let r = refs.get_mut(id as usize).ok_or_else(|| format!("frame id {id} past the {} frames held", frames.len()))?;
            *r += 1;
        }
        Ok(Self { layout, first_id: 0, frames, refs })
    }

    /// Appends the stacked observation of `ids` to `out`, as f32, in the env's layout.
    pub fn extend_into(&self, ids: &[u64], out: &mut Vec<f32>) {
        self.stack_into(ids, out, f32::from);
    }

    /// The same as bytes.
    pub fn extend_bytes(&self, ids: &[u64], out: &mut Vec<u8>) {
        self.stack_into(ids, out, |b| b);
    }

    fn stack_into<T>(&self, ids: &[u64], out: &mut Vec<T>, value: impl Fn(u8) -> T) {
        let (c, k) = (self.layout.channels, self.layout.frames);
        let frames: Vec<&[u8]> = ids.iter().map(|&id| self.frame(id)).collect();
        out.reserve(self.layout.obs_dim());
        for p in 0..self.layout.pixels {
            for frame in frames.iter().take(k) {
                out.extend(frame[p * c..(p + 1) * c].iter().map(|&b| value(b)));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two pixels, two channels, a stack of 3: frame f of step t holds (10t + f) everywhere.
    fn stack(layout: FrameLayout, newest: &[u8]) -> Vec<f32> {
        // newest[j]: the value of slot j's frame.
        let mut obs = Vec::new();
        for _ in 0..layout.pixels {
            for &v in newest {
                obs.extend(std::iter::repeat_n(v as f32, layout.channels));
            }
        }
        obs
    }

    #[test]
    fn stacks_share_frames_and_come_back_as_they_went_in() {
        let layout = FrameLayout { pixels: 2, channels: 2, frames: 3 };
        let mut store = FrameStore::new(layout);
        let mut scratch = Vec::new();
        // An episode: the reset repeats its first frame in every slot, then each step shifts.
        let steps: Vec<Vec<u8>> = vec![vec![1, 1, 1], vec![1, 1, 2], vec![1, 2, 3], vec![2, 3, 4]];
        let mut prev_next: Vec<u64> = Vec::new();
        let mut kept = Vec::new();
        for w in steps.windows(2) {
            let (obs, next) = (stack(layout, &w[0]), stack(layout, &w[1]));
            let o = store.insert(&obs, &prev_next, &mut scratch);
            let n = store.insert(&next, &o, &mut scratch);
            let mut back = Vec::new();
            store.extend_into(&o, &mut back);
            assert_eq!(back, obs);
            back.clear();
            store.extend_into(&n, &mut back);
            assert_eq!(back, next);
            prev_next = n.clone();
            kept.push((o, n));
        }
        // Frames 1, 2, 3, 4: each stored once for 3 transitions of 2 stacks of 3.
        assert_eq!(store.len(), 4);
        // Releasing the oldest transition frees nothing still referred to.
        let (o, n) = kept.remove(0);
        store.release(&o);
        store.release(&n);
        assert_eq!(store.len(), 4, "frame 1 is still in the second transition's obs");
        for (o, n) in kept {
            store.release(&o);
            store.release(&n);
        }
        assert!(store.is_empty());
    }

    #[test]
    fn an_unmatched_frame_is_stored_anew() {
        let layout = FrameLayout { pixels: 1, channels: 1, frames: 1 };
        let mut store = FrameStore::new(layout);
        let mut scratch = Vec::new();
        let ids: Vec<u64> = (0..20u8).map(|v| store.insert(&[v as f32], &[], &mut scratch)[0]).collect();
        assert_eq!(ids, (0..20).collect::<Vec<u64>>());
        // Beyond the search window, an old frame's bytes are stored again: memory, not error.
        let again = store.insert(&[0.0], &[], &mut scratch)[0];
        assert_eq!(again, 20);
        let mut back = Vec::new();
        store.extend_into(&[again, 3], &mut back);
        assert_eq!(back, vec![0.0]);
    }
}
