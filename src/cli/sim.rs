//! `ardup-gpu sim ...`: collect datasets, render a scene, replay an episode, evaluate policies.

use anyhow::{bail, Context};
use ardup_gpu::sim::dataset::{self, CollectSpec, Episode};
use ardup_gpu::sim::env::Env;
use ardup_gpu::sim::policy::{
    evaluate, ActionNoise, OraclePolicy, Policy, PolicyFactory, RandomPolicy,
};
use ardup_gpu::sim::render::Image;
use ardup_gpu::sim::rules::{rule_table, Rules};
use ardup_gpu::sim::tasks::{resolve, Split, TaskId};
use ardup_gpu::sim::{MAX_SIZE, MIN_SIZE};
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct SimArgs {
    #[command(subcommand)]
    pub command: SimCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum SimCommand {
    /// Oracle demonstrations to episode files (one per pick-and-place) plus index.json.
    Collect(CollectArgs),
    /// Merge the folders of every `sim collect --shard I/N` into one dataset, identical to an
    /// unsharded collection.
    Merge(MergeArgs),
    /// Render one scene (the initial observation) to a PNG.
    Show(ShowArgs),
    /// Animate an episode file as a GIF.
    Replay(ReplayArgs),
    /// Success rate and mean reward of a policy per task.
    Eval(EvalArgs),
    /// List suites and tasks, and each task's rules under `cliport` and `strict` beside
    /// CLIPort's (with the file and line they come from).
    Tasks(TasksArgs),
}

#[derive(Debug, clap::Args)]
pub struct TasksArgs {
    /// The rules table as JSON lines instead of text.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, clap::Args)]
pub struct CollectArgs {
    /// `train`, `test`, `all` or one task name.
    #[arg(long)]
    pub suite: String,
    /// Task instances (demonstrations), round-robin over the suite's tasks.
    #[arg(long, default_value_t = 100, allow_negative_numbers = true, value_parser = super::bounds::count(1, 10_000_000))]
    pub episodes: usize,
    #[arg(long, default_value_t = 64, allow_negative_numbers = true, value_parser = super::bounds::count(ardup_gpu::sim::MIN_SIZE, ardup_gpu::sim::MAX_SIZE))]
    pub size: usize,
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = super::bounds::seed)]
    pub seed: u64,
    /// Colour/object split (default: the suite's; a single held-out task defaults to test).
    #[arg(long)]
    pub split: Option<String>,
    #[arg(long, value_parser = super::rules::parse, default_value = "cliport",
          help = super::rules::HELP)]
    pub rules: Rules,
    /// Collect only shard I of N (1-based) of the instances, for array jobs; `sim merge`
    /// then joins the shard folders.
    #[arg(long, value_name = "I/N", value_parser = super::shard::parse, default_value = "1/1")]
    pub shard: ardup_gpu::shard::Shard,
    /// `task` (each task's own instruction) or `alternative`: on Place Bowl scenes, another
    /// instruction naming other objects on the same scene (block and bowl colours swapped
    /// where the scene allows, else another block colour; metadata `probe`); other tasks'
    /// scenes are skipped. With a `task` collection of the same seeds, the grounding probe
    /// of `python/scripts/check_grounding.py`.
    #[arg(long, default_value = "task", value_parser = parse_instructions)]
    pub instructions: dataset::Instructions,
    #[arg(long)]
    pub out: PathBuf,
    /// Write into an existing non-empty folder (old episode files there are removed first).
    #[arg(long)]
    pub force: bool,
}

fn parse_instructions(s: &str) -> Result<dataset::Instructions, String> {
    dataset::Instructions::parse(s).map_err(|e| e.to_string())
}

#[derive(Debug, clap::Args)]
pub struct MergeArgs {
    /// The shard folders (each with its index.json), in any order.
    #[arg(required = true, num_args = 1..)]
    pub shards: Vec<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
    /// Write into an existing non-empty folder (old episode files there are removed first).
    #[arg(long)]
    pub force: bool,
}

#[derive(Debug, clap::Args)]
pub struct ShowArgs {
    #[arg(long)]
    pub task: String,
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = super::bounds::seed)]
    pub seed: u64,
    /// Rendered side in pixels: the models take 64, the default.
    #[arg(long, default_value_t = 64, allow_negative_numbers = true, value_parser = super::bounds::count(ardup_gpu::sim::MIN_SIZE, ardup_gpu::sim::MAX_SIZE))]
    pub size: usize,
    /// Integer (nearest-neighbour) upscaling of the written picture, 1 to 16: the default 4
    /// shows the models' 64x64 view at 256x256.
    #[arg(long, default_value_t = 4, allow_negative_numbers = true, value_parser = super::bounds::count(1, 16))]
    pub scale: usize,
    #[arg(long)]
    pub split: Option<String>,
    #[arg(long, value_parser = super::rules::parse, default_value = "cliport",
          help = super::rules::HELP)]
    pub rules: Rules,
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// An episode .safetensors file written by `sim collect`.
    pub episode: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    /// Integer upscaling of the frames (1 to 16). An `--out` ending in .png writes the 7
    /// frames side by side instead of a GIF (ending in .gif).
    #[arg(long, default_value_t = 4, allow_negative_numbers = true, value_parser = super::bounds::count(1, 16))]
    pub scale: usize,
}

#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// `oracle` or `random`.
    #[arg(long, default_value = "oracle")]
    pub policy: String,
    #[arg(long, default_value = "test")]
    pub suite: String,
    /// Episodes per task.
    #[arg(long, default_value_t = 100, allow_negative_numbers = true,
          value_parser = super::bounds::count(1, super::bounds::MAX_EPISODES))]
    pub episodes: usize,
    /// First seed; held-out evaluation seeds start at 10000, away from collection seeds.
    #[arg(long, default_value_t = 10000, allow_negative_numbers = true, value_parser = super::bounds::seed)]
    pub seed: u64,
    #[arg(long, default_value_t = 64, allow_negative_numbers = true, value_parser = super::bounds::count(ardup_gpu::sim::MIN_SIZE, ardup_gpu::sim::MAX_SIZE))]
    pub size: usize,
    #[arg(long)]
    pub split: Option<String>,
    #[arg(long, value_parser = super::rules::parse, default_value = "cliport",
          help = super::rules::HELP)]
    pub rules: Rules,
    /// Gaussian error (standard deviation, mm) added to x and y of the oracle's pick and place
    /// at every step: how precisely an action decoder must read them.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true, value_parser = super::bounds::real32(0.0, 1000.0))]
    pub noise_mm: f32,
    /// Gaussian error (standard deviation, degrees) added to the oracle's turn at every step.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true, value_parser = super::bounds::real32(0.0, 360.0))]
    pub noise_deg: f32,
    /// One JSON object per task instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: SimArgs) -> anyhow::Result<()> {
    match args.command {
        SimCommand::Collect(a) => collect(a),
        SimCommand::Merge(a) => merge(a),
        SimCommand::Show(a) => show(a),
        SimCommand::Replay(a) => replay(a),
        SimCommand::Eval(a) => eval(a),
        SimCommand::Tasks(a) => tasks(a),
    }
}

fn tasks(a: TasksArgs) -> anyhow::Result<()> {
    if a.json {
        for line in rule_table() {
            println!("{}", serde_json::to_string(&line)?);
        }
        return Ok(());
    }
    for suite in ["train", "test"] {
        let (tasks, split) = resolve(suite)?;
        println!("{suite} (split {}):", split.name());
        tasks.iter().for_each(|t| println!("  {}", t.name()));
    }
    println!("extra:");
    ardup_gpu::sim::tasks::EXTRA_TASKS
        .iter()
        .for_each(|t| println!("  {}", t.name()));
    println!(
        "\nrules (--rules cliport, the default, or strict; CLIPort sources are files of \
         cliport/cliport at 2be5c47, under cliport/ and cliport/tasks/):"
    );
    for l in rule_table() {
        println!("\n{} / {}", l.task, l.rule);
        println!("  CLIPort: {} ({})", l.cliport, l.source);
        println!("  cliport: {}", l.here_cliport);
        println!("  strict:  {}", l.here_strict);
        if !l.differs.is_empty() {
            println!("  differs from CLIPort because {}", l.differs);
        }
    }
    Ok(())
}

fn check_size(size: usize) -> anyhow::Result<()> {
    if !(MIN_SIZE..=MAX_SIZE).contains(&size) {
        bail!("--size {size} is out of range {MIN_SIZE}..={MAX_SIZE} (64, 128 and 256 are the usual sizes)");
    }
    Ok(())
}

fn suite_split(name: &str, split: &Option<String>) -> anyhow::Result<(Vec<TaskId>, Split)> {
    let (tasks, default) = resolve(name)?;
    let split = match split {
        Some(s) => Split::parse(s)?,
        None => default,
    };
    Ok((tasks, split))
}

/// Refuses a non-empty folder unless forced; when forced, removes only files this command
/// writes (episodes, temporaries, the index), never anything else.
fn prepare_out(out: &Path, force: bool) -> anyhow::Result<()> {
    if out.exists() {
        let entries: Vec<_> = std::fs::read_dir(out)
            .with_context(|| format!("reading output folder {}", out.display()))?
            .collect::<Result<_, _>>()?;
        if !entries.is_empty() && !force {
            bail!(
                "output folder {} exists and is not empty; pass --force to write into it",
                out.display()
            );
        }
        for e in entries {
            let name = e.file_name().to_string_lossy().to_string();
            if name.ends_with(".safetensors") || name.ends_with(".tmp") || name == "index.json" {
                std::fs::remove_file(e.path())
                    .with_context(|| format!("removing {}", e.path().display()))?;
            }
        }
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))
}

fn collect(a: CollectArgs) -> anyhow::Result<()> {
    check_size(a.size)?;
    let (tasks, split) = suite_split(&a.suite, &a.split)?;
    prepare_out(&a.out, a.force)?;
    let bar = indicatif::ProgressBar::new(a.episodes as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} instances {per_sec} eta {eta}",
        )
        .context("progress bar template")?,
    );
    let spec = CollectSpec {
        suite: &a.suite,
        tasks,
        split,
        instances: a.episodes,
        seed: a.seed,
        size: a.size,
        rules: a.rules,
        shard: a.shard,
        instructions: a.instructions,
        out: &a.out,
    };
    let start = std::time::Instant::now();
    let index = dataset::collect(&spec, &mut |i| bar.set_position(i as u64))
        .with_context(|| format!("collecting {} into {}", a.suite, a.out.display()))?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let skipped: usize = index.tasks.iter().map(|t| t.without_alternative).sum();
    if skipped > 0 {
        println!("{skipped} scenes without an alternative instruction skipped");
    }
    println!(
        "{} instances -> {} episode files ({} rejected) in {:.2} s: {:.1} instances/s, {:.1} episode files/s; index at {}",
        index.instances,
        index.episodes,
        index.rejected,
        secs,
        index.instances as f64 / secs,
        index.episodes as f64 / secs,
        a.out.join("index.json").display()
    );
    Ok(())
}

fn show(a: ShowArgs) -> anyhow::Result<()> {
    check_size(a.size)?;
    let task = TaskId::parse(&a.task)?;
    let split = match &a.split {
        Some(s) => Split::parse(s)?,
        None => task.default_split(),
    };
    let env = Env::reset(task, split, a.seed, a.rules)
        .with_context(|| format!("sampling {} seed {}", a.task, a.seed))?;
    let img = env.observe(a.size).image;
    let side = (a.size * a.scale) as u32;
    image::RgbaImage::from_raw(side, side, upscale(&img, a.scale))
        .context("scene picture size")?
        .save(&a.out)
        .with_context(|| format!("writing {}", a.out.display()))?;
    println!(
        "{}: \"{}\" ({}x{} px, shown at {side}x{side}) -> {}",
        task.name(),
        env.instruction(),
        a.size,
        a.size,
        a.out.display()
    );
    Ok(())
}

fn merge(a: MergeArgs) -> anyhow::Result<()> {
    prepare_out(&a.out, a.force)?;
    let index = dataset::merge(&a.shards, &a.out)
        .with_context(|| format!("merging {} shards into {}", a.shards.len(), a.out.display()))?;
    println!(
        "{} shards -> {} instances, {} episode files; index at {}",
        a.shards.len(),
        index.instances,
        index.episodes,
        a.out.join("index.json").display()
    );
    Ok(())
}

fn upscale(img: &Image, k: usize) -> Vec<u8> {
    let (w, h) = (img.width * k, img.height * k);
    let mut out = Vec::with_capacity(w * h * 4);
    for y in 0..h {
        for x in 0..w {
            let i = ((y / k) * img.width + x / k) * 3;
            out.extend_from_slice(&img.data[i..i + 3]);
            out.push(255);
        }
    }
    out
}

/// All frames side by side, for looking at an episode where GIFs cannot be shown.
fn contact_sheet(ep: &Episode, k: usize, out: &Path) -> anyhow::Result<()> {
    let s = ep.meta.size * k;
    let mut sheet = image::RgbaImage::new((s * dataset::FRAMES) as u32, s as u32);
    for f in 0..dataset::FRAMES {
        let buf = image::RgbaImage::from_raw(s as u32, s as u32, upscale(&ep.frame(f), k))
            .context("frame size")?;
        image::imageops::replace(&mut sheet, &buf, (f * s) as i64, 0);
    }
    sheet
        .save(out)
        .with_context(|| format!("writing {}", out.display()))
}

fn replay(a: ReplayArgs) -> anyhow::Result<()> {
    let ext = a.out.extension().and_then(|e| e.to_str()).unwrap_or("");
    if ext != "gif" && ext != "png" {
        bail!(
            "--out {}: replay writes a .gif (the animation) or a .png (the frames side by side)",
            a.out.display()
        );
    }
    let ep = Episode::load(&a.episode)?;
    let k = a.scale;
    if ext == "png" {
        contact_sheet(&ep, k, &a.out)?;
        println!(
            "{} (\"{}\") -> {}",
            a.episode.display(),
            ep.meta.instruction,
            a.out.display()
        );
        return Ok(());
    }
    let file =
        std::fs::File::create(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut enc = image::codecs::gif::GifEncoder::new(file);
    enc.set_repeat(image::codecs::gif::Repeat::Infinite)?;
    let side = (ep.meta.size * k) as u32;
    for f in 0..dataset::FRAMES {
        let buf = image::RgbaImage::from_raw(side, side, upscale(&ep.frame(f), k))
            .context("frame size")?;
        let delay = image::Delay::from_numer_denom_ms(if f == 0 { 800 } else { 400 }, 1);
        enc.encode_frame(image::Frame::from_parts(buf, 0, 0, delay))
            .with_context(|| format!("writing {}", a.out.display()))?;
    }
    println!(
        "{} (\"{}\") -> {}",
        a.episode.display(),
        ep.meta.instruction,
        a.out.display()
    );
    Ok(())
}

fn eval(a: EvalArgs) -> anyhow::Result<()> {
    check_size(a.size)?;
    let (tasks, split) = suite_split(&a.suite, &a.split)?;
    let noise = ActionNoise {
        xy: a.noise_mm * 1e-3,
        yaw: a.noise_deg.to_radians(),
    };
    if (noise.xy > 0.0 || noise.yaw > 0.0) && a.policy != "oracle" {
        bail!(
            "--noise-mm and --noise-deg perturb the oracle; they do not apply to --policy {}",
            a.policy
        );
    }
    let mut make: Box<PolicyFactory> = match a.policy.as_str() {
        "oracle" if noise.xy > 0.0 || noise.yaw > 0.0 => {
            Box::new(move |env: &Env| Box::new(OraclePolicy::noisy(env, noise)) as Box<dyn Policy>)
        }
        "oracle" => Box::new(|env: &Env| Box::new(OraclePolicy::new(env)) as Box<dyn Policy>),
        "random" => Box::new(|env: &Env| Box::new(RandomPolicy::new(env.seed)) as Box<dyn Policy>),
        p => bail!("unknown policy {p:?}; valid policies: oracle, random"),
    };
    for task in tasks {
        let s = evaluate(task, split, a.seed, a.episodes, a.size, a.rules, &mut make)
            .with_context(|| format!("evaluating {}", task.name()))?;
        if a.json {
            println!("{}", serde_json::to_string(&s)?);
        } else {
            println!(
                "{:40} rules {:7}  episodes {:4}  success {:6.3}  mean reward {:6.3}",
                s.task, s.rules, s.episodes, s.success_rate, s.mean_reward
            );
        }
    }
    Ok(())
}
