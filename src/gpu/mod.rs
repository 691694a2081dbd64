//! Device layer: adapter choice, device with the adapter's own limits, pipeline cache, shader
//! registry and the timestamp profiler.

mod device;
mod driver_cache;
mod pipelines;
mod profiler;
pub mod shaders;

pub use device::{AdapterClass, AdapterReport, Gpu, GpuOptions};
pub use driver_cache::{mesa_shader_cache, ShaderCache};
pub(crate) use pipelines::CompiledPipeline;
pub use pipelines::{BindingKind, PipelineCache, PipelineKey};
pub use profiler::{OpTiming, ProfileReport};
