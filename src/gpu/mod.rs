//! GPU context: adapter selection, device creation with the features and limits we use,
//! buffer helpers and a pipeline cache keyed by (shader, entry point).

use anyhow::{anyhow, bail, ensure, Context, Result};
use std::collections::HashMap;
use std::sync::Mutex;
use wgpu::util::DeviceExt;

pub mod layout;
mod specialise;

pub use specialise::specialise;

/// The capabilities of the adapter that matter for our kernels.
#[derive(Debug, Clone, Default)]
pub struct GpuInfo {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub f32_atomics: bool,
    pub subgroups: bool,
    pub f16: bool,
    pub max_buffer_size: u64,
    pub max_storage_binding: u64,
    pub max_storage_buffers_per_stage: u32,
    pub max_workgroup_storage: u32,
    pub max_invocations_per_workgroup: u32,
    pub max_workgroups_per_dim: u32,
    pub min_storage_offset_alignment: u32,
    pub subgroup_min: u32,
    pub subgroup_max: u32,
}

impl std::fmt::Display for GpuInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "adapter:                 {}", self.name)?;
        writeln!(
            f,
            "backend:                 {} ({})",
            self.backend, self.device_type
        )?;
        writeln!(f, "driver:                  {}", self.driver)?;
        writeln!(f, "f32 atomics:             {}", self.f32_atomics)?;
        writeln!(
            f,
            "subgroups:               {} (size {}..{})",
            self.subgroups, self.subgroup_min, self.subgroup_max
        )?;
        writeln!(f, "f16:                     {}", self.f16)?;
        writeln!(
            f,
            "max buffer size:         {} MiB",
            self.max_buffer_size >> 20
        )?;
        writeln!(
            f,
            "max storage binding:     {} MiB",
            self.max_storage_binding >> 20
        )?;
        writeln!(
            f,
            "storage buffers/stage:   {}",
            self.max_storage_buffers_per_stage
        )?;
        writeln!(
            f,
            "workgroup memory:        {} KiB",
            self.max_workgroup_storage >> 10
        )?;
        writeln!(
            f,
            "invocations/workgroup:   {}",
            self.max_invocations_per_workgroup
        )?;
        write!(
            f,
            "workgroups per dim:      {}",
            self.max_workgroups_per_dim
        )
    }
}

/// Device, queue and a cache of compiled compute pipelines.
pub struct Gpu {
    pub adapter: wgpu::Adapter,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: GpuInfo,
    modules: Mutex<HashMap<String, wgpu::ShaderModule>>,
    pipelines: Mutex<HashMap<(String, String), wgpu::ComputePipeline>>,
}

fn pick_adapter(adapters: Vec<wgpu::Adapter>, wanted: Option<&str>) -> Result<wgpu::Adapter> {
    if adapters.is_empty() {
        bail!(
            "no GPU adapter found (Vulkan/Metal/DX12). On Linux without a GPU install Mesa's \
             lavapipe: `apt-get install mesa-vulkan-drivers libvulkan1`"
        );
    }
    let names: Vec<String> = adapters.iter().map(|a| a.get_info().name).collect();
    if let Some(w) = wanted {
        let wl = w.to_lowercase();
        return adapters
            .into_iter()
            .find(|a| a.get_info().name.to_lowercase().contains(&wl))
            .ok_or_else(|| anyhow!("no adapter matches {w:?}; available: {}", names.join(", ")));
    }
    // Prefer discrete, then integrated, then anything (lavapipe is a CPU adapter).
    let rank = |a: &wgpu::Adapter| match a.get_info().device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    };
    let mut adapters = adapters;
    adapters.sort_by_key(rank);
    Ok(adapters.into_iter().next().expect("non-empty"))
}

impl Gpu {
    /// Another handle on the same adapter, device and queue (buffers are shared; the shader
    /// and pipeline caches start empty), e.g. for a tensor context (nn::Ctx), which owns
    /// an `Arc<Gpu>`, next to a trainer that borrows this one.
    pub fn share(&self) -> Gpu {
        Gpu {
            adapter: self.adapter.clone(),
            device: self.device.clone(),
            queue: self.queue.clone(),
            info: self.info.clone(),
            modules: Mutex::default(),
            pipelines: Mutex::default(),
        }
    }

    /// Storage buffers per shader stage that the kernels need (project_backward: 22, its
    /// parameters included).
    pub const MIN_STORAGE_BUFFERS: u32 = 22;

    /// Opens the adapter named by `wanted` (substring, case-insensitive), else `GSD_ADAPTER`,
    /// else the highest-performance one.
    pub fn new(wanted: Option<&str>) -> Result<Gpu> {
        let env = std::env::var("GSD_ADAPTER").ok();
        let wanted = wanted.or(env.as_deref());
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
        desc.backends = wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12;
        let instance = wgpu::Instance::new(desc);
        let adapters = pollster::block_on(instance.enumerate_adapters(desc_backends()));
        let adapter = pick_adapter(adapters, wanted)?;
        let ainfo = adapter.get_info();
        let features = adapter.features();
        let wanted_features = wgpu::Features::SHADER_FLOAT32_ATOMIC
            | wgpu::Features::SUBGROUP
            | wgpu::Features::SHADER_F16;
        let required_features = features & wanted_features;
        // Ask for everything the adapter offers: buffer sizes and workgroup memory matter.
        let required_limits = adapter.limits();
        // the projection backward binds the most storage buffers (shaders/render/project.wgsl)
        ensure!(
            required_limits.max_storage_buffers_per_shader_stage >= Self::MIN_STORAGE_BUFFERS,
            "adapter {} offers {} storage buffers per shader stage; gsd's kernels need {}",
            ainfo.name,
            required_limits.max_storage_buffers_per_shader_stage,
            Self::MIN_STORAGE_BUFFERS
        );
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("gsd"),
            required_features,
            required_limits: required_limits.clone(),
            ..Default::default()
        }))
        .with_context(|| format!("creating a device on adapter {}", ainfo.name))?;
        let l = device.limits();
        let info = GpuInfo {
            name: ainfo.name.clone(),
            backend: format!("{:?}", ainfo.backend),
            device_type: format!("{:?}", ainfo.device_type),
            driver: format!("{} {}", ainfo.driver, ainfo.driver_info),
            f32_atomics: required_features.contains(wgpu::Features::SHADER_FLOAT32_ATOMIC),
            subgroups: required_features.contains(wgpu::Features::SUBGROUP),
            f16: required_features.contains(wgpu::Features::SHADER_F16),
            max_buffer_size: l.max_buffer_size,
            max_storage_binding: l.max_storage_buffer_binding_size,
            max_storage_buffers_per_stage: l.max_storage_buffers_per_shader_stage,
            max_workgroup_storage: l.max_compute_workgroup_storage_size,
            max_invocations_per_workgroup: l.max_compute_invocations_per_workgroup,
            max_workgroups_per_dim: l.max_compute_workgroups_per_dimension,
            min_storage_offset_alignment: l.min_storage_buffer_offset_alignment,
            subgroup_min: ainfo.subgroup_min_size,
            subgroup_max: ainfo.subgroup_max_size,
        };
        Ok(Gpu {
            adapter,
            device,
            queue,
            info,
            modules: Mutex::new(HashMap::new()),
            pipelines: Mutex::new(HashMap::new()),
        })
    }

    /// A compute pipeline for `entry` in the WGSL `source`, compiled once per (name, entry).
    /// `name` identifies the source (and its specialisation, if the text was generated).
    pub fn pipeline(&self, name: &str, source: &str, entry: &str) -> wgpu::ComputePipeline {
        self.pipeline_with(name, source, entry, &[])
    }

    /// Like [`Gpu::pipeline`], with WGSL `override` constants (part of the cache key).
    pub fn pipeline_with(
        &self,
        name: &str,
        source: &str,
        entry: &str,
        constants: &[(&str, f64)],
    ) -> wgpu::ComputePipeline {
        let spec: Vec<String> = constants.iter().map(|(k, v)| format!("{k}={v}")).collect();
        let key = (name.to_string(), format!("{entry}|{}", spec.join(",")));
        if let Some(p) = self.pipelines.lock().unwrap().get(&key) {
            return p.clone();
        }
        let module = {
            let mut modules = self.modules.lock().unwrap();
            modules
                .entry(name.to_string())
                .or_insert_with(|| {
                    self.device
                        .create_shader_module(wgpu::ShaderModuleDescriptor {
                            label: Some(name),
                            source: wgpu::ShaderSource::Wgsl(source.into()),
                        })
                })
                .clone()
        };
        let p = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(entry),
                layout: None,
                module: &module,
                entry_point: Some(entry),
                compilation_options: wgpu::PipelineCompilationOptions {
                    constants,
                    ..Default::default()
                },
                cache: None,
            });
        self.pipelines.lock().unwrap().insert(key, p.clone());
        p
    }

    /// A storage buffer initialised from `data` (at least 4 bytes: empty bindings are invalid).
    pub fn buffer_from<T: bytemuck::Pod>(&self, label: &str, data: &[T]) -> wgpu::Buffer {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let contents: std::borrow::Cow<[u8]> = if bytes.len() < 4 {
            std::borrow::Cow::Owned(vec![0u8; 4])
        } else {
            std::borrow::Cow::Borrowed(bytes)
        };
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: &contents,
                usage: storage_usage(),
            })
    }

    /// A kernel-parameter buffer holding `data`, bound as `var<storage, read>` at binding 0.
    ///
    /// Not a uniform buffer: Mesa's lavapipe specialises a kernel on the values of uniforms
    /// that decide a branch or a loop bound and keeps the variants, so a long run's memory
    /// grew by ~0.3 MB per render (examples/bind_group_rss.rs measures it). Storage reads are
    /// not specialised. A kernel reads its few parameters once or twice per thread (ssim.wgsl
    /// copies the ones its inner loops need into registers), so the load costs little on any
    /// device; on lavapipe whole steps take the same time either way.
    pub fn params<T: bytemuck::Pod>(&self, label: &str, data: &T) -> wgpu::Buffer {
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: bytemuck::bytes_of(data),
                usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            })
    }

    /// A zero-filled storage buffer of `bytes` bytes (rounded up to 4, minimum 4).
    pub fn buffer(&self, label: &str, bytes: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(4).div_ceil(4) * 4,
            usage: storage_usage(),
            mapped_at_creation: false,
        })
    }

    /// Checks a buffer of `bytes` against the device's binding limit, naming what it holds.
    pub fn check_binding(&self, what: &str, bytes: u64) -> Result<()> {
        if bytes > self.info.max_storage_binding || bytes > self.info.max_buffer_size {
            bail!(
                "{what} needs {} MiB, above this adapter's storage-binding limit of {} MiB \
                 ({}); render at a lower resolution or with fewer Gaussians",
                bytes >> 20,
                self.info.max_storage_binding.min(self.info.max_buffer_size) >> 20,
                self.info.name
            );
        }
        Ok(())
    }

    /// Reads a buffer back to the CPU (blocking). For tests, exports and small scalars.
    pub fn read<T: bytemuck::Pod>(&self, buffer: &wgpu::Buffer, count: usize) -> Vec<T> {
        self.read_at(buffer, 0, count)
    }

    /// Reads `count` elements starting at element `first` (blocking).
    pub fn read_at<T: bytemuck::Pod>(
        &self,
        buffer: &wgpu::Buffer,
        first: usize,
        count: usize,
    ) -> Vec<T> {
        let bytes = (count * std::mem::size_of::<T>()) as u64;
        let start = (first * std::mem::size_of::<T>()) as u64;
        if bytes == 0 {
            return Vec::new();
        }
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes.div_ceil(4) * 4,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(buffer, start, &staging, 0, bytes.div_ceil(4) * 4);
        self.queue.submit(Some(enc.finish()));
        let slice = staging.slice(..);
        slice.map_async(wgpu::MapMode::Read, |r| r.expect("map readback buffer"));
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: None,
                timeout: None,
            })
            .expect("device poll");
        let data = slice.get_mapped_range().expect("mapped range");
        let out = bytemuck::cast_slice::<u8, T>(&data[..bytes as usize]).to_vec();
        drop(data);
        staging.unmap();
        out
    }

    /// Blocks until all submitted work is done (for benchmarks).
    pub fn wait(&self) {
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: None,
                timeout: None,
            })
            .expect("device poll");
    }

    /// Bind group for `pipeline` group 0 with each resource at its binding number.
    pub fn bind(
        &self,
        pipeline: &wgpu::ComputePipeline,
        buffers: &[(u32, wgpu::BindingResource<'_>)],
    ) -> wgpu::BindGroup {
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .map(|(i, r)| wgpu::BindGroupEntry {
                binding: *i,
                resource: r.clone(),
            })
            .collect();
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &pipeline.get_bind_group_layout(0),
            entries: &entries,
        })
    }

    /// Splits `groups` workgroups into an (x, y) grid that respects the per-dimension limit;
    /// kernels recover the linear id as `gid.x + gid.y * (num_workgroups.x * wg_size)`.
    pub fn grid(&self, groups: u32) -> (u32, u32) {
        let max = self.info.max_workgroups_per_dim.max(1);
        if groups <= max {
            (groups.max(1), 1)
        } else {
            (max, groups.div_ceil(max))
        }
    }
}

fn desc_backends() -> wgpu::Backends {
    wgpu::Backends::VULKAN | wgpu::Backends::METAL | wgpu::Backends::DX12
}

pub fn storage_usage() -> wgpu::BufferUsages {
    wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST
}

/// One compute dispatch: pipeline, (binding, resource) pairs and a 1-D workgroup count
/// (split into a 2-D grid when above the per-dimension limit; see [`Gpu::grid`]).
pub fn dispatch(
    gpu: &Gpu,
    enc: &mut wgpu::CommandEncoder,
    pipeline: &wgpu::ComputePipeline,
    buffers: &[(u32, wgpu::BindingResource<'_>)],
    groups: u32,
) {
    let bg = gpu.bind(pipeline, buffers);
    let (x, y) = gpu.grid(groups);
    let mut pass = enc.begin_compute_pass(&Default::default());
    pass.set_pipeline(pipeline);
    pass.set_bind_group(0, &bg, &[]);
    pass.dispatch_workgroups(x, y, 1);
}
