//! Evaluation of trained runs: test-view renders, PSNR / SSIM (scikit-image) per image and
//! mean, `metrics.json`, and the paper-style markdown table over several runs.

pub mod metrics;
pub mod table;

pub use metrics::{evaluate_run, read_metrics, ImageMetrics, Metrics, LPIPS_NOTE};
pub use table::markdown_table;
