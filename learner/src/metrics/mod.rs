//! What a run writes for people and programs: CSV tables, TensorBoard event files, a PNG curve.

pub mod csv;
pub mod plot;
pub mod run_log;
pub mod tensorboard;
