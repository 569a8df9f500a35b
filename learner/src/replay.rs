//! The replay buffer: a ring of transitions in flat `f32` arrays, sampled uniformly.

use proto::Transition;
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
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    done: Vec<f32>,
}

#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error("transition has obs {obs}/next_obs {next}/action {act} values, buffer holds {want_obs}/{want_obs}/{want_act}")]
    Shape { obs: usize, next: usize, act: usize, want_obs: usize, want_act: usize },
    #[error("transition holds a non-finite value")]
    NotFinite,
}

impl ReplayBuffer {
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Self {
        // Grown on demand so a 1M-capacity buffer for a short run costs what it holds.
        Self {
            obs_dim,
            act_dim,
            capacity,
            len: 0,
            head: 0,
            inserted: 0,
            obs: Vec::new(),
            action: Vec::new(),
            reward: Vec::new(),
            next_obs: Vec::new(),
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
        let finite = t.obs.iter().chain(&t.next_obs).chain(&t.action).all(|v| v.is_finite()) && t.reward.is_finite();
        if !finite {
            return Err(ReplayError::NotFinite);
        }
        let done = if t.terminated { 1.0 } else { 0.0 };
        if self.len < self.capacity {
            self.obs.extend_from_slice(&t.obs);
            self.next_obs.extend_from_slice(&t.next_obs);
            self.action.extend_from_slice(&t.action);
            self.reward.push(t.reward);
            self.done.push(done);
            self.len += 1;
        } else {
            let (i, o, a) = (self.head, self.obs_dim, self.act_dim);
            self.obs[i * o..(i + 1) * o].copy_from_slice(&t.obs);
            self.next_obs[i * o..(i + 1) * o].copy_from_slice(&t.next_obs);
            self.action[i * a..(i + 1) * a].copy_from_slice(&t.action);
            self.reward[i] = t.reward;
            self.done[i] = done;
        }
        self.head = (self.head + 1) % self.capacity;
        self.inserted += 1;
        Ok(())
    }

    /// The stored transitions as `obs`, `action`, `reward`, `next_obs`, `done` (rows in ring order).
    pub fn tensors(&self) -> Weights {
        let (o, a, n) = (self.obs_dim, self.act_dim, self.len);
        let array = |shape: Vec<usize>, data: &Vec<f32>| Array { shape, data: data.clone() };
        Weights::from([
            ("obs".to_string(), array(vec![n, o], &self.obs)),
            ("action".to_string(), array(vec![n, a], &self.action)),
            ("reward".to_string(), array(vec![n], &self.reward)),
            ("next_obs".to_string(), array(vec![n, o], &self.next_obs)),
            ("done".to_string(), array(vec![n], &self.done)),
        ])
    }

    /// Puts back what [`ReplayBuffer::tensors`] returned, with the ring's `head` and count of
    /// insertions; a buffer that does not fit this one (dims, capacity, head) is refused whole.
    pub fn restore(&mut self, t: &Weights, head: usize, inserted: u64) -> anyhow::Result<()> {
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
        let (obs, action, reward, next_obs, done) = (
            take("obs", &[n, o])?,
            take("action", &[n, a])?,
            take("reward", &[n])?,
            take("next_obs", &[n, o])?,
            take("done", &[n])?,
        );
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
        Batch {
            len: n,
            obs: rows(&self.obs, o),
            action: rows(&self.action, a),
            reward: rows(&self.reward, 1),
            next_obs: rows(&self.next_obs, o),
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

/// Expert transitions as the clusterer's expert source.
pub struct ExpertPool {
    pub transitions: Vec<Transition>,
}

impl clusterer::build::Pool for ExpertPool {
    fn len(&self) -> usize {
        self.transitions.len()
    }

    fn item(&self, i: usize, out: &mut Vec<f32>) -> f32 {
        let t = &self.transitions[i];
        out.extend_from_slice(&t.obs);
        out.extend_from_slice(&t.action);
        t.reward
    }
}

/// The replay as the clusterer's off- and on-policy source, oldest transition first.
impl clusterer::build::Pool for ReplayBuffer {
    fn len(&self) -> usize {
        self.len
    }

    fn item(&self, i: usize, out: &mut Vec<f32>) -> f32 {
        let slot = if self.len < self.capacity { i } else { (self.head + i) % self.capacity };
        out.extend_from_slice(&self.obs[slot * self.obs_dim..(slot + 1) * self.obs_dim]);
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
        assert!(matches!(b.push(&bad), Err(ReplayError::NotFinite)));
        assert!(b.is_empty());
    }
}
