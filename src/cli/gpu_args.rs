use ardup_gpu::gpu::{mesa_shader_cache, Gpu, GpuOptions, ShaderCache};

/// Device selection flags shared by every GPU subcommand.
#[derive(Debug, Clone, clap::Args)]
pub struct GpuArgs {
    /// Adapter to use: a case-insensitive substring of its name (see `ardup-gpu info`).
    #[arg(long, env = "ARDUP_ADAPTER")]
    pub adapter: Option<String>,
    /// Do not use f16 even where the adapter supports it.
    // Boolish so that `ARDUP_FORCE_F32=1` (as README writes it) works, not only `true`.
    #[arg(long, env = "ARDUP_FORCE_F32", value_parser = clap::builder::BoolishValueParser::new())]
    pub force_f32: bool,
    /// Do not use subgroup operations even where the adapter supports them.
    #[arg(long, env = "ARDUP_NO_SUBGROUPS", value_parser = clap::builder::BoolishValueParser::new())]
    pub no_subgroups: bool,
    /// Keep convs off the Winograd path (less memory: it keeps each conv's transformed weight,
    /// 4x its f32 size, for as long as the models are loaded).
    #[arg(long, env = "ARDUP_NO_WINOGRAD", value_parser = clap::builder::BoolishValueParser::new())]
    pub no_winograd: bool,
}

impl GpuArgs {
    pub fn options(&self) -> GpuOptions {
        GpuOptions {
            adapter: self.adapter.clone().filter(|s| !s.is_empty()),
            force_f32: self.force_f32,
            no_subgroups: self.no_subgroups,
            no_winograd: self.no_winograd,
        }
    }

    /// Opens the device, announcing on stderr a software fallback and, on a CPU adapter, a
    /// first run's kernel compilation.
    pub fn open(&self) -> anyhow::Result<Gpu> {
        // Looked at before the device exists: creating it already compiles wgpu's own kernels.
        let shader_cache = mesa_shader_cache();
        let gpu = Gpu::new(&self.options())?;
        if gpu.report.software_fallback && self.adapter.is_none() {
            eprintln!(
                "note: no hardware GPU found; falling back to the software adapter {}",
                gpu.adapter_name()
            );
        }
        if gpu.report.software_fallback {
            match shader_cache {
                Some(ShaderCache::Empty(dir)) => eprintln!(
                    "note: first run on this machine: the CPU Vulkan driver compiles each GPU \
                     kernel as it is first used (about 15 s for a plan); Mesa keeps them in {} \
                     for later runs",
                    dir.display()
                ),
                Some(ShaderCache::Disabled) => eprintln!(
                    "note: MESA_SHADER_CACHE_DISABLE is set, so every run compiles its GPU \
                     kernels again (about 15 s for a plan)"
                ),
                _ => {}
            }
        }
        Ok(gpu)
    }
}
