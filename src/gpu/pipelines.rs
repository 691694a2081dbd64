use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use super::shaders;
use crate::dtype::DType;
use crate::error::{Error, Result};

/// Access mode of a storage binding; must match the WGSL declaration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BindingKind {
    /// `var<storage, read>`
    ReadOnly,
    /// `var<storage, read_write>`
    ReadWrite,
}

/// Identifies one compiled pipeline: shader file, entry point, storage dtype, override constants
/// and the storage-binding signature (binding 0 is always the uniform parameter block).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PipelineKey {
    pub shader: &'static str,
    pub entry: &'static str,
    pub dtype: DType,
    /// Override constants by name, values as f64 bit patterns (so the key can be hashed).
    pub constants: Vec<(String, u64)>,
    pub bindings: Vec<BindingKind>,
}

impl PipelineKey {
    /// Whether the key stores f16, which needs the device's SHADER_F16.
    pub fn needs_f16(&self) -> bool {
        self.dtype == DType::F16
    }
}

pub(crate) struct CompiledPipeline {
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
    /// `shader::entry dtype [constants]`, for logs.
    pub name: String,
}

/// Caches shader modules per (file, dtype) and pipelines per [`PipelineKey`], per device.
#[derive(Default)]
pub struct PipelineCache {
    modules: Mutex<HashMap<(&'static str, DType), Arc<wgpu::ShaderModule>>>,
    pipelines: Mutex<HashMap<PipelineKey, Arc<CompiledPipeline>>>,
    /// Print each pipeline's creation time on stderr, and each new graph's dispatch times on a
    /// first run (`ARDUP_LOG_PIPELINES=1`).
    log_creation: bool,
}

impl PipelineCache {
    /// An empty cache; `log_creation` from the environment.
    pub fn from_env() -> Self {
        let log_creation = std::env::var("ARDUP_LOG_PIPELINES")
            .is_ok_and(|v| !v.is_empty() && v != "0" && !v.eq_ignore_ascii_case("false"));
        PipelineCache {
            log_creation,
            ..Default::default()
        }
    }

    /// Whether `ARDUP_LOG_PIPELINES` asked for creation and first-dispatch times.
    pub fn logs(&self) -> bool {
        self.log_creation
    }

    pub fn len(&self) -> usize {
        self.pipelines.lock().map(|p| p.len()).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

fn layout_entries(bindings: &[BindingKind]) -> Vec<wgpu::BindGroupLayoutEntry> {
    let mut entries = vec![wgpu::BindGroupLayoutEntry {
        binding: 0,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset: true,
            min_binding_size: None,
        },
        count: None,
    }];
    for (i, kind) in bindings.iter().enumerate() {
        entries.push(wgpu::BindGroupLayoutEntry {
            binding: i as u32 + 1,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage {
                    read_only: *kind == BindingKind::ReadOnly,
                },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        });
    }
    entries
}

impl PipelineCache {
    /// The shader module of `shader` at `dtype` on `device`, built on first use; `checked` applies
    /// wgpu's bounds-checking transform (see `Gpu::shader_checks`). The device checks that it can
    /// store `dtype` before asking.
    fn module(
        &self,
        device: &wgpu::Device,
        shader: &'static str,
        dtype: DType,
        entry: &str,
        checked: bool,
    ) -> Result<Arc<wgpu::ShaderModule>> {
        let mut modules = self.modules.lock().expect("pipeline cache poisoned");
        if let Some(m) = modules.get(&(shader, dtype)) {
            return Ok(m.clone());
        }
        // naga first: its messages name the line; wgpu's validation then checks device capabilities.
        shaders::validate(shader, dtype, "")?;
        let text = shaders::instantiate(shader, dtype)?;
        let desc = wgpu::ShaderModuleDescriptor {
            label: Some(shader),
            source: wgpu::ShaderSource::Wgsl(text.into()),
        };
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = if checked {
            device.create_shader_module(desc)
        } else {
            // SAFETY: every kernel guards its own buffer accesses against the shapes in its uniform
            // block; the tests run each kernel on odd shapes against a CPU reference.
            unsafe {
                device.create_shader_module_trusted(desc, wgpu::ShaderRuntimeChecks::unchecked())
            }
        };
        if let Some(err) = pollster::block_on(scope.pop()) {
            return Err(Error::Shader {
                file: shader.into(),
                entry: entry.into(),
                message: err.to_string(),
            });
        }
        let module = Arc::new(module);
        modules.insert((shader, dtype), module.clone());
        Ok(module)
    }

    /// The pipeline for `key` on `device`, compiled on first use (`checked` as for the module).
    pub(crate) fn get(
        &self,
        device: &wgpu::Device,
        key: &PipelineKey,
        checked: bool,
    ) -> Result<Arc<CompiledPipeline>> {
        if let Some(p) = self.pipelines.lock().expect("poisoned").get(key) {
            return Ok(p.clone());
        }
        let started = std::time::Instant::now();
        let module = self.module(device, key.shader, key.dtype, key.entry, checked)?;
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(key.entry),
            entries: &layout_entries(&key.bindings),
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(key.entry),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let constants: Vec<(&str, f64)> = key
            .constants
            .iter()
            .map(|(k, v)| (k.as_str(), f64::from_bits(*v)))
            .collect();
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(&format!("{}::{}", key.shader, key.entry)),
            layout: Some(&pipeline_layout),
            module: &module,
            entry_point: Some(key.entry),
            compilation_options: wgpu::PipelineCompilationOptions {
                constants: &constants,
                zero_initialize_workgroup_memory: false,
            },
            cache: None,
        });
        if let Some(err) = pollster::block_on(scope.pop()) {
            return Err(Error::Shader {
                file: key.shader.into(),
                entry: key.entry.into(),
                message: err.to_string(),
            });
        }
        let constants: Vec<String> = key
            .constants
            .iter()
            .map(|(k, v)| format!("{k}={}", f64::from_bits(*v)))
            .collect();
        let name = format!(
            "{}::{} {:?} [{}]",
            key.shader,
            key.entry,
            key.dtype,
            constants.join(",")
        );
        if self.log_creation {
            eprintln!(
                "pipeline {name} created in {:.1} ms",
                started.elapsed().as_secs_f64() * 1e3
            );
        }
        let compiled = Arc::new(CompiledPipeline {
            pipeline,
            layout,
            name,
        });
        self.pipelines
            .lock()
            .expect("poisoned")
            .insert(key.clone(), compiled.clone());
        Ok(compiled)
    }
}
