//! Geometric priors for unseen views (paper §3.4): virtual camera trajectories between
//! training views and depth warping (Eq. 12) with monocular-depth alignment.

pub mod backend;
pub mod ddim;
pub mod gsd;
pub mod gsd_render;
pub mod gsd_step;
pub mod guidance;
pub mod mono_depth;
pub mod schedule;
pub mod svd_condition;
pub mod svd_sample;
pub mod trajectory;
pub mod warp;

pub use trajectory::{pick_pair, trajectory};
pub use warp::{align_scale_shift, Alignment, DepthWarp, WarpedDepth};

/// The WGSL sources of the prior kernels, for validation.
pub fn shader_sources() -> Vec<(&'static str, String)> {
    vec![warp::shader_source(), gsd_render::shader_source()]
}
