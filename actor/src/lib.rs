//! The actor: environments and the loop that steps them.
//!
//! Where things happen: an env step in [`env`], the choice of an action in [`explore`] (with
//! [`select`] for selective sampling), one step of a set of envs in [`rollout`] (shared by the
//! synchronous trainer and the distributed actor in [`remote`]), a whole episode replayed from a
//! file in [`replay`].
//!
//! An env by its command-line name, one episode start and one step:
//!
//! ```
//! let mut env = actor::env::make("pendulum-v1")?;
//! let obs = env.reset(Some(1))?.to_vec();
//! assert_eq!(obs.len(), env.spec().observation.dim());
//! let step = env.step(&[0.5])?;
//! assert!(step.reward <= 0.0 && !step.done());
//! // A bad action is an error that names the env, not a panic.
//! assert!(env.step(&[f64::NAN]).err().unwrap().to_string().contains("pendulum-v1"));
//! # Ok::<(), actor::env::EnvError>(())
//! ```

pub mod bench;
pub mod collect;
pub mod diagnostics;
/// Expert datasets: their own crate (the clusterer reads them without the envs).
pub use dataset;
pub mod env;
pub mod eval;
pub mod explore;
pub mod informed;
pub mod remote;
pub mod replay;
pub mod rollout;
pub mod select;
