//! Training: configuration, the optimisation loop, checkpoints and logs.

pub mod adam;
pub mod checkpoint;
pub mod config;
pub mod log;
pub mod trainer;
