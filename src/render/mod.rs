//! The differentiable tile rasterizer: projection, sorting, compositing and their backward.

pub mod animation;
pub mod camera;
pub mod demo;
pub mod grads;
pub mod image;
pub mod path;
pub mod raster;
pub mod reference;
pub mod sort;

pub use camera::{Camera, RenderSettings};

/// Tile edge in pixels.
pub const TILE: u32 = 16;
/// Largest per-Gaussian alpha (3DGS/gsplat).
pub const ALPHA_MAX: f32 = 0.99;
/// Contributions with alpha below this are skipped.
pub const ALPHA_MIN: f32 = 1.0 / 255.0;
/// A Gaussian that would bring transmittance to or below this is not composited and ends the pixel.
pub const T_MIN: f32 = 1e-4;
/// The view-space x/z and y/z used in the EWA Jacobian are clamped to this factor × tan(half-fov).
pub const FOV_CLAMP: f32 = 1.3;
