//! Evaluation of trained runs: test-view renders, PSNR / SSIM (scikit-image) and, with
//! weights, LPIPS per image and mean, `metrics.json`, and the paper-style markdown table over several runs.

pub mod job_table;
pub mod lpips;
pub mod metrics;
pub mod score;
pub mod table;

pub use lpips::LpipsScorer;
pub use metrics::{
    evaluate_run, evaluate_run_masked, evaluate_run_with, read_metrics, EvalTarget, ImageMetrics,
    Metrics, LPIPS_NOTE,
};
pub use table::markdown_table;
