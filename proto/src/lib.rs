//! Types both sides of a connection must agree on, and (in [`bus`] and [`telemetry`]) the one
//! way every process moves them and reports on them. Everything else here is pure.
//!
//! A frame on the wire, and what a peer of another run or a cut-off frame gets:
//!
//! ```
//! use proto::wire::{self, Body, Heartbeat, Role, RunId};
//!
//! let run = RunId(7);
//! let beat = Body::Heartbeat(Heartbeat { role: Role::Actor, id: 1, uptime_s: 2.0 });
//! let frame = wire::encode(run, &beat)?;
//! assert_eq!(wire::decode(&frame, Some(run))?, (run, beat));
//! // Another run's frame, or half of one, is an error and never a panic.
//! assert!(wire::decode(&frame, Some(RunId(8))).is_err());
//! assert!(wire::decode(&frame[..frame.len() / 2], Some(run)).is_err());
//! # Ok::<(), proto::wire::WireError>(())
//! ```

pub mod bus;
pub mod cluster;
pub mod keys;
pub mod nets;
pub mod rows;
pub mod settings;
pub mod space;
pub mod stats;
pub mod telemetry;
pub mod transition;
pub mod wire;

pub use space::{BoxSpace, EnvSpec, SpaceError};
pub use transition::Transition;
