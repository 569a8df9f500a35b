//! The replay buffer: a ring of transitions in flat arrays, sampled uniformly. Picture
//! observations are held as frames, each once ([`crate::frames`]): with `frame_stack=3` a
//! 64×64×3 transition costs about 12 KiB, where two stacked observations as f32 cost 288 KiB.

use proto::Transition;
use proto::nets::io::{ByteArray, ByteWeights};
use proto::nets::{Array, Weights, io};
use rand::Rng;

use crate::frames::{FrameLayout, FrameStore};
use crate::rng::Rng64;

/// A sampled minibatch: row-major `len × dim` arrays.
pub struct Batch {
    pub len: usize,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub next_obs: Vec<f32>,
    /// 1.0 where the transition was terminal, else 0.0.
    pub done: Vec<f32>,
}

#[derive(Clone, Debug)]
pub struct ReplayBuffer {
    obs_dim: usize,
    act_dim: usize,
    capacity: usize,
    len: usize,
    /// Next slot to write.
    head: usize,
    /// Transitions ever inserted.
    inserted: u64,
    obs: Observations,
    action: Vec<f32>,
    reward: Vec<f32>,
    done: Vec<f32>,
}

/// How the observations of the ring's slots are kept.
#[derive(Clone, Debug)]
enum Observations {
    /// Vectors: `obs` and `next_obs` rows of every slot.
    Rows { obs: Vec<f32>, next_obs: Vec<f32> },
    /// Pictures: each slot's `obs` and `next_obs` as `frames` ids each into `store`.
    Frames { store: FrameStore, obs_ids: Vec<u64>, next_ids: Vec<u64>, scratch: Vec<u8> },
}

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("transition has obs {obs}/next_obs {next}/action {act} values, buffer holds {want_obs}/{want_obs}/{want_act}")]
    Shape { obs: usize, next: usize, act: usize, want_obs: usize, want_act: usize },
    #[error("transition's {field}[{index}] is {value}, not a finite number")]
    NotFinite { field: &'static str, index: usize, value: f32 },
    #[error("a picture observation holds a value that is not a whole number in 0–255")]
    NotPicture,
}

impl ReplayBuffer {
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Self {
        let obs = Observations::Rows { obs: Vec::new(), next_obs: Vec::new() };
        Self::with_obs(obs_dim, act_dim, capacity, obs)
    }

    /// A buffer for picture observations laid out as `layout`, each frame kept once.
    pub fn for_pictures(layout: FrameLayout, act_dim: usize, capacity: usize) -> Self {
        let obs = Observations::Frames {
            store: FrameStore::new(layout),
            obs_ids: Vec::new(),
            next_ids: Vec::new(),
            scratch: Vec::new(),
        };
        Self::with_obs(layout.obs_dim(), act_dim, capacity, obs)
    }

    fn with_obs(obs_dim: usize, act_dim: usize, capacity: usize, obs: Observations) -> Self {
        // Grown on demand so a 1M-capacity buffer for a short run costs what it holds.
        Self {
            obs_dim,
            act_dim,
            capacity,
            len: 0,
            head: 0,
            inserted: 0,
            obs,
            action: Vec::new(),
            reward: Vec::new(),
            done: Vec::new(),
        }
    }

    /// Bytes the observations take (picture frames, or the f32 rows).
    pub fn observation_bytes(&self) -> usize {
        match &self.obs {
            Observations::Rows { obs, next_obs } => (obs.len() + next_obs.len()) * 4,
            Observations::Frames { store, obs_ids, next_ids, .. } => store.bytes() + (obs_ids.len() + next_ids.len()) * 8,
        }
    }

    /// The observations of `slot`, `obs` (or `next_obs`), appended to `out`.
    fn extend_obs(&self, slot: usize, next: bool, out: &mut Vec<f32>) {
        let o = self.obs_dim;
        match &self.obs {
            Observations::Rows { obs, next_obs } => {
                out.extend_from_slice(&(if next { next_obs } else { obs })[slot * o..(slot + 1) * o])
            }
            Observations::Frames { store, obs_ids, next_ids, .. } => {
                let k = store.layout().frames;
                let ids = if next { next_ids } else { obs_ids };
                store.extend_into(&ids[slot * k..(slot + 1) * k], out);
            }
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The slot the next transition goes to.
    pub fn head(&self) -> usize {
        self.head
    }

    pub fn inserted(&self) -> u64 {
        self.inserted
    }

    /// Adds `t`, overwriting the oldest transition when full. Malformed input is refused, so
    /// nothing from a buggy or hostile actor reaches the networks.
    pub fn push(&mut self, t: &Transition) -> Result<(), ReplayError> {
        if t.obs.len() != self.obs_dim || t.next_obs.len() != self.obs_dim || t.action.len() != self.act_dim {
            return Err(ReplayError::Shape {
                obs: t.obs.len(),
                next: t.next_obs.len(),
                act: t.action.len(),
                want_obs: self.obs_dim,
                want_act: self.act_dim,
            });
        }
        let fields = [
            ("obs", &t.obs[..]),
            ("next_obs", &t.next_obs[..]),
            ("action", &t.action[..]),
            ("reward", std::slice::from_ref(&t.reward)),
        ];
        for (field, values) in fields {
            if let Some((index, &value)) = values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(ReplayError::NotFinite { field, index, value });
            }
        }
        if let Observations::Frames { .. } = self.obs {
            if t.not_picture().is_some() {
                return Err(ReplayError::NotPicture);
            }
        }
        let done = if t.terminated { 1.0 } else { 0.0 };
        self.put_obs(&t.obs, &t.next_obs);
        if self.len < self.capacity {
            self.action.extend_from_slice(&t.action);
            self.reward.push(t.reward);
            self.done.push(done);
            self.len += 1;
        } else {
            let (i, a) = (self.head, self.act_dim);
            self.action[i * a..(i + 1) * a].copy_from_slice(&t.action);
            self.reward[i] = t.reward;
            self.done[i] = done;
        }
        self.head = (self.head + 1) % self.capacity;
        self.inserted += 1;
        Ok(())
    }

    /// Writes `obs` and `next_obs` into slot `head` (appending while the ring fills).
    fn put_obs(&mut self, obs: &[f32], next: &[f32]) {
        let (i, o, full) = (self.head, self.obs_dim, self.len == self.capacity);
        let last = (i + self.capacity - 1) % self.capacity;
        let has_last = self.len > 0;
        match &mut self.obs {
            Observations::Rows { obs: rows, next_obs } => match full {
                false => {
                    rows.extend_from_slice(obs);
                    next_obs.extend_from_slice(next);
                }
                true => {
                    rows[i * o..(i + 1) * o].copy_from_slice(obs);
                    next_obs[i * o..(i + 1) * o].copy_from_slice(next);
                }
            },
            Observations::Frames { store, obs_ids, next_ids, scratch } => {
                let k = store.layout().frames;
                // The previous transition's next_obs is this obs, within an episode.
                let hints = if has_last { &next_ids[last * k..(last + 1) * k] } else { &[][..] };
                let o_ids = store.insert(obs, hints, scratch);
                let n_ids = store.insert(next, &o_ids, scratch);
                match full {
                    false => {
                        obs_ids.extend_from_slice(&o_ids);
                        next_ids.extend_from_slice(&n_ids);
                    }
                    true => {
                        // Inserted first, released after: frames the two share stay.
                        let old: Vec<u64> =
                            obs_ids[i * k..(i + 1) * k].iter().chain(&next_ids[i * k..(i + 1) * k]).copied().collect();
                        obs_ids[i * k..(i + 1) * k].copy_from_slice(&o_ids);
                        next_ids[i * k..(i + 1) * k].copy_from_slice(&n_ids);
                        store.release(&old);
                    }
                }
            }
        }
    }

    /// The stored transitions as `obs`, `action`, `reward`, `next_obs`, `done` (rows in ring
    /// order): the `f32` ones, and the observations as bytes where the buffer holds pictures.
    pub fn tensors(&self) -> (Weights, ByteWeights) {
        let (o, a, n) = (self.obs_dim, self.act_dim, self.len);
        let array = |shape: Vec<usize>, data: &Vec<f32>| Array { shape, data: data.clone() };
        let mut f32s = Weights::from([
            ("action".to_string(), array(vec![n, a], &self.action)),
            ("reward".to_string(), array(vec![n], &self.reward)),
            ("done".to_string(), array(vec![n], &self.done)),
        ]);
        let mut u8s = ByteWeights::new();
        match &self.obs {
            Observations::Rows { obs, next_obs } => {
                f32s.insert("obs".into(), array(vec![n, o], obs));
                f32s.insert("next_obs".into(), array(vec![n, o], next_obs));
            }
            // The frames once, and each slot's ids relative to the first as little-endian u32s.
            Observations::Frames { store, obs_ids, next_ids, .. } => {
                let (frames, first) = store.export();
                let k = store.layout().frames;
                // The layout's width even with no frame yet, so an empty replay restores too.
                let frame_len = store.layout().frame_len();
                u8s.insert("frames".into(), ByteArray { shape: vec![store.len(), frame_len], data: frames });
                for (name, ids) in [("obs_ids", obs_ids), ("next_ids", next_ids)] {
                    let data = ids.iter().flat_map(|&id| ((id - first) as u32).to_le_bytes()).collect();
                    u8s.insert(name.into(), ByteArray { shape: vec![n, k * 4], data });
                }
            }
        }
        (f32s, u8s)
    }

    /// Puts back what [`ReplayBuffer::tensors`] returned, with the ring's `head` and count of
    /// insertions; a buffer that does not fit this one (dims, capacity, head) is refused whole.
    pub fn restore(&mut self, t: &Weights, bytes: &ByteWeights, head: usize, inserted: u64) -> anyhow::Result<()> {
        let n = t.get("reward").map(|r| r.data.len()).ok_or_else(|| anyhow::anyhow!("missing tensor 'reward'"))?;
        anyhow::ensure!(n <= self.capacity, "holds {n} transitions, more than buffer_size {}", self.capacity);
        // The replay fills in order and then wraps, so a head anywhere else is an edited or
        // foreign state; caught here, it would index past the buffer at the next insert.
        let head_ok = if n < self.capacity { head == n } else { head < n };
        anyhow::ensure!(
            head_ok && inserted >= n as u64,
            "replay_head {head} / replay_inserted {inserted} do not fit a replay of {n} transitions (buffer_size {})",
            self.capacity
        );
        let (o, a) = (self.obs_dim, self.act_dim);
        let take = |name: &str, shape: &[usize]| -> anyhow::Result<Vec<f32>> { Ok(io::take(t, name, shape, true)?.data.clone()) };
        let byte_tensor = |name: &str, shape: &[usize]| -> anyhow::Result<&ByteArray> {
            let b = bytes.get(name).ok_or_else(|| anyhow::anyhow!("missing byte tensor '{name}' (a picture replay)"))?;
            anyhow::ensure!(b.shape == shape, "tensor '{name}' has shape {:?}, expected {shape:?}", b.shape);
            Ok(b)
        };
        let obs = match &self.obs {
            Observations::Rows { .. } => Observations::Rows { obs: take("obs", &[n, o])?, next_obs: take("next_obs", &[n, o])? },
            Observations::Frames { store, .. } => {
                let layout = store.layout();
                let k = layout.frames;
                let frames =
                    bytes.get("frames").ok_or_else(|| anyhow::anyhow!("missing byte tensor 'frames' (a picture replay)"))?;
                anyhow::ensure!(
                    frames.shape.len() == 2 && frames.shape[1] == layout.pixels * layout.channels,
                    "tensor 'frames' has shape {:?}, expected [_, {}]",
                    frames.shape,
                    layout.pixels * layout.channels
                );
                let ids = |name: &str| -> anyhow::Result<Vec<u64>> {
                    let b = byte_tensor(name, &[n, k * 4])?;
                    Ok(b.data.chunks_exact(4).map(|c| u64::from(u32::from_le_bytes([c[0], c[1], c[2], c[3]]))).collect())
                };
                let (obs_ids, next_ids) = (ids("obs_ids")?, ids("next_ids")?);
                let all: Vec<u64> = obs_ids.iter().chain(&next_ids).copied().collect();
                let store =
                    FrameStore::import(layout, &frames.data, &all).map_err(|e| anyhow::anyhow!("tensor 'frames': {e}"))?;
                Observations::Frames { store, obs_ids, next_ids, scratch: Vec::new() }
            }
        };
        let (action, reward, done) = (take("action", &[n, a])?, take("reward", &[n])?, take("done", &[n])?);
        (self.obs, self.action, self.reward, self.done) = (obs, action, reward, done);
        (self.len, self.head, self.inserted) = (n, head, inserted);
        Ok(())
    }

    /// `batch` transitions drawn uniformly with replacement (as SB3 and CleanRL do).
    pub fn sample(&self, batch: usize, rng: &mut Rng64) -> Batch {
        let idx: Vec<usize> = (0..batch).map(|_| rng.random_range(0..self.len)).collect();
        self.gather(&idx)
    }

    pub fn gather(&self, idx: &[usize]) -> Batch {
        let (o, a, n) = (self.obs_dim, self.act_dim, idx.len());
        let rows = |src: &[f32], w: usize| -> Vec<f32> {
            let mut out = Vec::with_capacity(n * w);
            for &i in idx {
                out.extend_from_slice(&src[i * w..(i + 1) * w]);
            }
            out
        };
        let obs_rows = |next: bool| -> Vec<f32> {
            let mut out = Vec::with_capacity(n * o);
            for &i in idx {
                self.extend_obs(i, next, &mut out);
            }
            out
        };
        Batch {
            len: n,
            obs: obs_rows(false),
            action: rows(&self.action, a),
            reward: rows(&self.reward, 1),
            next_obs: obs_rows(true),
            done: rows(&self.done, 1),
        }
    }
}

impl Batch {
    /// The rows of `self` followed by those of `other`.
    pub fn concat(mut self, other: Batch) -> Batch {
        self.len += other.len;
        self.obs.extend(other.obs);
        self.action.extend(other.action);
        self.reward.extend(other.reward);
        self.next_obs.extend(other.next_obs);
        self.done.extend(other.done);
        self
    }
}

/// The replay as the clusterer's off- and on-policy source, oldest transition first.
impl clusterer::build::Pool for ReplayBuffer {
    fn len(&self) -> usize {
        self.len
    }

    fn item(&self, i: usize, out: &mut Vec<f32>) -> f32 {
        let slot = if self.len < self.capacity { i } else { (self.head + i) % self.capacity };
        self.extend_obs(slot, false, out);
        out.extend_from_slice(&self.action[slot * self.act_dim..(slot + 1) * self.act_dim]);
        self.reward[slot]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(x: f32) -> Transition {
        Transition {
            obs: vec![x; 2],
            action: vec![-x],
            reward: x,
            next_obs: vec![x + 1.0; 2],
            terminated: x > 2.0,
            truncated: false,
        }
    }

    #[test]
    fn ring_overwrites_oldest_and_keeps_rows_aligned() {
        let mut b = ReplayBuffer::new(2, 1, 3);
        for x in 0..5 {
            b.push(&t(x as f32)).unwrap();
        }
        assert_eq!((b.len(), b.inserted()), (3, 5));
        let batch = b.gather(&[0, 1, 2]);
        // Slots 0 and 1 now hold transitions 3 and 4; slot 2 still holds 2.
        assert_eq!(batch.reward, vec![3.0, 4.0, 2.0]);
        assert_eq!(batch.action, vec![-3.0, -4.0, -2.0]);
        assert_eq!(batch.next_obs[..2], [4.0, 4.0]);
        assert_eq!(batch.done, vec![1.0, 1.0, 0.0]);
    }

    #[test]
    fn pool_order_is_oldest_first_across_the_wrap() {
        use clusterer::build::Pool;
        let mut b = ReplayBuffer::new(2, 1, 3);
        for x in 0..5 {
            b.push(&t(x as f32)).unwrap();
        }
        let rewards: Vec<f32> = (0..3).map(|i| b.item(i, &mut Vec::new())).collect();
        assert_eq!(rewards, vec![2.0, 3.0, 4.0]);
        let mut row = Vec::new();
        b.item(2, &mut row);
        assert_eq!(row, vec![4.0, 4.0, -4.0]);
    }

    #[test]
    fn refuses_malformed_transitions() {
        let mut b = ReplayBuffer::new(2, 1, 3);
        let mut bad = t(1.0);
        bad.obs.push(0.0);
        assert!(matches!(b.push(&bad), Err(ReplayError::Shape { .. })));
        let mut bad = t(1.0);
        bad.reward = f32::NAN;
        let err = b.push(&bad).unwrap_err();
        assert!(matches!(err, ReplayError::NotFinite { field: "reward", index: 0, .. }), "{err}");
        assert!(err.to_string().contains("reward[0] is NaN"), "{err}");
        assert!(b.is_empty());
    }

    #[test]
    fn pictures_are_held_as_bytes_and_come_back_as_they_went_in() {
        let layout = FrameLayout { pixels: 3, channels: 1, frames: 1 };
        let mut b = ReplayBuffer::for_pictures(layout, 1, 4);
        let pic = |x: f32| Transition {
            obs: vec![0.0, x, 255.0],
            action: vec![0.5],
            reward: x,
            next_obs: vec![x, 1.0, 2.0],
            terminated: false,
            truncated: false,
        };
        for x in [7.0, 200.0] {
            b.push(&pic(x)).unwrap();
        }
        let batch = b.gather(&[1, 0]);
        assert_eq!(batch.obs, vec![0.0, 200.0, 255.0, 0.0, 7.0, 255.0]);
        assert_eq!(batch.next_obs[..3], [200.0, 1.0, 2.0]);
        for bad in [256.0, -1.0, 3.5] {
            let mut t = pic(1.0);
            t.obs[1] = bad;
            assert!(matches!(b.push(&t), Err(ReplayError::NotPicture)), "{bad}");
        }
        let (f32s, u8s) = b.tensors();
        assert!(!f32s.contains_key("obs") && u8s.contains_key("frames"));
        let mut back = ReplayBuffer::for_pictures(layout, 1, 4);
        back.restore(&f32s, &u8s, b.head(), b.inserted()).unwrap();
        assert_eq!(back.gather(&[0, 1]).obs, b.gather(&[0, 1]).obs);
        assert_eq!(back.gather(&[0, 1]).next_obs, b.gather(&[0, 1]).next_obs);
        // An empty picture replay (a run stopped before its first step) restores too.
        let empty = ReplayBuffer::for_pictures(layout, 1, 4);
        let (ef, eb) = empty.tensors();
        ReplayBuffer::for_pictures(layout, 1, 4).restore(&ef, &eb, 0, 0).unwrap();
        // A vector replay's checkpoint is not a picture replay's.
        let mut vector = ReplayBuffer::new(3, 1, 4);
        assert!(vector.restore(&f32s, &u8s, b.head(), b.inserted()).is_err());
    }

    /// Episodes of stacked pictures through a wrapping ring: every sample is what went in, a
    /// transition costs about one frame, and a restored replay samples the same.
    #[test]
    fn stacked_pictures_keep_each_frame_once_through_the_ring_and_a_restore() {
        let layout = FrameLayout { pixels: 4, channels: 3, frames: 3 };
        let capacity = 50;
        let mut b = ReplayBuffer::for_pictures(layout, 1, capacity);
        // Frame t of an episode: pixel p, channel c holds (7t + 3p + c) % 256; the reset fills
        // every slot with frame 0, as actor's FrameStack does.
        let frame = |e: usize, t: usize| -> Vec<f32> {
            (0..4).flat_map(|p| (0..3).map(move |c| ((31 * e + 7 * t + 3 * p + c) % 256) as f32)).collect()
        };
        let stacked = |e: usize, t: usize| -> Vec<f32> {
            let slots: Vec<Vec<f32>> = (0..3).map(|j| frame(e, (t + j).saturating_sub(2))).collect();
            (0..4).flat_map(|p| slots.iter().flat_map(move |s| s[p * 3..(p + 1) * 3].to_vec())).collect()
        };
        let mut pushed = Vec::new();
        for e in 0..6 {
            for t in 0..20 {
                let tr = Transition {
                    obs: stacked(e, t),
                    action: vec![t as f32 / 20.0],
                    reward: t as f32,
                    next_obs: stacked(e, t + 1),
                    terminated: t == 19,
                    truncated: false,
                };
                b.push(&tr).unwrap();
                pushed.push(tr);
            }
        }
        // The ring holds the last 50 transitions; slot i holds push (i - head) mod 50 of them.
        let first = pushed.len() - capacity;
        for slot in 0..capacity {
            let k = first + (slot + capacity - b.head()) % capacity;
            let got = b.gather(&[slot]);
            assert_eq!((got.obs, got.next_obs), (pushed[k].obs.clone(), pushed[k].next_obs.clone()), "slot {slot}");
        }
        // About one 12-byte frame a transition (plus the episode's first), not six.
        let Observations::Frames { store, .. } = &b.obs else { panic!("a picture replay") };
        assert!(store.len() <= capacity + 3 + 8, "{} frames for {capacity} transitions", store.len());
        let (f32s, u8s) = b.tensors();
        let mut back = ReplayBuffer::for_pictures(layout, 1, capacity);
        back.restore(&f32s, &u8s, b.head(), b.inserted()).unwrap();
        let all: Vec<usize> = (0..capacity).collect();
        let (x, y) = (b.gather(&all), back.gather(&all));
        assert_eq!((x.obs, x.next_obs, x.reward), (y.obs, y.next_obs, y.reward));
    }
}
