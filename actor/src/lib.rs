//! The actor: environments and the loop that steps them.
//!
//! Where things happen: an env step in [`env`], the choice of an action in [`explore`] (with
//! [`select`] for selective sampling), one step of a set of envs in [`rollout`] (shared by the
//! synchronous trainer and the distributed actor in [`remote`]), a whole episode replayed from a
//! file in [`replay`].

pub mod bench;
pub mod collect;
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
