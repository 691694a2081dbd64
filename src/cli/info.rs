use super::gpu_args::GpuArgs;

#[derive(Debug, clap::Args)]
pub struct InfoArgs {
    #[command(flatten)]
    pub gpu: GpuArgs,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: InfoArgs) -> anyhow::Result<()> {
    let gpu = args.gpu.open()?;
    let r = &gpu.report;
    if args.json {
        println!("{}", serde_json::to_string_pretty(r)?);
        return Ok(());
    }
    println!("adapters found:");
    for a in &r.found {
        println!("  {a}");
    }
    println!("chosen: {} ({}, {})", r.chosen, r.backend, r.device_type);
    println!("  why: {}", r.reason);
    println!("  driver: {}", r.driver.trim());
    println!("  class: {:?} (selects the kernels' tile table)", r.class);
    println!("  features: {}", r.features.join(", "));
    println!(
        "  f16 storage: {}; subgroups: {}; timestamps: {}",
        yes(gpu.supports_f16()),
        match r.subgroup_size {
            Some(s) if gpu.supports_subgroups() => format!("yes (size {s})"),
            _ => "no".into(),
        },
        yes(gpu.supports_timestamps())
    );
    println!("  limits:");
    for (k, v) in &r.limits {
        println!("    {k:<40} {v}");
    }
    Ok(())
}

fn yes(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}
