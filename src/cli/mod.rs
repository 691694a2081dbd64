//! Command-line edge: argument parsing and human/JSON output. Library errors become `anyhow`
//! errors here, with context naming what the user asked for.

use clap::{Parser, Subcommand};

mod actions;
mod bench;
mod bounds;
mod eval;
mod gpu_args;
mod idm;
mod info;
mod label;
mod plan;
mod pose;
mod rules;
mod shard;
mod sim;
mod text;
mod vae;

/// ARDuP on portable GPU compute (Vulkan, Metal, DX12, lavapipe).
#[derive(Debug, Parser)]
#[command(name = "ardup-gpu", version, about)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Adapters found, the one chosen and why, its features and limits.
    Info(info::InfoArgs),
    /// Kernel microbenchmarks (GFLOP/s, GB/s, ratio to a same-run CPU baseline).
    Bench(bench::BenchArgs),
    /// Tabletop manipulation suite: collect datasets, render scenes, replay and evaluate policies.
    Sim(sim::SimArgs),
    /// Latent inverse dynamics: actions between adjacent frame latents, as JSON.
    Idm(idm::IdmArgs),
    /// Text encoder: `text embed TEXT... --out EMB.safetensors`.
    Text(text::TextArgs),
    /// ARDuP plan: active region, six future frames and six actions from an image (or a sim scene).
    Plan(plan::PlanArgs),
    /// Tables 1/2: success rate (95% CI), mean reward and task loss per variant and held-out task.
    Eval(eval::EvalArgs),
    /// Label-free active regions for a dataset: GPU point tracking, colour regions, arm removal.
    Label(label::LabelArgs),
    /// KL-VAE alone: encode an image to a latent file, decode one (optionally with TAESD).
    Vae(vae::VaeArgs),
}

pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Info(args) => info::run(args),
        Command::Bench(args) => bench::run(args),
        Command::Sim(args) => sim::run(args),
        Command::Idm(args) => idm::run(args),
        Command::Text(args) => text::run(args),
        Command::Plan(args) => plan::run_cli(args),
        Command::Eval(args) => eval::run(args),
        Command::Label(args) => label::run(args),
        Command::Vae(args) => vae::run(args),
    }
}
