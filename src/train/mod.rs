//! Training: Adam on the GPU, configuration, the optimisation loop, regularisers, checkpoints
//! and logs.

pub mod adam;
pub mod binocular;
pub mod checkpoint;
pub mod config;
pub mod densify;
pub mod drop_gaussian;
pub mod evaluate;
pub mod finite;
pub mod folder;
pub mod gsd;
pub mod lock;
pub mod log;
pub mod objective;
pub mod objectives;
pub mod opacity_decay;
pub mod param_reg;
pub mod progress;
pub mod regularise;
pub mod run;
pub mod section;
pub mod signals;
pub mod strategy;
pub mod trainer;
