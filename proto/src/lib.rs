//! Types both sides of a connection must agree on, and (in [`bus`] and [`telemetry`]) the one
//! way every process moves them and reports on them. Everything else here is pure.

pub mod bus;
pub mod cluster;
pub mod keys;
pub mod nets;
pub mod space;
pub mod telemetry;
pub mod transition;
pub mod wire;

pub use space::{BoxSpace, EnvSpec, SpaceError};
pub use transition::Transition;
