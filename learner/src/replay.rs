//! The replay buffer: a ring of transitions in flat arrays, sampled uniformly. Picture
//! observations are held as bytes (100k 64×64×3 frames, obs and next obs: 2.5 GB, not 9.8).

use proto::Transition;
use proto::nets::io::{ByteArray, ByteWeights};
use proto::nets::{Array, Weights, io};
use rand::Rng;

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
    obs: Rows,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Rows,
    done: Vec<f32>,
}

/// Observation rows: `f32`, or one byte per value for pictures (whole numbers 0–255).
#[derive(Clone, Debug)]
enum Rows {
    F32(Vec<f32>),
    U8(Vec<u8>),
}

impl Rows {
    fn fits(&self, v: &[f32]) -> bool {
        match self {
            Rows::F32(_) => true,
            Rows::U8(_) => v.iter().all(|&x| proto::nets::is_pixel(x)),
        }
    }

    fn push(&mut self, v: &[f32]) {
        match self {
            Rows::F32(d) => d.extend_from_slice(v),
            Rows::U8(d) => d.extend(v.iter().map(|&x| x as u8)),
        }
    }

    fn write(&mut self, start: usize, v: &[f32]) {
        match self {
            Rows::F32(d) => d[start..start + v.len()].copy_from_slice(v),
            Rows::U8(d) => d[start..start + v.len()].iter_mut().zip(v).for_each(|(b, &x)| *b = x as u8),
        }
    }

    fn extend_into(&self, start: usize, len: usize, out: &mut Vec<f32>) {
        match self {
            Rows::F32(d) => out.extend_from_slice(&d[start..start + len]),
            Rows::U8(d) => out.extend(d[start..start + len].iter().map(|&b| f32::from(b))),
        }
    }

    fn empty_like(&self) -> Rows {
        match self {
            Rows::F32(_) => Rows::F32(Vec::new()),
            Rows::U8(_) => Rows::U8(Vec::new()),
        }
    }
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
        Self::with_rows(obs_dim, act_dim, capacity, Rows::F32(Vec::new()))
    }

    /// A buffer for picture observations, held as bytes.
    pub fn for_pictures(obs_dim: usize, act_dim: usize, capacity: usize) -> Self {
        Self::with_rows(obs_dim, act_dim, capacity, Rows::U8(Vec::new()))
    }

    fn with_rows(obs_dim: usize, act_dim: usize, capacity: usize, rows: Rows) -> Self {
        // Grown on demand so a 1M-capacity buffer for a short run costs what it holds.
        Self {
            obs_dim,
            act_dim,
            capacity,
            len: 0,
            head: 0,
            inserted: 0,
            next_obs: rows.empty_like(),
            obs: rows,
            action: Vec::new(),
            reward: Vec::new(),
            done: Vec::new(),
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
        if !self.obs.fits(&t.obs) || !self.next_obs.fits(&t.next_obs) {
            return Err(ReplayError::NotPicture);
        }
        let done = if t.terminated { 1.0 } else { 0.0 };
        if self.len < self.capacity {
            self.obs.push(&t.obs);
            self.next_obs.push(&t.next_obs);
            self.action.extend_from_slice(&t.action);
            self.reward.push(t.reward);
            self.done.push(done);
            self.len += 1;
        } else {
            let (i, o, a) = (self.head, self.obs_dim, self.act_dim);
            self.obs.write(i * o, &t.obs);
            self.next_obs.write(i * o, &t.next_obs);
            self.action[i * a..(i + 1) * a].copy_from_slice(&t.action);
            self.reward[i] = t.reward;
            self.done[i] = done;
        }
        self.head = (self.head + 1) % self.capacity;
        self.inserted += 1;
        Ok(())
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
        for (name, rows) in [("obs", &self.obs), ("next_obs", &self.next_obs)] {
            match rows {
                Rows::F32(d) => f32s.insert(name.into(), array(vec![n, o], d)).map(|_| ()),
                Rows::U8(d) => u8s.insert(name.into(), ByteArray { shape: vec![n, o], data: d.clone() }).map(|_| ()),
            };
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
        let rows = |name: &str| -> anyhow::Result<Rows> {
            Ok(match &self.obs {
                Rows::F32(_) => Rows::F32(take(name, &[n, o])?),
                Rows::U8(_) => {
                    let b = bytes.get(name).ok_or_else(|| anyhow::anyhow!("missing byte tensor '{name}' (a picture replay)"))?;
                    anyhow::ensure!(b.shape == [n, o], "tensor '{name}' has shape {:?}, expected {:?}", b.shape, [n, o]);
                    Rows::U8(b.data.clone())
                }
            })
        };
        let (obs, action, reward, next_obs, done) =
            (rows("obs")?, take("action", &[n, a])?, take("reward", &[n])?, rows("next_obs")?, take("done", &[n])?);
        (self.obs, self.action, self.reward, self.next_obs, self.done) = (obs, action, reward, next_obs, done);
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
        let obs_rows = |src: &Rows| -> Vec<f32> {
            let mut out = Vec::with_capacity(n * o);
            for &i in idx {
                src.extend_into(i * o, o, &mut out);
            }
            out
        };
        Batch {
            len: n,
            obs: obs_rows(&self.obs),
            action: rows(&self.action, a),
            reward: rows(&self.reward, 1),
            next_obs: obs_rows(&self.next_obs),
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
        self.obs.extend_into(slot * self.obs_dim, self.obs_dim, out);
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
        let mut b = ReplayBuffer::for_pictures(3, 1, 4);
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
        assert!(!f32s.contains_key("obs") && u8s["obs"].data == [0, 7, 255, 0, 200, 255]);
        let mut back = ReplayBuffer::for_pictures(3, 1, 4);
        back.restore(&f32s, &u8s, b.head(), b.inserted()).unwrap();
        assert_eq!(back.gather(&[0, 1]).obs, b.gather(&[0, 1]).obs);
        // A vector replay's checkpoint is not a picture replay's.
        let mut vector = ReplayBuffer::new(3, 1, 4);
        assert!(vector.restore(&f32s, &u8s, b.head(), b.inserted()).is_err());
    }
}
