//! The learner: SAC, the replay buffer, and the training loop.
//!
//! Where things happen: a SAC update in [`sac`], sampling minibatches in [`replay`], the
//! training loop (updates, evaluation, checkpoints; env steps local or from actors) in
//! [`train`], the distributed learner's Zenoh side in [`serve`].
//!
//! A short run in one process, as `learner train` does it:
//!
//! ```
//! use learner::config::{Preset, TrainConfig};
//! use learner::train::{Outcome, Trainer};
//!
//! let mut cfg = TrainConfig::preset(Preset::Cleanrl, "pendulum-v1");
//! (cfg.steps, cfg.learning_starts, cfg.hidden, cfg.batch_size, cfg.eval_every) = (300, 100, vec![16], 32, 0);
//! cfg.validate()?;
//! let out = std::env::temp_dir().join(format!("learner-doc-{}", std::process::id()));
//! let summary = Trainer::new(cfg, &out, false)?.run(&std::sync::atomic::AtomicBool::new(false))?;
//! assert!(matches!(summary.outcome, Outcome::Finished) && summary.step == 300);
//! assert!(out.join("eval.csv").is_file() && out.join("checkpoint").is_dir());
//! # std::fs::remove_dir_all(&out)?;
//! # Ok::<(), anyhow::Error>(())
//! ```

pub mod adam;
pub mod aggregate;
pub mod augment;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod diagnostics;
pub mod durable;
pub mod frames;
pub mod grid;
pub mod host;
pub mod lock;
pub mod metrics;
pub mod progress;
pub mod replay;
pub mod rng;
pub mod sac;
pub mod serve;
pub mod train;
