//! Command-line interface.

use crate::gpu::Gpu;
use crate::render::raster::{GpuSplats, Rasterizer};
use crate::render::{Camera, RenderSettings};
use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

mod commands;
mod depth;
mod nets;
mod video;
pub use commands::train_config as commands_train_config;
pub use commands::{default_run_dir, prior_preset, MONO_DEPTH_WEIGHT};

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
    /// Print the GPU adapter, its features and the limits that matter; with --scene, describe
    /// the scene, its split and initial points instead.
    Info(InfoArgs),
    /// Render a PLY model (or the built-in demo scene) from a camera to PNG; with --run, a
    /// camera path of a trained run to PNG frames and an animation.
    Render(RenderArgs),
    /// Train a run (3DGS on the few-shot split).
    Train(TrainArgs),
    /// Export a run's trained Gaussians to an INRIA 3DGS PLY.
    Export(ExportArgs),
    /// Evaluate runs on their test views (metrics.json); several runs print one table.
    Eval(EvalArgs),
    /// Network weights: check what loads, run a network on tensors.
    #[command(subcommand)]
    Nets(NetsCommand),
    /// Monocular depth with DPT (e.g. Intel/dpt-hybrid-midas): OUT/STEM.npy (float32 relative
    /// inverse depth at the image size) and OUT/STEM.png (16-bit) per image, the maps
    /// `gsd train --mono-depth OUT` reads.
    Depth(DepthArgs),
    /// Image-to-video with Stable Video Diffusion (as diffusers' pipeline samples it): PNG
    /// frames in OUT_frames/ and the video OUT (MP4 through ffmpeg, else a GIF beside it).
    Video(VideoArgs),
}

#[derive(Args, Debug)]
pub struct VideoArgs {
    /// The conditioning image (PNG, JPEG); resized (Lanczos) to --size for the VAE.
    #[arg(long)]
    pub image: PathBuf,
    /// A diffusers pipeline folder or a cached Hub id (never downloaded):
    /// stabilityai/stable-video-diffusion-img2vid (14 frames) or ...-img2vid-xt (25).
    #[arg(long, default_value = "stabilityai/stable-video-diffusion-img2vid")]
    pub weights: String,
    /// The video to write (clip.mp4); the frames go to clip_frames/.
    #[arg(long)]
    pub out: PathBuf,
    /// Frames (default: the UNet's num_frames).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Euler steps on the Karras σ grid.
    #[arg(long, default_value_t = 25)]
    pub steps: usize,
    #[arg(long, default_value_t = 7)]
    pub fps: u32,
    #[arg(long, default_value_t = 127)]
    pub motion_bucket: u32,
    /// Std of the noise added to the conditioning image's latents' input.
    #[arg(long, default_value_t = 0.02)]
    pub noise_aug: f64,
    /// Classifier-free guidance at the first frame, rising linearly to --max-guidance.
    #[arg(long, default_value_t = 1.0)]
    pub min_guidance: f64,
    #[arg(long, default_value_t = 3.0)]
    pub max_guidance: f64,
    /// Frames decoded at a time (default: all, or as many as fit one buffer of the adapter).
    #[arg(long)]
    pub decode_chunk_size: Option<usize>,
    /// Video size WIDTHxHEIGHT, multiples of 8.
    #[arg(long, default_value = "1024x576")]
    pub size: String,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write the sampled latents before decoding (safetensors, tensor `output`).
    #[arg(long)]
    pub save_latents: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct DepthArgs {
    /// Images (PNG, JPEG); each map is named by the image's file stem.
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
    /// DPT model: a folder (config.json + model.safetensors) or a cached Hub id such as
    /// Intel/dpt-hybrid-midas or Intel/dpt-large (never downloaded).
    #[arg(long)]
    pub weights: String,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Network input size: MiDaS' "minimal" aspect-keeping resize towards SIZE×SIZE (the
    /// shorter side → SIZE for larger images), sides rounded to multiples of 32.
    #[arg(long, default_value_t = 384)]
    pub size: u32,
}

#[derive(Subcommand, Debug)]
pub enum NetsCommand {
    /// Load weights and list each network with its parameter count and dtypes; without
    /// --weights, the usable models in the Hugging Face cache.
    Check(NetsCheckArgs),
    /// Run a network on tensors of a safetensors file; every network writes its result as
    /// the tensor `output`: dino/dinov2 read `input` `[N,3,H,W]` (normalised) → the last
    /// hidden state; dpt reads `input` `[N,3,H,W]` in [-1,1] → the predicted depth
    /// [N,H',W']; lpips reads `input0`, `input1` in [-1,1] → `[N,1,1,1]`; clip-vision
    /// (a CLIP folder, or an SVD pipeline folder / Hub id) reads `input` `[B,3,224,224]`
    /// (CLIP-normalised) → image_embeds `[B,D]`.
    Run(NetsRunArgs),
}

#[derive(Args, Debug)]
pub struct NetsCheckArgs {
    /// A model folder (config.json + model.safetensors), a diffusers pipeline folder
    /// (model_index.json), a cached Hub id ORG/NAME, or an LPIPS .safetensors file;
    /// repeatable.
    #[arg(long)]
    pub weights: Vec<PathBuf>,
}

#[derive(Args, Debug)]
pub struct NetsRunArgs {
    /// dino, dinov2, dpt, lpips, clip-vision, svd-unet, svd-vae-encode or svd-vae-decode.
    pub net: String,
    /// Model folder, cached Hub id, or (lpips) the weights file; for svd-vae-* / svd-unet
    /// the vae/ or unet/ folder (config.json + diffusion_pytorch_model[.fp16].safetensors) or
    /// a pipeline folder.
    #[arg(long)]
    pub weights: PathBuf,
    #[arg(long)]
    pub input: PathBuf,
    #[arg(long)]
    pub output: PathBuf,
}

#[derive(Args, Debug)]
pub struct InfoArgs {
    /// Scene name (under $GSD_DATA), folder, or `synthetic`.
    #[arg(long)]
    pub scene: Option<String>,
    /// Train views: a number, "all" (every non-test view) or "every" (test views included: a
    /// reference for the oracle prior, not a result).
    #[arg(long, default_value = "3")]
    pub views: String,
    /// Config preset or file (its resolution, background and init are used).
    #[arg(long)]
    pub config: Option<String>,
}

#[derive(Args, Debug)]
#[command(after_help = "\
Checkpoints: RUN/ckpt_STEP.safetensors every checkpoint_every steps (presets: 1000), the newest \
checkpoint_keep of them (presets: 2) kept besides the final one; each carries a checksum.

Pre-emption: SIGTERM or SIGINT (Ctrl-C) finishes the step in flight, writes a checkpoint and \
exits with status 75 (EX_TEMPFAIL); run the same command with --resume to continue, \
bit-identical to a run that was never stopped. A second signal exits at once (status 130).

--resume verifies the checkpoints and continues from the newest intact one (a warning names \
each damaged one). Non-finite losses, gradients or parameters stop the run with an error \
naming the step and the tensor (exit status 1).")]
pub struct TrainArgs {
    /// Scene name (under $GSD_DATA), folder, or `synthetic` (built in; `synthetic:SEED`).
    #[arg(long, default_value = "synthetic")]
    pub scene: String,
    /// Train views: a number, "all" (every non-test view) or "every" (test views included: a
    /// reference for the oracle prior, not a result).
    #[arg(long, default_value = "3")]
    pub views: String,
    /// Config preset (configs/NAME.json) or file; default: the scene's dataset preset for
    /// --prior (`DATASET_fewshot` for none, where there is one).
    #[arg(long)]
    pub config: Option<String>,
    /// Prior: none = the best prior-free combination (DropGaussian + opacity decay, and for
    /// LLFF no opacity reset: the dataset's `_fewshot` preset); gsd = guidance score
    /// distillation from Stable Video Diffusion (the dataset's `_gsd` preset: `_fewshot`
    /// plus the prior from step 3000). The paper's own recipe, without our regularisers, is
    /// `--config DATASET_gsd_paper` (3DGS + L_depth + GSD from step 3000).
    #[arg(long, value_enum, default_value_t = Prior::None)]
    pub prior: Prior,
    /// Monocular depth maps for the depth loss (paper Eq. 13-14): a folder with one STEM.npy
    /// (float H×W) or STEM.png (16-bit) per train image (e.g. from `gsd depth` or
    /// `gsd render --path views`), or `dpt[:MODEL]` to estimate them with DPT (default
    /// Intel/dpt-hybrid-midas from the Hugging Face cache; a model folder works too).
    /// Stored in RUN/mono_depth; turns the loss on (depth.weight 0.05) if the config has it off.
    #[arg(long, value_name = "DIR|dpt[:MODEL]")]
    pub mono_depth: Option<PathBuf>,
    /// Schedule length (steps).
    #[arg(long)]
    pub iters: Option<u32>,
    /// Seed of the view shuffle, random points and backgrounds, and split samples.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override any config value: KEY=VALUE with a dotted key, e.g. lr.opacities=0.02.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Run folder (default runs/SCENE_Nv, runs/SCENE_Nv_gsd with --prior gsd).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue from the run folder's newest intact checkpoint (after a stop, a pre-emption
    /// (exit status 75) or a crash).
    #[arg(long)]
    pub resume: bool,
    /// Start this new run from another run's checkpoint (its step, Gaussians, optimiser and
    /// random state) with this command's config: e.g. `--prior gsd` from a `--prior none`
    /// run's checkpoint before the prior's from_step (it acts from step 3000 on: the
    /// checkpoint of 2500), bit-identical to training it straight through. Scene, views and
    /// seed must match the checkpoint's.
    #[arg(long, value_name = "CKPT", conflicts_with = "resume")]
    pub fork: Option<PathBuf>,
    /// End at this step with a checkpoint (the schedule stays --iters long).
    #[arg(long)]
    pub stop_after: Option<u32>,
    /// No progress lines.
    #[arg(long)]
    pub quiet: bool,
    /// The GSD prior's networks: real (the checkpoints of --svd/--dino/--dpt), tiny (seeded
    /// tiny random networks in memory, for tests and CI; no files) or oracle (a video prior
    /// that has seen the scene: --oracle REF; the tiny DINO and DPT).
    #[arg(long, value_enum)]
    pub backend: Option<crate::prior::backend::BackendKind>,
    /// The oracle prior's reference scene: `synthetic[:SEED]` (the built-in scene's ground
    /// truth), a trained run folder or an INRIA PLY (implies --backend oracle).
    #[arg(long, value_name = "REF")]
    pub oracle: Option<String>,
    /// The SVD pipeline: a diffusers folder or a Hub id in the Hugging Face cache (default
    /// stabilityai/stable-video-diffusion-img2vid).
    #[arg(long, value_name = "DIR|ID")]
    pub svd: Option<String>,
    /// The DINO of the semantic guidance (default facebook/dino-vits16).
    #[arg(long, value_name = "DIR|ID")]
    pub dino: Option<String>,
    /// The DPT of the warped-depth guidance (default Intel/dpt-hybrid-midas).
    #[arg(long, value_name = "DIR|ID")]
    pub dpt: Option<String>,
}

/// Which prior guides the unseen views.
#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Prior {
    /// No learned prior: the regularisers of the `_fewshot` presets.
    None,
    /// Guidance score distillation (needs the neural backend).
    Gsd,
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// Run folder.
    #[arg(long)]
    pub run: PathBuf,
    /// Output PLY.
    #[arg(long)]
    pub ply: PathBuf,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Run folder to evaluate.
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// Several run folders: evaluated where metrics.json is missing, then one table.
    pub runs: Vec<PathBuf>,
    /// Evaluate the checkpoint of this step (ckpt_STEP) instead of the latest: renders go to
    /// RUN/eval_STEP/, metrics to RUN/metrics_STEP.json.
    #[arg(long)]
    pub step: Option<u32>,
    /// Evaluate the split's train views instead of its test views (how well the model fits
    /// what it saw): renders go to RUN/eval_train/, metrics to RUN/metrics_train.json (with
    /// --step: eval_train_STEP/, metrics_train_STEP.json). One run only.
    #[arg(long)]
    pub train_views: bool,
    /// Re-evaluate runs that already have metrics.json.
    #[arg(long)]
    pub force: bool,
    /// Score with the object masks of this folder (DTU's protocol, docs/tables.md): DIR/NNN.png
    /// per view index, or named like the view's image; renders and ground truth composited
    /// onto white for SSIM/LPIPS, PSNR over the pixels inside the mask. Without it a DTU scan's
    /// own mask/ folder is used when it has one. One run only.
    #[arg(long, value_name = "DIR", conflicts_with = "table")]
    pub masks: Option<PathBuf>,
    /// LPIPS v0.1 weights: one safetensors file with the lpips state dict, trunk included
    /// (scripts/convert_lpips_weights.py writes it). Without it LPIPS is reported as n/a.
    #[arg(long)]
    pub lpips_weights: Option<PathBuf>,
    /// LPIPS trunk of --lpips-weights.
    #[arg(long, value_enum, default_value_t = LpipsArg::Alex)]
    pub lpips: LpipsArg,
    /// The results table of a job list (OUT/jobs.tsv of scripts/*_table.sh) as markdown, with
    /// the runs behind each cell and every missing run named; with --lpips-weights, finished
    /// runs without LPIPS of that trunk are scored again.
    #[arg(long, value_name = "JOBS", conflicts_with_all = ["run", "runs", "step", "train_views"])]
    pub table: Option<PathBuf>,
    /// With --table: also write the table as JSON to this file.
    #[arg(long, value_name = "FILE", requires = "table")]
    pub json: Option<PathBuf>,
}

/// LPIPS trunk (`--lpips`).
#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum LpipsArg {
    Alex,
    Vgg,
}

impl From<LpipsArg> for crate::nets::LpipsNet {
    fn from(a: LpipsArg) -> Self {
        match a {
            LpipsArg::Alex => crate::nets::LpipsNet::Alex,
            LpipsArg::Vgg => crate::nets::LpipsNet::Vgg,
        }
    }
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
    /// Output PNG (RGB); with --run, the output folder (default RUN/path_NAME).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Trained run folder: render a camera path of it (see --path, --frames).
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// Camera path for --run: spiral (LLFF/NeRF), trajectory (through the dataset's cameras),
    /// or views (every camera of the scene: STEM.png and STEM.npy, the normalised depth, which
    /// `gsd train --mono-depth` reads).
    #[arg(long, default_value = "spiral")]
    pub path: String,
    /// Frames of the camera path.
    #[arg(long, default_value_t = 60)]
    pub frames: usize,
    /// Also write normalised depth as 16-bit PNG (range printed).
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// Active SH degree (default: the model's).
    #[arg(long)]
    pub sh_degree: Option<u32>,
    /// Background colour r,g,b, each in 0..=1.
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
        Command::Info(a) => match &a.scene {
            None => {
                let gpu = Gpu::new(cli.adapter.as_deref())?;
                println!("{}", gpu.info);
                // the compositing kernel the renders and training would run (an explicit
                // GSD_PPT the adapter cannot run is reported here, and refused there)
                let rast = Rasterizer::new(&gpu);
                match rast.kernel(&gpu) {
                    Ok(k) => println!("rasterizer:              {k}"),
                    Err(e) => println!("rasterizer:              refused: {e}"),
                }
                Ok(())
            }
            Some(scene) => commands::info_scene(cli.adapter.as_deref(), scene, &a),
        },
        Command::Render(args) if args.run.is_some() && args.path == "views" => {
            commands::render_views(cli.adapter.as_deref(), &args)
        }
        Command::Render(args) if args.run.is_some() => {
            commands::render_path(cli.adapter.as_deref(), &args)
        }
        Command::Render(args) => render(cli.adapter.as_deref(), &args),
        Command::Train(a) => commands::train(cli.adapter.as_deref(), &a),
        Command::Export(a) => commands::export(&a),
        Command::Eval(a) => commands::eval(cli.adapter.as_deref(), &a),
        Command::Nets(NetsCommand::Check(a)) => nets::check(cli.adapter.as_deref(), &a),
        Command::Nets(NetsCommand::Run(a)) => nets::run(cli.adapter.as_deref(), &a),
        Command::Depth(a) => depth::run(cli.adapter.as_deref(), &a),
        Command::Video(a) => video::run(cli.adapter.as_deref(), &a),
    }
}

fn render(adapter: Option<&str>, a: &RenderArgs) -> Result<()> {
    let splats = match &a.ply {
        Some(p) => crate::splat::ply::read_ply(p)?,
        None => crate::render::demo::demo_scene(),
    };
    let cam = match &a.camera {
        Some(p) => Camera::from_json_file(p)?,
        None => crate::render::demo::demo_camera(a.width, a.height),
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
    let out = a.out.clone().unwrap_or_else(|| PathBuf::from("render.png"));
    crate::render::image::save_rgb(&out, &img, cam.width, cam.height, 4)?;
    eprintln!(
        "rendered {} Gaussians ({} tile intersections) at {}x{} to {}",
        splats.len(),
        frame.num_intersections,
        cam.width,
        cam.height,
        out.display()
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
