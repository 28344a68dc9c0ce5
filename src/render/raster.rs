//! GPU rasterizer: orchestration of the kernels in `shaders/render/`.
//!
//! Forward: project (per chunk of Gaussians) → depth sort → tiles-hit counts in depth order →
//! exclusive scan → one read-back of the intersection count → emit (tile, slot) pairs → stable
//! tile sort → per-tile ranges → per-tile compositing. Backward: per-tile compositing backward
//! writing partial sums per intersection slot → per-Gaussian fixed-order sum and projection
//! backward. No float atomics: gradients are bit-reproducible on one adapter.

use super::sort::{RadixSort, Scan};
use super::{Camera, RenderSettings, FOV_CLAMP, TILE};
use crate::gpu::layout::host_struct;
use crate::gpu::{dispatch, specialise, Gpu, GpuInfo};
use crate::splat::Splats;
use anyhow::{bail, ensure, Result};
use wgpu::{BindingResource, Buffer};

const COMMON: &str = include_str!("../../shaders/render/common.wgsl");
const PROJECT: &str = include_str!("../../shaders/render/project.wgsl");
const BIN: &str = include_str!("../../shaders/render/bin.wgsl");
const RASTERIZE: &str = include_str!("../../shaders/render/rasterize.wgsl");
const RASTERIZE_SG: &str = include_str!("../../shaders/render/rasterize_subgroup.wgsl");

/// Compositing tile edge (pixels). gsplat's 16-px tiles still decide which pixels a splat may
/// touch (see `raster_rect` in common.wgsl), so results are gsplat's exactly.
pub const RTILE: u32 = 8;

/// Pixels of one compositing tile, and so threads per workgroup of the subgroup kernels at
/// one pixel per thread.
const TILE_PIXELS: u32 = RTILE * RTILE;
/// Most subgroups per workgroup of the subgroup backward (`MAX_SG` in
/// rasterize_subgroup.wgsl: the per-subgroup partial sums it keeps per splat).
const MAX_SUBGROUPS: u32 = 16;

/// The compositing kernel of a [`Rasterizer`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RasterKernel {
    /// rasterize.wgsl: workgroup memory and barriers only.
    Portable,
    /// rasterize_subgroup.wgsl with `ppt` pixels per thread (workgroups of 64/`ppt`).
    Subgroup { ppt: u32 },
}

impl std::fmt::Display for RasterKernel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RasterKernel::Portable => write!(f, "portable (no subgroup operations)"),
            RasterKernel::Subgroup { ppt } => write!(
                f,
                "subgroup, {ppt} pixel{} per thread ({} threads a tile)",
                if *ppt == 1 { "" } else { "s" },
                TILE_PIXELS / ppt
            ),
        }
    }
}

/// Why the subgroup kernels cannot run `ppt` pixels per thread on subgroups of `min..=max`
/// lanes, or `None` where they can. Splats reach the lanes by shuffles from whole
/// subgroups, so a workgroup (64/`ppt` threads) must be whole subgroups at every size the
/// adapter may pick (sizes are powers of two: at least `max` threads), and the backward
/// keeps at most [`MAX_SUBGROUPS`] partial sums per splat (at most that many subgroups of
/// `min` lanes).
fn ppt_misfit(ppt: u32, min: u32, max: u32) -> Option<String> {
    let threads = TILE_PIXELS / ppt;
    if threads < max || !threads.is_multiple_of(max) {
        return Some(format!(
            "{ppt} pixels per thread make workgroups of {threads} threads, less than one \
             subgroup of {max} lanes"
        ));
    }
    if threads > MAX_SUBGROUPS * min {
        return Some(format!(
            "{ppt} pixels per thread make workgroups of {threads} threads, more than \
             {MAX_SUBGROUPS} subgroups of {min} lanes"
        ));
    }
    None
}

/// Every pixels-per-thread of the subgroup kernels.
const PIXELS_PER_THREAD: [u32; 4] = [1, 2, 4, 8];

/// The pixels-per-thread the subgroup kernels can run on an adapter (of 1, 2, 4, 8).
pub fn supported_pixels_per_thread(info: &GpuInfo) -> Vec<u32> {
    if !info.subgroups || info.subgroup_min == 0 || info.subgroup_max < info.subgroup_min {
        return Vec::new();
    }
    PIXELS_PER_THREAD
        .into_iter()
        .filter(|&p| ppt_misfit(p, info.subgroup_min, info.subgroup_max).is_none())
        .collect()
}

/// The compositing kernel for an adapter, derived from its subgroup sizes (every size in
/// `subgroup_min..=subgroup_max` must work): GPUs run one pixel per thread (64 threads a
/// tile); CPU adapters, where a subgroup is one SIMD vector and each shuffle and reduction
/// is costly, as many pixels per thread as let one subgroup cover the tile (8 with
/// lavapipe's 8 lanes, at most 8: fewer shuffles per pixel; `GSD_PPT` forces another, e.g.
/// to compare them with `cargo bench --bench train`). Without subgroups, or where no pixels-per-thread fits, the portable kernel.
/// `requested` is an explicit pixels-per-thread and where it came from (`GSD_PPT`): one the
/// adapter cannot run is an error, never a wrong image.
pub fn raster_kernel(info: &GpuInfo, requested: Option<(u32, &str)>) -> Result<RasterKernel> {
    let ok = supported_pixels_per_thread(info);
    if let Some((ppt, what)) = requested {
        ensure!(
            PIXELS_PER_THREAD.contains(&ppt),
            "{what} = {ppt}: pixels per thread must be 1, 2, 4 or 8"
        );
        if ok.contains(&ppt) {
            return Ok(RasterKernel::Subgroup { ppt });
        }
        let why = if !info.subgroups {
            format!("adapter {} has no subgroup operations", info.name)
        } else {
            let why = ppt_misfit(ppt, info.subgroup_min.max(1), info.subgroup_max.max(1))
                .unwrap_or_else(|| "the adapter's subgroup sizes are unusable".into());
            format!(
                "{why} (adapter {}: subgroups of {}..{} lanes)",
                info.name, info.subgroup_min, info.subgroup_max
            )
        };
        let fits = match ok.as_slice() {
            [] => "no pixels-per-thread fits: unset it for the portable kernel".to_string(),
            ok => format!(
                "{} fit{}; unset it for the default",
                ok.iter()
                    .map(|p| p.to_string())
                    .collect::<Vec<_>>()
                    .join(", "),
                if ok.len() == 1 { "s" } else { "" }
            ),
        };
        bail!("{what} = {ppt} cannot cover a {RTILE}×{RTILE} tile here: {why}; {fits}");
    }
    // (a fitting pixels-per-thread makes whole subgroups of `subgroup_max` lanes: the
    // largest makes the fewest, one where the tile allows)
    let ppt = if info.device_type == "Cpu" {
        ok.last()
    } else {
        ok.first()
    };
    Ok(
        ppt.map_or(RasterKernel::Portable, |&ppt| RasterKernel::Subgroup {
            ppt,
        }),
    )
}

/// The WGSL sources of the render kernels as compiled (common prelude + family), every
/// pixels-per-thread of the subgroup kernels included, for validation.
pub fn shader_sources() -> Vec<(String, String)> {
    let mut v = vec![
        ("render/project".to_string(), format!("{COMMON}\n{PROJECT}")),
        ("render/bin".to_string(), format!("{COMMON}\n{BIN}")),
        (
            "render/rasterize".to_string(),
            format!("{COMMON}\n{RASTERIZE}"),
        ),
    ];
    v.extend(PIXELS_PER_THREAD.map(subgroup_variant));
    v
}

/// The cache name and source of the subgroup kernels with `ppt` pixels per thread.
fn subgroup_variant(ppt: u32) -> (String, String) {
    // specialised by text: naga 30's SPIR-V writer trips over `override` expressions in
    // these kernels
    let sg = specialise(
        RASTERIZE_SG,
        &[
            ("const PPT", format!("{ppt}u")),
            ("const MAX_PPT", format!("{}u", ppt.max(4))),
        ],
    );
    (
        format!("render/rasterize_subgroup_ppt{ppt}"),
        format!("{COMMON}\n{RASTERIZE}\n{sg}"),
    )
}

/// Bytes of the per-intersection partial sums written by the backward compositing kernel
/// (ten floats as three vec4: `NQV` in common.wgsl).
const ISECT_GRAD_BYTES: u64 = 48;
/// Intersection slots per thread of the per-Gaussian sums (`SEG` in common.wgsl).
const SEG: u64 = 32;

host_struct! {
    /// `Params` of common.wgsl.
    #[repr(C)]
    #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
    pub(crate) struct Params {
        rot0: [f32; 4],
        rot1: [f32; 4],
        rot2: [f32; 4],
        intr: [f32; 4],
        cam_center: [f32; 4],
        background: [f32; 4],
        clip: [f32; 4],
        dims: [u32; 4],
        counts: [u32; 4],
        flags: [u32; 4],
        grid16: [u32; 4],
    }
}

/// Gaussian parameters on the GPU (same layout as [`Splats`]).
pub struct GpuSplats {
    pub means: Buffer,
    pub log_scales: Buffer,
    pub quats: Buffer,
    pub opacities: Buffer,
    pub sh: Buffer,
    pub n: u32,
    /// Stored SH degree (coefficients per channel = (d+1)²).
    pub sh_degree: u32,
}

impl GpuSplats {
    pub fn upload(gpu: &Gpu, s: &Splats) -> Result<GpuSplats> {
        s.validate()?;
        let n = s.len();
        ensure!(
            n <= u32::MAX as usize / 64,
            "{n} Gaussians is more than the rasterizer supports"
        );
        gpu.check_binding(
            "the SH coefficients",
            (s.sh.len() * 4) as u64 / chunks_for(gpu, n, s.sh_degree) as u64,
        )?;
        Ok(GpuSplats {
            means: gpu.buffer_from("means", &s.means),
            log_scales: gpu.buffer_from("log_scales", &s.log_scales),
            quats: gpu.buffer_from("quats", &s.quats),
            opacities: gpu.buffer_from("opacities", &s.opacities),
            sh: gpu.buffer_from("sh", &s.sh),
            n: n as u32,
            sh_degree: s.sh_degree,
        })
    }

    pub fn coeffs(&self) -> u32 {
        (self.sh_degree + 1) * (self.sh_degree + 1)
    }

    /// Reads the parameters back (tests, export).
    pub fn download(&self, gpu: &Gpu) -> Splats {
        let n = self.n as usize;
        Splats {
            means: gpu.read(&self.means, 3 * n),
            log_scales: gpu.read(&self.log_scales, 3 * n),
            quats: gpu.read(&self.quats, 4 * n),
            opacities: gpu.read(&self.opacities, n),
            sh: gpu.read(&self.sh, 3 * self.coeffs() as usize * n),
            sh_degree: self.sh_degree,
        }
    }
}

/// Gradients with respect to every Gaussian parameter (same layout as [`GpuSplats`]).
pub struct GpuGrads {
    pub means: Buffer,
    pub log_scales: Buffer,
    pub quats: Buffer,
    pub opacities: Buffer,
    pub sh: Buffer,
    /// \[N*5\]: ∂L/∂(mean2d x, y) in pixels and ∂L/∂(conic a, b, c).
    pub proj2d: Buffer,
}

impl GpuGrads {
    pub fn new(gpu: &Gpu, splats: &GpuSplats) -> GpuGrads {
        let n = splats.n as u64;
        GpuGrads {
            means: gpu.buffer("v_means", 12 * n),
            log_scales: gpu.buffer("v_log_scales", 12 * n),
            quats: gpu.buffer("v_quats", 16 * n),
            opacities: gpu.buffer("v_opacities", 4 * n),
            sh: gpu.buffer("v_sh", 12 * splats.coeffs() as u64 * n),
            proj2d: gpu.buffer("v_proj2d", 20 * n),
        }
    }

    pub fn download(&self, gpu: &Gpu, splats: &GpuSplats) -> Splats {
        let n = splats.n as usize;
        Splats {
            means: gpu.read(&self.means, 3 * n),
            log_scales: gpu.read(&self.log_scales, 3 * n),
            quats: gpu.read(&self.quats, 4 * n),
            opacities: gpu.read(&self.opacities, n),
            sh: gpu.read(&self.sh, 3 * splats.coeffs() as usize * n),
            sh_degree: splats.sh_degree,
        }
    }
}

/// Outputs of a forward pass plus what its backward needs.
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// \[H*W*4\]: rgb over the background, accumulated alpha.
    pub img: Buffer,
    /// \[H*W\]: Σ wᵢ·zᵢ (alpha-weighted camera depth); divide by alpha for the normalised depth.
    pub depth: Buffer,
    pub num_intersections: u32,
    grads_per_part: u32,
    params: Vec<Buffer>,
    global: Buffer,
    proj: Buffer,
    rank: Buffer,
    offsets: Buffer,
    isect_vals: Buffer,
    isect_gauss: Buffer,
    ranges: Buffer,
    final_t: Buffer,
    last: Buffer,
}

/// Per-Gaussian densification statistics accumulated by every backward pass:
/// \[N*3\] = Σ‖∂L/∂mean2d‖ (NDC units), times visible, max 2D radius in pixels.
pub fn new_stats(gpu: &Gpu, n: u32) -> Buffer {
    gpu.buffer("densify_stats", 12 * n as u64)
}

/// Number of chunks the per-Gaussian inputs are split into so each binding fits the limit.
fn chunks_for(gpu: &Gpu, n: usize, sh_degree: u32) -> usize {
    let per = chunk_size(gpu, sh_degree) as usize;
    n.div_ceil(per).max(1)
}

/// Gaussians per chunk: the largest multiple of 256 whose SH binding fits (256 Gaussians keep
/// every binding offset aligned to 256 bytes).
fn chunk_size(gpu: &Gpu, sh_degree: u32) -> u32 {
    let k = (sh_degree + 1) * (sh_degree + 1);
    let per_gaussian = 12 * k as u64;
    let limit = gpu.info.max_storage_binding.min(gpu.info.max_buffer_size);
    let c = (limit / per_gaussian) / 256 * 256;
    c.clamp(256, 1 << 24) as u32
}

fn slice(buf: &Buffer, offset: u64, size: u64) -> BindingResource<'_> {
    BindingResource::Buffer(wgpu::BufferBinding {
        buffer: buf,
        offset,
        size: std::num::NonZeroU64::new(size.max(4)),
    })
}

/// The chunk's part of the opacity multiplier, or the whole 4-byte dummy bound without one.
fn mult_slice(buf: &Buffer, has_mult: bool, o: u64, c: u64) -> BindingResource<'_> {
    if has_mult {
        slice(buf, 4 * o, 4 * c)
    } else {
        buf.as_entire_binding()
    }
}

pub struct Rasterizer {
    sort: RadixSort,
    scan: Scan,
    portable: bool,
    /// Gaussians per projection chunk (default: as many as the binding limit allows).
    chunk: Option<u32>,
    ppt: Option<u32>,
    /// [`Rasterizer::kernel`], resolved once.
    kernel: std::sync::OnceLock<std::result::Result<RasterKernel, String>>,
    profile: Option<std::sync::Mutex<Profile>>,
    /// Resolved on first use (after the constructors' overrides are set), not per frame.
    pipelines: std::sync::OnceLock<Pipelines>,
}

/// The compute pipelines one rasterizer uses.
struct Pipelines {
    project_forward: wgpu::ComputePipeline,
    project_backward: wgpu::ComputePipeline,
    gather: wgpu::ComputePipeline,
    emit: wgpu::ComputePipeline,
    tile_ranges: wgpu::ComputePipeline,
    rasterize_forward: wgpu::ComputePipeline,
    rasterize_backward: wgpu::ComputePipeline,
    sum_segments: wgpu::ComputePipeline,
}

/// Wall time per pass, measured by submitting and waiting after each one (profiling only:
/// it serialises the GPU).
#[derive(Default)]
struct Profile {
    last: Option<std::time::Instant>,
    passes: Vec<(&'static str, f64)>,
}

impl Rasterizer {
    pub fn new(gpu: &Gpu) -> Rasterizer {
        Rasterizer {
            sort: RadixSort::new(gpu),
            scan: Scan::new(),
            portable: false,
            chunk: None,
            ppt: None,
            kernel: std::sync::OnceLock::new(),
            profile: None,
            pipelines: std::sync::OnceLock::new(),
        }
    }

    /// Projects in chunks of `gaussians` (a multiple of 256) and splits the per-intersection
    /// gradients into parts of 4×`gaussians`: what happens anyway when buffers exceed one
    /// storage binding; tests use small chunks to check it.
    pub fn with_chunk_size(gpu: &Gpu, gaussians: u32) -> Rasterizer {
        assert!(
            gaussians > 0 && gaussians.is_multiple_of(256),
            "chunk size must be a positive multiple of 256"
        );
        Rasterizer {
            chunk: Some(gaussians),
            ..Rasterizer::new(gpu)
        }
    }

    /// A rasterizer that never uses subgroup operations (the fallback for adapters without
    /// them; also `GSD_NO_SUBGROUPS=1`). Tests compare it with the subgroup kernels.
    pub fn portable(gpu: &Gpu) -> Rasterizer {
        Rasterizer {
            portable: true,
            ..Rasterizer::new(gpu)
        }
    }

    /// The compositing kernel this rasterizer runs, chosen once ([`raster_kernel`]): the
    /// portable one when asked for ([`Rasterizer::portable`], `GSD_NO_SUBGROUPS=1`), else
    /// from the adapter's subgroup sizes and an explicit pixels-per-thread
    /// ([`Rasterizer::with_pixels_per_thread`], else `GSD_PPT`), which is refused where it
    /// cannot work.
    pub fn kernel(&self, gpu: &Gpu) -> Result<RasterKernel> {
        self.kernel
            .get_or_init(|| {
                if self.portable || std::env::var_os("GSD_NO_SUBGROUPS").is_some() {
                    return Ok(RasterKernel::Portable);
                }
                let requested = match self.ppt {
                    Some(p) => Some((p, "pixels per thread")),
                    None => match std::env::var("GSD_PPT") {
                        Ok(v) => match v.trim().parse::<u32>() {
                            Ok(p) => Some((p, "GSD_PPT")),
                            Err(_) => {
                                return Err(format!(
                                    "GSD_PPT = {v:?}: pixels per thread must be 1, 2, 4 or 8"
                                ))
                            }
                        },
                        Err(_) => None,
                    },
                };
                raster_kernel(&gpu.info, requested).map_err(|e| e.to_string())
            })
            .clone()
            .map_err(anyhow::Error::msg)
    }

    fn pipelines(&self, gpu: &Gpu) -> &Pipelines {
        self.pipelines.get_or_init(|| {
            let project = format!("{COMMON}\n{PROJECT}");
            let bin = format!("{COMMON}\n{BIN}");
            let kernel = self
                .kernel(gpu)
                .expect("the rasterizer's kernel is checked before its pipelines are built");
            let (raster_name, raster_src, fwd, bwd) = if let RasterKernel::Subgroup { ppt } = kernel
            {
                let (name, src) = subgroup_variant(ppt);
                (
                    name,
                    src,
                    "rasterize_forward_subgroup",
                    "rasterize_backward_subgroup",
                )
            } else {
                (
                    "render/rasterize".to_string(),
                    format!("{COMMON}\n{RASTERIZE}"),
                    "rasterize_forward",
                    "rasterize_backward",
                )
            };
            Pipelines {
                project_forward: gpu.pipeline("render/project", &project, "project_forward"),
                project_backward: gpu.pipeline("render/project", &project, "project_backward"),
                gather: gpu.pipeline("render/bin", &bin, "gather_counts"),
                emit: gpu.pipeline("render/bin", &bin, "emit_intersections"),
                tile_ranges: gpu.pipeline("render/bin", &bin, "tile_ranges"),
                rasterize_forward: gpu.pipeline(&raster_name, &raster_src, fwd),
                rasterize_backward: gpu.pipeline(&raster_name, &raster_src, bwd),
                sum_segments: gpu.pipeline(
                    "render/rasterize",
                    &format!("{COMMON}\n{RASTERIZE}"),
                    "sum_segments",
                ),
            }
        })
    }

    /// Intersections per part of the per-intersection gradients (four parts, one binding each).
    fn grads_per_part(&self, gpu: &Gpu) -> u32 {
        let limit = gpu.info.max_storage_binding.min(gpu.info.max_buffer_size);
        self.chunk
            .map(|c| 4 * c)
            .unwrap_or((limit / ISECT_GRAD_BYTES).min(u32::MAX as u64) as u32)
    }

    /// Forces the pixels-per-thread of the subgroup kernels (1, 2, 4 or 8; tests). One the
    /// adapter's subgroups cannot run is refused by [`Rasterizer::forward`] (see
    /// [`raster_kernel`]).
    pub fn with_pixels_per_thread(gpu: &Gpu, ppt: u32) -> Rasterizer {
        assert!(
            matches!(ppt, 1 | 2 | 4 | 8),
            "pixels per thread must be 1, 2, 4 or 8"
        );
        Rasterizer {
            ppt: Some(ppt),
            ..Rasterizer::new(gpu)
        }
    }

    /// A rasterizer that records the time of every pass (see [`Rasterizer::take_profile`]).
    pub fn with_profiling(gpu: &Gpu) -> Rasterizer {
        Rasterizer {
            profile: Some(Default::default()),
            ..Rasterizer::new(gpu)
        }
    }

    /// (pass, milliseconds) since the last call, in execution order.
    pub fn take_profile(&self) -> Vec<(&'static str, f64)> {
        self.profile
            .as_ref()
            .map(|p| std::mem::take(&mut p.lock().unwrap().passes))
            .unwrap_or_default()
    }

    fn mark(&self, gpu: &Gpu, enc: &mut wgpu::CommandEncoder, pass: &'static str) {
        let Some(p) = &self.profile else { return };
        let e = std::mem::replace(enc, gpu.device.create_command_encoder(&Default::default()));
        gpu.queue.submit(Some(e.finish()));
        gpu.wait();
        let now = std::time::Instant::now();
        let mut p = p.lock().unwrap();
        if pass != "start" {
            if let Some(t) = p.last {
                p.passes.push((pass, (now - t).as_secs_f64() * 1e3));
            }
        }
        p.last = Some(now);
    }

    fn params(
        &self,
        gpu: &Gpu,
        cam: &Camera,
        s: &RenderSettings,
        splats: &GpuSplats,
        chunk: (u32, u32),
        has_mult: bool,
    ) -> Params {
        let m = &cam.world_to_camera;
        let c = cam.center();
        let tiles_x = cam.width.div_ceil(RTILE);
        let tiles_y = cam.height.div_ceil(RTILE);
        Params {
            rot0: m[0],
            rot1: m[1],
            rot2: m[2],
            intr: [cam.fx, cam.fy, cam.cx, cam.cy],
            cam_center: [c[0], c[1], c[2], 0.0],
            background: [s.background[0], s.background[1], s.background[2], 0.0],
            clip: [s.near, s.far, s.eps2d, FOV_CLAMP],
            dims: [cam.width, cam.height, tiles_x, tiles_y],
            counts: [
                chunk.1,
                chunk.0,
                s.sh_degree.min(splats.sh_degree),
                splats.coeffs(),
            ],
            flags: [
                s.detach_view_dir as u32,
                splats.n,
                0,
                self.grads_per_part(gpu),
            ],
            grid16: [
                cam.width.div_ceil(TILE),
                cam.height.div_ceil(TILE),
                has_mult as u32,
                0,
            ],
        }
    }

    /// Chunks (offset, count) of the Gaussian range.
    fn chunks(&self, gpu: &Gpu, splats: &GpuSplats) -> Vec<(u32, u32)> {
        let size = self
            .chunk
            .unwrap_or_else(|| chunk_size(gpu, splats.sh_degree));
        let mut out = Vec::new();
        let mut off = 0;
        while off < splats.n {
            let cnt = size.min(splats.n - off);
            out.push((off, cnt));
            off += cnt;
        }
        if out.is_empty() {
            out.push((0, 0));
        }
        out
    }

    pub fn forward(
        &self,
        gpu: &Gpu,
        splats: &GpuSplats,
        cam: &Camera,
        s: &RenderSettings,
    ) -> Result<Frame> {
        self.forward_with_opacity_mult(gpu, splats, cam, s, None)
    }

    /// [`Self::forward`] with every Gaussian's opacity (after the sigmoid) multiplied by
    /// `opacity_mult[i]` (`[N]` f32; DropGaussian's 0 or 1/(1−p)). The frame keeps the scaled
    /// opacities, so its backward applies the chain rule without the buffer. A multiplier of 0
    /// removes the Gaussian from the frame (no intersections, zero gradients, no densification
    /// statistics). All ones renders, and differentiates, bit-identically to none.
    pub fn forward_with_opacity_mult(
        &self,
        gpu: &Gpu,
        splats: &GpuSplats,
        cam: &Camera,
        s: &RenderSettings,
        opacity_mult: Option<&Buffer>,
    ) -> Result<Frame> {
        cam.validate()?;
        self.kernel(gpu)?;
        let n = splats.n as u64;
        ensure!(
            opacity_mult.is_none_or(|m| m.size() >= 4 * n),
            "opacity multiplier of {} bytes for {n} Gaussians",
            opacity_mult.map_or(0, |m| m.size())
        );
        let has_mult = opacity_mult.is_some();
        let no_mult;
        let mult = match opacity_mult {
            Some(m) => m,
            None => {
                no_mult = gpu.buffer("no_opacity_mult", 4);
                &no_mult
            }
        };
        let (w, h) = (cam.width, cam.height);
        let pixels = w as u64 * h as u64;
        let tiles = w.div_ceil(RTILE) * h.div_ceil(RTILE);
        gpu.check_binding("the projected Gaussians", 48 * n)?;
        gpu.check_binding("the output image", 16 * pixels)?;

        let chunks = self.chunks(gpu, splats);
        let params: Vec<Buffer> = chunks
            .iter()
            .map(|&c| gpu.params("params", &self.params(gpu, cam, s, splats, c, has_mult)))
            .collect();
        let mut gp = self.params(gpu, cam, s, splats, (0, splats.n), has_mult);
        let global = gpu.params("params_global", &gp);

        let proj = gpu.buffer("proj", 48 * n);
        let tiles_hit = gpu.buffer("tiles_hit", 4 * n);
        let depth_keys = gpu.buffer("depth_keys", 4 * n);
        let depth_vals = gpu.buffer("depth_vals", 4 * n);
        let counts_sorted = gpu.buffer("counts_sorted", 4 * n);
        let rank = gpu.buffer("rank", 4 * n);
        let offsets = gpu.buffer("offsets", 4 * (n + 1));

        let pl = self.pipelines(gpu);
        let (project, gather, emit) = (&pl.project_forward, &pl.gather, &pl.emit);
        let (ranges_p, raster) = (&pl.tile_ranges, &pl.rasterize_forward);

        let mut enc = gpu.device.create_command_encoder(&Default::default());
        self.mark(gpu, &mut enc, "start");
        let k3 = 12 * splats.coeffs() as u64;
        for (&(off, cnt), pb) in chunks.iter().zip(&params) {
            let (o, c) = (off as u64, cnt as u64);
            dispatch(
                gpu,
                &mut enc,
                project,
                &[
                    (0, pb.as_entire_binding()),
                    (1, slice(&splats.means, 12 * o, 12 * c)),
                    (2, slice(&splats.log_scales, 12 * o, 12 * c)),
                    (3, slice(&splats.quats, 16 * o, 16 * c)),
                    (4, slice(&splats.opacities, 4 * o, 4 * c)),
                    (5, slice(&splats.sh, k3 * o, k3 * c)),
                    (6, proj.as_entire_binding()),
                    (7, tiles_hit.as_entire_binding()),
                    (8, depth_keys.as_entire_binding()),
                    (9, depth_vals.as_entire_binding()),
                    (24, mult_slice(mult, has_mult, o, c)),
                ],
                cnt.div_ceil(256),
            );
        }
        self.mark(gpu, &mut enc, "project");
        self.sort
            .sort(gpu, &mut enc, &depth_keys, &depth_vals, splats.n, 32);
        self.mark(gpu, &mut enc, "depth_sort");
        let groups = splats.n.div_ceil(256);
        dispatch(
            gpu,
            &mut enc,
            gather,
            &[
                (0, global.as_entire_binding()),
                (1, tiles_hit.as_entire_binding()),
                (2, depth_vals.as_entire_binding()),
                (3, counts_sorted.as_entire_binding()),
                (4, rank.as_entire_binding()),
            ],
            groups,
        );
        self.scan
            .scan(gpu, &mut enc, &counts_sorted, &offsets, splats.n);
        self.mark(gpu, &mut enc, "count_scan");
        gpu.queue.submit(Some(enc.finish()));
        // The one read-back per frame: the intersection count sizes the next buffers.
        let m = gpu.read_at::<u32>(&offsets, n as usize, 1)[0];
        let mut enc = gpu.device.create_command_encoder(&Default::default());
        self.mark(gpu, &mut enc, "readback");
        gpu.check_binding("the intersection list", 4 * m as u64)?;
        let grads_per_part = self.grads_per_part(gpu);
        ensure!(
            m as u64 <= 4 * grads_per_part as u64,
            "{m} tile intersections need more than four storage bindings of per-intersection \
             gradients on {} ({} MiB each); render at a lower resolution or with fewer Gaussians",
            gpu.info.name,
            gpu.info.max_storage_binding >> 20
        );

        gp.flags[2] = m;
        gpu.queue.write_buffer(&global, 0, bytemuck::bytes_of(&gp));
        let isect_keys = gpu.buffer("isect_keys", 4 * m as u64);
        let isect_vals = gpu.buffer("isect_vals", 4 * m as u64);
        let isect_gauss = gpu.buffer("isect_gauss", 4 * m as u64);
        let ranges = gpu.buffer("ranges", 8 * tiles as u64);
        let img = gpu.buffer("img", 16 * pixels);
        let depth = gpu.buffer("depth", 4 * pixels);
        let final_t = gpu.buffer("final_t", 4 * pixels);
        let last = gpu.buffer("last", 4 * pixels);
        if m > 0 {
            dispatch(
                gpu,
                &mut enc,
                emit,
                &[
                    (0, global.as_entire_binding()),
                    (1, tiles_hit.as_entire_binding()),
                    (2, depth_vals.as_entire_binding()),
                    (5, proj.as_entire_binding()),
                    (6, offsets.as_entire_binding()),
                    (7, isect_keys.as_entire_binding()),
                    (8, isect_vals.as_entire_binding()),
                    (9, isect_gauss.as_entire_binding()),
                ],
                groups,
            );
            self.mark(gpu, &mut enc, "emit");
            let tile_bits = 32 - (tiles.max(2) - 1).leading_zeros();
            self.sort
                .sort(gpu, &mut enc, &isect_keys, &isect_vals, m, tile_bits);
            self.mark(gpu, &mut enc, "tile_sort");
            dispatch(
                gpu,
                &mut enc,
                ranges_p,
                &[
                    (0, global.as_entire_binding()),
                    (10, isect_keys.as_entire_binding()),
                    (11, ranges.as_entire_binding()),
                ],
                m.div_ceil(256),
            );
            self.mark(gpu, &mut enc, "tile_ranges");
        }
        dispatch(
            gpu,
            &mut enc,
            raster,
            &[
                (0, global.as_entire_binding()),
                (1, proj.as_entire_binding()),
                (2, isect_vals.as_entire_binding()),
                (3, isect_gauss.as_entire_binding()),
                (4, ranges.as_entire_binding()),
                (5, img.as_entire_binding()),
                (6, depth.as_entire_binding()),
                (7, final_t.as_entire_binding()),
                (8, last.as_entire_binding()),
            ],
            tiles,
        );
        self.mark(gpu, &mut enc, "rasterize");
        gpu.queue.submit(Some(enc.finish()));
        Ok(Frame {
            width: w,
            height: h,
            img,
            depth,
            num_intersections: m,
            grads_per_part,
            params,
            global,
            proj,
            rank,
            offsets,
            isect_vals,
            isect_gauss,
            ranges,
            final_t,
            last,
        })
    }

    /// Gradients of L given ∂L/∂img \[H*W*4\] and ∂L/∂depth \[H*W\] (alpha-weighted depth) into
    /// `grads`; densification statistics accumulate into `stats` ([`new_stats`]).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        gpu: &Gpu,
        splats: &GpuSplats,
        frame: &Frame,
        v_img: &Buffer,
        v_depth: &Buffer,
        grads: &GpuGrads,
        stats: &Buffer,
    ) {
        let m = frame.num_intersections as u64;
        let tiles = frame.width.div_ceil(RTILE) * frame.height.div_ceil(RTILE);
        // four parts, each within one storage binding
        let per_part = frame.grads_per_part as u64;
        let isect_grads: Vec<Buffer> = (0..4u64)
            .map(|i| {
                gpu.buffer(
                    "isect_grads",
                    // (an empty part still binds one element)
                    ISECT_GRAD_BYTES * m.saturating_sub(i * per_part).clamp(1, per_part),
                )
            })
            .collect();
        // head and tail run sums of each block of SEG slots (sum_segments)
        let blocks = m.div_ceil(SEG).max(1);
        let seg_head = gpu.buffer("seg_head", ISECT_GRAD_BYTES * blocks);
        let seg_tail = gpu.buffer("seg_tail", ISECT_GRAD_BYTES * blocks);
        let pl = self.pipelines(gpu);
        let (raster, project) = (&pl.rasterize_backward, &pl.project_backward);

        let mut enc = gpu.device.create_command_encoder(&Default::default());
        self.mark(gpu, &mut enc, "start");
        if m > 0 {
            dispatch(
                gpu,
                &mut enc,
                raster,
                &[
                    (0, frame.global.as_entire_binding()),
                    (1, frame.proj.as_entire_binding()),
                    (2, frame.isect_vals.as_entire_binding()),
                    (3, frame.isect_gauss.as_entire_binding()),
                    (4, frame.ranges.as_entire_binding()),
                    (9, v_img.as_entire_binding()),
                    (10, v_depth.as_entire_binding()),
                    (11, isect_grads[0].as_entire_binding()),
                    (14, isect_grads[1].as_entire_binding()),
                    (15, isect_grads[2].as_entire_binding()),
                    (16, isect_grads[3].as_entire_binding()),
                    (12, frame.final_t.as_entire_binding()),
                    (13, frame.last.as_entire_binding()),
                ],
                tiles,
            );
            self.mark(gpu, &mut enc, "rasterize_backward");
            dispatch(
                gpu,
                &mut enc,
                &pl.sum_segments,
                &[
                    (0, frame.global.as_entire_binding()),
                    (3, frame.isect_gauss.as_entire_binding()),
                    (11, isect_grads[0].as_entire_binding()),
                    (14, isect_grads[1].as_entire_binding()),
                    (15, isect_grads[2].as_entire_binding()),
                    (16, isect_grads[3].as_entire_binding()),
                    (17, seg_head.as_entire_binding()),
                    (18, seg_tail.as_entire_binding()),
                ],
                (blocks as u32).div_ceil(64),
            );
            self.mark(gpu, &mut enc, "sum_segments");
        }
        let k3 = 12 * splats.coeffs() as u64;
        for (&(off, cnt), pb) in self.chunks(gpu, splats).iter().zip(&frame.params) {
            let (o, c) = (off as u64, cnt as u64);
            dispatch(
                gpu,
                &mut enc,
                project,
                &[
                    (0, pb.as_entire_binding()),
                    (1, slice(&splats.means, 12 * o, 12 * c)),
                    (2, slice(&splats.log_scales, 12 * o, 12 * c)),
                    (3, slice(&splats.quats, 16 * o, 16 * c)),
                    // the multiplied opacity is in proj; the chain rule needs σ itself
                    (4, slice(&splats.opacities, 4 * o, 4 * c)),
                    (5, slice(&splats.sh, k3 * o, k3 * c)),
                    (10, frame.rank.as_entire_binding()),
                    (11, frame.offsets.as_entire_binding()),
                    (12, isect_grads[0].as_entire_binding()),
                    (21, isect_grads[1].as_entire_binding()),
                    (22, isect_grads[2].as_entire_binding()),
                    (23, isect_grads[3].as_entire_binding()),
                    (25, seg_head.as_entire_binding()),
                    (26, seg_tail.as_entire_binding()),
                    (13, slice(&grads.means, 12 * o, 12 * c)),
                    (14, slice(&grads.log_scales, 12 * o, 12 * c)),
                    (15, slice(&grads.quats, 16 * o, 16 * c)),
                    (16, slice(&grads.opacities, 4 * o, 4 * c)),
                    (17, slice(&grads.sh, k3 * o, k3 * c)),
                    (18, stats.as_entire_binding()),
                    (19, frame.proj.as_entire_binding()),
                    (20, slice(&grads.proj2d, 20 * o, 20 * c)),
                ],
                cnt.div_ceil(256),
            );
        }
        self.mark(gpu, &mut enc, "project_backward");
        gpu.queue.submit(Some(enc.finish()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn adapter(device_type: &str, min: u32, max: u32) -> GpuInfo {
        GpuInfo {
            name: format!("test {min}..{max}"),
            device_type: device_type.into(),
            subgroups: min > 0,
            subgroup_min: min,
            subgroup_max: max,
            ..Default::default()
        }
    }

    fn sub(ppt: u32) -> RasterKernel {
        RasterKernel::Subgroup { ppt }
    }

    #[test]
    fn the_kernel_follows_the_subgroup_size() {
        // (lanes min, max) → (pixels per thread that fit, CPU default, GPU default)
        let cases = [
            ((1, 1), vec![4, 8], sub(8), sub(4)),
            ((2, 2), vec![2, 4, 8], sub(8), sub(2)),
            ((4, 4), vec![1, 2, 4, 8], sub(8), sub(1)),
            ((8, 8), vec![1, 2, 4, 8], sub(8), sub(1)),
            ((16, 16), vec![1, 2, 4], sub(4), sub(1)),
            ((32, 32), vec![1, 2], sub(2), sub(1)),
            ((64, 64), vec![1], sub(1), sub(1)),
            // a range: right for every size in it (Intel: 8..32)
            ((8, 32), vec![1, 2], sub(2), sub(1)),
            ((4, 64), vec![1], sub(1), sub(1)),
            (
                (1, 64),
                vec![],
                RasterKernel::Portable,
                RasterKernel::Portable,
            ),
            (
                (128, 128),
                vec![],
                RasterKernel::Portable,
                RasterKernel::Portable,
            ),
            (
                (0, 0),
                vec![],
                RasterKernel::Portable,
                RasterKernel::Portable,
            ),
        ];
        for ((min, max), fits, cpu, gpu) in cases {
            let a = adapter("Cpu", min, max);
            assert_eq!(supported_pixels_per_thread(&a), fits, "{min}..{max}");
            assert_eq!(raster_kernel(&a, None).unwrap(), cpu, "cpu {min}..{max}");
            let g = adapter("DiscreteGpu", min, max);
            assert_eq!(raster_kernel(&g, None).unwrap(), gpu, "gpu {min}..{max}");
            for ppt in [1, 2, 4, 8] {
                let r = raster_kernel(&a, Some((ppt, "GSD_PPT")));
                if fits.contains(&ppt) {
                    assert_eq!(r.unwrap(), sub(ppt));
                } else {
                    let e = r.unwrap_err().to_string();
                    assert!(
                        e.starts_with(&format!("GSD_PPT = {ppt} cannot cover a 8×8 tile")),
                        "{e}"
                    );
                }
            }
        }
    }

    #[test]
    fn an_impossible_pixels_per_thread_is_refused_with_the_reason() {
        let e = raster_kernel(&adapter("Cpu", 16, 16), Some((8, "GSD_PPT")))
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "GSD_PPT = 8 cannot cover a 8×8 tile here: 8 pixels per thread make workgroups of \
             8 threads, less than one subgroup of 16 lanes (adapter test 16..16: subgroups of \
             16..16 lanes); 1, 2, 4 fit; unset it for the default"
        );
        let e = raster_kernel(&adapter("Cpu", 0, 0), Some((1, "GSD_PPT")))
            .unwrap_err()
            .to_string();
        assert!(e.contains("has no subgroup operations"), "{e}");
        assert!(e.contains("unset it for the portable kernel"), "{e}");
        let e = raster_kernel(&adapter("Cpu", 8, 8), Some((3, "GSD_PPT")))
            .unwrap_err()
            .to_string();
        assert_eq!(e, "GSD_PPT = 3: pixels per thread must be 1, 2, 4 or 8");
    }
}
