//! The learner: SAC, the replay buffer, and the training loop.
//!
//! Where things happen: a SAC update in [`sac`], sampling minibatches in [`replay`], the
//! training loop (updates, evaluation, checkpoints; env steps local or from actors) in
//! [`train`], the distributed learner's Zenoh side in [`serve`].

pub mod adam;
pub mod aggregate;
pub mod augment;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod grid;
pub mod lock;
pub mod metrics;
pub mod progress;
pub mod replay;
pub mod rng;
pub mod sac;
pub mod serve;
pub mod train;
