//! Evaluation: test-view renders, PSNR / SSIM (scikit-image) and, with weights, LPIPS per
//! image and mean, the contents of `metrics.json`, and the paper-style markdown tables over
//! several runs. It knows Gaussians and scenes, not runs: the trainer scores its test views
//! with it, and [`crate::train::evaluate`] evaluates a run folder.

pub mod job_table;
pub mod lpips;
pub mod metrics;
pub mod score;
pub mod table;

pub use lpips::LpipsScorer;
pub use metrics::{read_metrics, ImageMetrics, Metrics, LPIPS_NOTE};
pub use table::markdown_table;
