//! The actor: environments and the loop that steps them.
//!
//! Where things happen: an env step in [`env`], a whole episode replayed from a file in [`replay`].

pub mod bench;
pub mod collect;
/// Expert datasets: their own crate (the clusterer reads them without the envs).
pub use dataset;
pub mod env;
pub mod eval;
pub mod informed;
pub mod remote;
pub mod replay;
pub mod select;
