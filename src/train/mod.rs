//! Optimisation of the Gaussian parameters: Adam on the GPU.

pub mod adam;
