//! Training logs: JSONL records, the progress line and an SVG plot of loss and PSNR.

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

/// One line of `log.jsonl`. The trainer fills the photometric fields; each objective and
/// strategy fills its own in its `record` (the others stay at their defaults, left out).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LogRecord {
    pub step: u32,
    pub loss: f32,
    pub l1: f32,
    pub ssim: f32,
    /// PSNR of this step's render against its train view.
    pub psnr: f32,
    pub gaussians: u32,
    pub sh_degree: u32,
    pub lr_means: f32,
    /// Wall time since this process started training.
    pub elapsed_s: f64,
    /// L_depth = 1 − PCC (Eq. 13-14, unweighted) at steps with the depth loss on; `loss` is then
    /// the total L_rgb + λ_depth·L_depth.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_loss: Option<f32>,
    /// The GSD prior's terms at steps with it on (`loss` includes its λ_depth·L_depth).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gsd: Option<super::gsd::GsdLog>,
    /// Mean PSNR / SSIM over the test views after this step (`test_every`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test_psnr: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test_ssim: Option<f64>,
    /// The fields of the regularisers with their own config section ([`super::section`]),
    /// by name, as their `record` sets them ([`Self::set`]; each owner's docs say what its
    /// fields mean).
    #[serde(flatten)]
    pub fields: BTreeMap<String, f32>,
}

impl LogRecord {
    /// Sets a regulariser's log field.
    pub fn set(&mut self, name: &str, value: f32) {
        self.fields.insert(name.to_string(), value);
    }

    /// A regulariser's log field, when this record has it.
    pub fn field(&self, name: &str) -> Option<f32> {
        self.fields.get(name).copied()
    }
}

/// Appends records to `log.jsonl`.
pub struct JsonlLog {
    file: std::fs::File,
}

impl JsonlLog {
    /// Opens `path` for appending; `truncate_after` drops records of steps after it (a resumed
    /// run rewrites the steps after its checkpoint).
    pub fn open(path: &Path, truncate_after: Option<u32>) -> Result<JsonlLog> {
        if let Some(step) = truncate_after {
            let kept: Vec<LogRecord> = read_log(path)
                .unwrap_or_default()
                .into_iter()
                .filter(|r| r.step <= step)
                .collect();
            let text: String = kept
                .iter()
                .map(|r| serde_json::to_string(r).expect("record serialises") + "\n")
                .collect();
            std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("opening {}", path.display()))?;
        Ok(JsonlLog { file })
    }

    pub fn write(&mut self, r: &LogRecord) -> Result<()> {
        let line = serde_json::to_string(r)?;
        writeln!(self.file, "{line}").context("writing log.jsonl")
    }
}

/// Reads `log.jsonl` (lines that do not parse are skipped: a crash may cut the last one).
pub fn read_log(path: &Path) -> Result<Vec<LogRecord>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect())
}

/// "1h02m", "3m07s", "12s".
pub fn format_duration(secs: f64) -> String {
    if !secs.is_finite() || secs < 0.0 {
        return "?".into();
    }
    let s = secs.round() as u64;
    match s {
        0..=59 => format!("{s}s"),
        60..=3599 => format!("{}m{:02}s", s / 60, s % 60),
        _ => format!("{}h{:02}m", s / 3600, (s % 3600) / 60),
    }
}

/// The progress line: step, loss, train PSNR, Gaussians, speed and ETA.
pub fn progress_line(r: &LogRecord, total: u32, steps_per_s: f64) -> String {
    let left = total.saturating_sub(r.step) as f64;
    let depth = r
        .depth_loss
        .map_or(String::new(), |d| format!(" (depth {d:.4})"));
    let gsd = r.gsd.as_ref().map_or(String::new(), |g| {
        // how strongly the prior pulls on the means beside the rest of the loss
        let ratio = g.grad_means_gsd / g.grad_means_rest.max(1e-30);
        format!(
            " gsd t {} |F_t-F_t-tau| {:.3} views {}-{} grad gsd/rgb {:.2e}",
            g.t, g.diff_norm, g.pair[0], g.pair[1], ratio
        )
    });
    format!(
        "step {}/{} loss {:.4}{depth}{gsd} psnr {:.2} gaussians {} {:.1} steps/s ETA {}",
        r.step,
        total,
        r.loss,
        r.psnr,
        r.gaussians,
        steps_per_s,
        format_duration(left / steps_per_s.max(1e-9))
    )
}

/// An SVG with two stacked panels, loss (log scale) and PSNR against step.
pub fn plot_svg(records: &[LogRecord], title: &str) -> String {
    let (w, h) = (720.0f64, 520.0f64);
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" \
         font-family=\"sans-serif\" font-size=\"12\">\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n\
         <text x=\"{}\" y=\"18\" text-anchor=\"middle\" font-size=\"14\">{}</text>\n",
        w / 2.0,
        xml_escape(title)
    );
    let steps: Vec<f64> = records.iter().map(|r| r.step as f64).collect();
    let loss: Vec<f64> = records
        .iter()
        .map(|r| (r.loss.max(1e-8) as f64).log10())
        .collect();
    let psnr: Vec<f64> = records.iter().map(|r| r.psnr as f64).collect();
    s += &panel(
        &steps,
        &loss,
        (60.0, 30.0, w - 80.0, 200.0),
        "log10 loss",
        "#c0392b",
    );
    s += &panel(
        &steps,
        &psnr,
        (60.0, 280.0, w - 80.0, 200.0),
        "train PSNR (dB)",
        "#2471a3",
    );
    s += &format!(
        "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">step</text>\n</svg>\n",
        w / 2.0,
        h - 8.0
    );
    s
}

fn xml_escape(t: &str) -> String {
    t.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// One axis box at (x, y, width, height) with a polyline of (xs, ys) and min/max labels.
fn panel(xs: &[f64], ys: &[f64], frame: (f64, f64, f64, f64), label: &str, color: &str) -> String {
    let (x0, y0, pw, ph) = frame;
    let mut s = format!(
        "<rect x=\"{x0}\" y=\"{y0}\" width=\"{pw}\" height=\"{ph}\" fill=\"none\" stroke=\"#888\"/>\n\
         <text x=\"{}\" y=\"{}\" font-weight=\"bold\">{label}</text>\n",
        x0 + 6.0,
        y0 + 16.0
    );
    let finite: Vec<(f64, f64)> = xs
        .iter()
        .zip(ys)
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .map(|(&x, &y)| (x, y))
        .collect();
    if finite.is_empty() {
        return s;
    }
    let (xmin, xmax) = min_max(finite.iter().map(|p| p.0));
    let (ymin, ymax) = min_max(finite.iter().map(|p| p.1));
    let sx = |x: f64| x0 + (x - xmin) / (xmax - xmin).max(1e-12) * pw;
    let sy = |y: f64| y0 + ph - (y - ymin) / (ymax - ymin).max(1e-12) * ph;
    let points: Vec<String> = finite
        .iter()
        .map(|&(x, y)| format!("{:.1},{:.1}", sx(x), sy(y)))
        .collect();
    s += &format!(
        "<polyline fill=\"none\" stroke=\"{color}\" stroke-width=\"1.5\" points=\"{}\"/>\n",
        points.join(" ")
    );
    let labels = [
        (x0 - 4.0, y0 + 12.0, "end", format!("{ymax:.3}")),
        (x0 - 4.0, y0 + ph, "end", format!("{ymin:.3}")),
        (x0, y0 + ph + 14.0, "start", format!("{xmin}")),
        (x0 + pw, y0 + ph + 14.0, "end", format!("{xmax}")),
    ];
    for (x, y, anchor, t) in labels {
        s += &format!("<text x=\"{x}\" y=\"{y}\" text-anchor=\"{anchor}\">{t}</text>\n");
    }
    s
}

fn min_max(v: impl Iterator<Item = f64>) -> (f64, f64) {
    v.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
        (a.min(x), b.max(x))
    })
}
