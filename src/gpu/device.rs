use std::sync::Arc;

use wgpu::util::DeviceExt;

use super::pipelines::{CompiledPipeline, PipelineCache, PipelineKey};
use crate::error::{Error, Result};

/// What kind of adapter we run on; the kernels' tile tables are keyed by this.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
pub enum AdapterClass {
    /// Mesa's CPU Vulkan (llvmpipe): wide vector loads and register blocking pay, shared memory does not.
    Lavapipe,
    Nvidia,
    Amd,
    Intel,
    Apple,
    Other,
}

impl AdapterClass {
    fn of(info: &wgpu::AdapterInfo) -> Self {
        let name = info.name.to_lowercase();
        if name.contains("llvmpipe") || name.contains("lavapipe") {
            return AdapterClass::Lavapipe;
        }
        match info.vendor {
            0x10de => AdapterClass::Nvidia,
            0x1002 | 0x1022 => AdapterClass::Amd,
            0x8086 => AdapterClass::Intel,
            0x106b => AdapterClass::Apple,
            _ if name.contains("apple") => AdapterClass::Apple,
            _ => AdapterClass::Other,
        }
    }
}

/// How to choose and configure the device.
#[derive(Debug, Clone, Default)]
pub struct GpuOptions {
    /// Case-insensitive substring of the adapter name (`--adapter`, `ARDUP_ADAPTER`).
    pub adapter: Option<String>,
    /// Do not enable SHADER_F16 even if present (f16 tensors then become unavailable).
    pub force_f32: bool,
    /// Do not enable SUBGROUP even if present; kernels use their workgroup-memory fallbacks.
    pub no_subgroups: bool,
    /// Keep convs off the Winograd path where the tile table would take it: it keeps each conv's
    /// transformed weight (4x its f32 size) for the graph's life.
    pub no_winograd: bool,
}

impl GpuOptions {
    /// Options from the environment: ARDUP_ADAPTER, ARDUP_FORCE_F32, ARDUP_NO_SUBGROUPS,
    /// ARDUP_NO_WINOGRAD.
    pub fn from_env() -> Self {
        let flag = |k: &str| std::env::var(k).is_ok_and(|v| !v.is_empty() && v != "0");
        GpuOptions {
            adapter: std::env::var("ARDUP_ADAPTER")
                .ok()
                .filter(|s| !s.is_empty()),
            force_f32: flag("ARDUP_FORCE_F32"),
            no_subgroups: flag("ARDUP_NO_SUBGROUPS"),
            no_winograd: flag("ARDUP_NO_WINOGRAD"),
        }
    }
}

/// Everything `ardup-gpu info` prints: what was found, what was chosen and why.
#[derive(Debug, Clone, serde::Serialize)]
pub struct AdapterReport {
    pub found: Vec<String>,
    pub chosen: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub class: AdapterClass,
    pub reason: String,
    pub software_fallback: bool,
    pub features: Vec<String>,
    pub limits: Vec<(String, u64)>,
    pub subgroup_size: Option<u32>,
}

/// A device, its queue, and the per-device caches. Create one per process and share it.
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub class: AdapterClass,
    pub features: wgpu::Features,
    pub limits: wgpu::Limits,
    pub report: AdapterReport,
    pub(crate) pipelines: PipelineCache,
    shader_checks: bool,
    /// [`GpuOptions::no_winograd`].
    pub no_winograd: bool,
}

impl std::fmt::Debug for Gpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Gpu({} / {:?})", self.info.name, self.info.backend)
    }
}

fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type)
}

fn rank(info: &wgpu::AdapterInfo) -> (u8, u8) {
    let kind = match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 4,
        wgpu::DeviceType::IntegratedGpu => 3,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 1,
        wgpu::DeviceType::Cpu => 0,
    };
    // Native compute backends first: GL lacks f16 and subgroups.
    let backend = match info.backend {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 1,
        _ => 0,
    };
    (kind, backend)
}

impl Gpu {
    /// Chooses an adapter (hardware GPUs first; `options.adapter` picks by name) and opens a
    /// device with the adapter's own limits.
    pub fn new(options: &GpuOptions) -> Result<Gpu> {
        let instance =
            wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        if adapters.is_empty() {
            return Err(Error::NoAdapter("wgpu enumerated no adapters".into()));
        }
        let found: Vec<String> = adapters.iter().map(|a| describe(&a.get_info())).collect();
        let (adapter, reason) = match &options.adapter {
            Some(wanted) => {
                let needle = wanted.to_lowercase();
                let mut matching: Vec<_> = adapters
                    .into_iter()
                    .filter(|a| a.get_info().name.to_lowercase().contains(&needle))
                    .collect();
                matching.sort_by_key(|a| std::cmp::Reverse(rank(&a.get_info())));
                let Some(adapter) = matching.into_iter().next() else {
                    return Err(Error::UnknownAdapter {
                        wanted: wanted.clone(),
                        found: found.join("; "),
                    });
                };
                (adapter, format!("name matches {wanted:?}"))
            }
            None => {
                let mut sorted = adapters;
                sorted.sort_by_key(|a| std::cmp::Reverse(rank(&a.get_info())));
                let adapter = sorted.into_iter().next().expect("non-empty");
                let reason = if adapter.get_info().device_type == wgpu::DeviceType::Cpu {
                    "no hardware GPU found: using the software adapter (fallback)".to_string()
                } else {
                    "highest ranked: discrete > integrated > virtual > other > software".to_string()
                };
                (adapter, reason)
            }
        };
        Self::open(adapter, options, found, reason)
    }

    fn open(
        adapter: wgpu::Adapter,
        options: &GpuOptions,
        found: Vec<String>,
        reason: String,
    ) -> Result<Gpu> {
        let info = adapter.get_info();
        let mut wanted = wgpu::Features::TIMESTAMP_QUERY
            | wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS
            | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES;
        if !options.force_f32 {
            wanted |= wgpu::Features::SHADER_F16;
        }
        if !options.no_subgroups {
            wanted |= wgpu::Features::SUBGROUP;
        }
        let features = adapter.features() & wanted;
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("ardup-gpu"),
            required_features: features,
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| Error::Device {
            adapter: describe(&info),
            message: e.to_string(),
        })?;
        let class = AdapterClass::of(&info);
        let subgroup_size = features
            .contains(wgpu::Features::SUBGROUP)
            .then_some(info.subgroup_min_size)
            .filter(|&s| s > 0);
        let report = AdapterReport {
            found,
            chosen: info.name.clone(),
            backend: format!("{:?}", info.backend),
            device_type: format!("{:?}", info.device_type),
            driver: format!("{} {}", info.driver, info.driver_info),
            class,
            software_fallback: info.device_type == wgpu::DeviceType::Cpu,
            reason,
            features: features.iter_names().map(|(n, _)| n.to_string()).collect(),
            limits: limit_table(&limits),
            subgroup_size,
        };
        let shader_checks = std::env::var("ARDUP_SHADER_CHECKS").is_ok_and(|v| v == "1");
        Ok(Gpu {
            device,
            queue,
            info,
            class,
            features,
            limits,
            report,
            pipelines: PipelineCache::from_env(),
            shader_checks,
            no_winograd: options.no_winograd,
        })
    }

    pub fn supports_f16(&self) -> bool {
        self.features.contains(wgpu::Features::SHADER_F16)
    }

    pub fn supports_subgroups(&self) -> bool {
        self.features.contains(wgpu::Features::SUBGROUP)
    }

    pub fn supports_timestamps(&self) -> bool {
        self.features.contains(wgpu::Features::TIMESTAMP_QUERY)
    }

    /// Whether wgpu's bounds-checking transform is applied to shaders (`ARDUP_SHADER_CHECKS=1`).
    /// Off by default: the kernels guard their own accesses, and the transform costs up to 3x.
    pub fn shader_checks(&self) -> bool {
        self.shader_checks
    }

    /// Name for messages: "llvmpipe (LLVM 15.0.6, 256 bits) / Vulkan".
    pub fn adapter_name(&self) -> String {
        format!("{} / {:?}", self.info.name, self.info.backend)
    }

    /// Errors (naming the tensor and the limit) if one binding of `bytes` cannot be made.
    pub fn check_binding_size(&self, what: &str, bytes: u64) -> Result<()> {
        let limit = self.limits.max_storage_buffer_binding_size;
        if bytes > limit {
            return Err(Error::BindingLimit {
                tensor: what.to_string(),
                bytes,
                limit_name: "max_storage_buffer_binding_size",
                limit,
            });
        }
        Ok(())
    }

    pub fn check_buffer_size(&self, what: &str, bytes: u64) -> Result<()> {
        let limit = self.limits.max_buffer_size;
        if bytes > limit {
            return Err(Error::BindingLimit {
                tensor: what.to_string(),
                bytes,
                limit_name: "max_buffer_size",
                limit,
            });
        }
        Ok(())
    }

    pub(crate) fn storage_usage() -> wgpu::BufferUsages {
        wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST
    }

    pub fn create_storage_buffer(&self, bytes: u64, label: &str) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(16).div_ceil(16) * 16,
            usage: Self::storage_usage(),
            mapped_at_creation: false,
        })
    }

    pub fn create_storage_buffer_init(&self, contents: &[u8], label: &str) -> wgpu::Buffer {
        let mut padded;
        let contents = if !contents.len().is_multiple_of(16) || contents.is_empty() {
            padded = contents.to_vec();
            padded.resize(contents.len().max(16).div_ceil(16) * 16, 0);
            &padded[..]
        } else {
            contents
        };
        self.device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents,
                usage: Self::storage_usage(),
            })
    }

    /// The pipeline for `key`, compiled on first use.
    pub(crate) fn pipeline(&self, key: &PipelineKey) -> Result<Arc<CompiledPipeline>> {
        if key.needs_f16() && !self.supports_f16() {
            return Err(Error::Shader {
                file: key.shader.into(),
                entry: key.entry.into(),
                message: format!(
                    "f16 storage needs SHADER_F16, which {} does not offer (use f32)",
                    self.adapter_name()
                ),
            });
        }
        self.pipelines.get(&self.device, key, self.shader_checks)
    }

    /// Reads `bytes` bytes at `offset` of `buffer` (submits outstanding work and waits).
    pub fn read_buffer(&self, buffer: &wgpu::Buffer, offset: u64, bytes: u64) -> Result<Vec<u8>> {
        let aligned = bytes.div_ceil(wgpu::COPY_BUFFER_ALIGNMENT) * wgpu::COPY_BUFFER_ALIGNMENT;
        let aligned = aligned.min(buffer.size() - offset).max(4);
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: aligned,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut encoder = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("readback"),
            });
        encoder.copy_buffer_to_buffer(buffer, offset, &staging, 0, aligned);
        self.queue.submit([encoder.finish()]);
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait()?;
        rx.recv()
            .map_err(|e| Error::Readback(e.to_string()))?
            .map_err(|e| Error::Readback(e.to_string()))?;
        let data = slice
            .get_mapped_range()
            .map_err(|e| Error::Readback(e.to_string()))?[..bytes as usize]
            .to_vec();
        staging.unmap();
        Ok(data)
    }

    /// Blocks until the queue is idle.
    pub fn wait(&self) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| Error::Readback(e.to_string()))
    }
}

fn limit_table(l: &wgpu::Limits) -> Vec<(String, u64)> {
    [
        (
            "max_storage_buffer_binding_size",
            l.max_storage_buffer_binding_size,
        ),
        ("max_buffer_size", l.max_buffer_size),
        (
            "max_uniform_buffer_binding_size",
            l.max_uniform_buffer_binding_size,
        ),
        (
            "max_storage_buffers_per_shader_stage",
            l.max_storage_buffers_per_shader_stage as u64,
        ),
        (
            "max_compute_workgroup_storage_size",
            l.max_compute_workgroup_storage_size as u64,
        ),
        (
            "max_compute_invocations_per_workgroup",
            l.max_compute_invocations_per_workgroup as u64,
        ),
        (
            "max_compute_workgroup_size_x",
            l.max_compute_workgroup_size_x as u64,
        ),
        (
            "max_compute_workgroups_per_dimension",
            l.max_compute_workgroups_per_dimension as u64,
        ),
        (
            "min_uniform_buffer_offset_alignment",
            l.min_uniform_buffer_offset_alignment as u64,
        ),
        (
            "min_storage_buffer_offset_alignment",
            l.min_storage_buffer_offset_alignment as u64,
        ),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}
