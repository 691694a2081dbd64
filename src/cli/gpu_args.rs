use ardup_gpu::gpu::{Gpu, GpuOptions};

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
}

impl GpuArgs {
    pub fn options(&self) -> GpuOptions {
        GpuOptions {
            adapter: self.adapter.clone().filter(|s| !s.is_empty()),
            force_f32: self.force_f32,
            no_subgroups: self.no_subgroups,
        }
    }

    /// Opens the device, announcing a software fallback on stderr.
    pub fn open(&self) -> anyhow::Result<Gpu> {
        let gpu = Gpu::new(&self.options())?;
        if gpu.report.software_fallback && self.adapter.is_none() {
            eprintln!(
                "note: no hardware GPU found; falling back to the software adapter {}",
                gpu.adapter_name()
            );
        }
        Ok(gpu)
    }
}
