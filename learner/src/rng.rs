//! Every random number in a run comes from seeded Pcg64 streams, so a seed replays a run exactly.
//! The streams are derived as the actors derive theirs (`actor::explore`), so that actor 0 of a
//! distributed run explores as the synchronous trainer does.

pub use actor::explore::{Rng64, stream};
pub use proto::nets::standard_normal;
