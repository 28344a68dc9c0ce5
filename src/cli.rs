//! Command-line interface.

use crate::gpu::Gpu;
use crate::render::raster::{GpuSplats, Rasterizer};
use crate::render::{Camera, RenderSettings};
use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "gsd",
    version,
    about = "Few-shot 3D Gaussian Splatting with Guidance Score Distillation"
)]
pub struct Cli {
    /// Pick a GPU adapter by (case-insensitive) substring of its name; also GSD_ADAPTER.
    #[arg(long, global = true)]
    pub adapter: Option<String>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Print the GPU adapter, its features and the limits that matter.
    Info,
    /// Render a PLY model (or the built-in demo scene) from a camera to PNG.
    Render(RenderArgs),
}

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// INRIA 3DGS PLY model; without it the built-in demo scene is rendered.
    #[arg(long)]
    pub ply: Option<PathBuf>,
    /// Camera JSON {"width","height","fx","fy","cx","cy","world_to_camera": 4×4 row-major},
    /// OpenCV axes; default: a 60° camera at the origin looking down +z.
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// Output PNG (RGB).
    #[arg(long, default_value = "render.png")]
    pub out: PathBuf,
    /// Also write normalised depth as 16-bit PNG (range printed).
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// Active SH degree (default: the model's).
    #[arg(long)]
    pub sh_degree: Option<u32>,
    /// Background colour r,g,b in [0,1].
    #[arg(long, value_delimiter = ',', num_args = 3, default_values_t = [0.0, 0.0, 0.0])]
    pub background: Vec<f32>,
    /// Image size of the default camera.
    #[arg(long, default_value_t = 504)]
    pub width: u32,
    #[arg(long, default_value_t = 378)]
    pub height: u32,
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Info => {
            let gpu = Gpu::new(cli.adapter.as_deref())?;
            println!("{}", gpu.info);
            Ok(())
        }
        Command::Render(args) => render(cli.adapter.as_deref(), &args),
    }
}

fn render(adapter: Option<&str>, a: &RenderArgs) -> Result<()> {
    let splats = match &a.ply {
        Some(p) => crate::splat::ply::read_ply(p)?,
        None => crate::splat::demo::demo_scene(),
    };
    let cam = match &a.camera {
        Some(p) => Camera::from_json_file(p)?,
        None => crate::splat::demo::demo_camera(a.width, a.height),
    };
    let gpu = Gpu::new(adapter)?;
    eprintln!("adapter: {} ({})", gpu.info.name, gpu.info.backend);
    let settings = RenderSettings {
        sh_degree: a
            .sh_degree
            .unwrap_or(splats.sh_degree)
            .min(splats.sh_degree),
        background: [a.background[0], a.background[1], a.background[2]],
        ..Default::default()
    };
    let rast = Rasterizer::new(&gpu);
    let gs = GpuSplats::upload(&gpu, &splats)?;
    let frame = rast.forward(&gpu, &gs, &cam, &settings)?;
    let pixels = (cam.width * cam.height) as usize;
    let img: Vec<f32> = gpu.read(&frame.img, 4 * pixels);
    crate::render::image::save_rgb(&a.out, &img, cam.width, cam.height, 4)?;
    eprintln!(
        "rendered {} Gaussians ({} tile intersections) at {}x{} to {}",
        splats.len(),
        frame.num_intersections,
        cam.width,
        cam.height,
        a.out.display()
    );
    if let Some(dp) = &a.depth {
        let depth: Vec<f32> = gpu.read(&frame.depth, pixels);
        let alpha: Vec<f32> = img.chunks_exact(4).map(|p| p[3]).collect();
        let (lo, hi) = crate::render::image::save_depth(dp, &depth, &alpha, cam.width, cam.height)
            .with_context(|| format!("depth output {}", dp.display()))?;
        eprintln!(
            "depth {}: 16-bit, 1..65535 = {lo:.4}..{hi:.4} (camera z), 0 = empty",
            dp.display()
        );
    }
    Ok(())
}
