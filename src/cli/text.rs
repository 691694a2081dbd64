//! `ardup-gpu text embed TEXT... --out EMB.safetensors`: runs the text encoder alone.
//!
//! Writes `text.hidden` [B, L, D] (token states, f32), `text.mask` [B, L] (1 = real token) and,
//! for MiniLM, `text.pooled` [B, D] (mean over real tokens, L2-normalised: the
//! sentence-transformers embedding). The texts are right-padded to the longest one; states of
//! padded tokens are not meaningful. The file is the precomputed-embedding format the models
//! read (`weights::TextEmbeddings`), so embeddings from other encoders (T5-XXL) can be
//! written in it and used in place of this command's output.
//!
//! - Empty text: tokenised to `[CLS] [SEP]` and encoded like any other text (a valid, nonzero
//!   embedding). The diffusion models' unconditional branch does *not* use it; classifier-free
//!   guidance takes the all-zero embedding.
//! - Long text: truncated to the encoder's limit (MiniLM: 256 tokens, sentence-transformers'
//!   `max_seq_length`) with a warning on stderr naming the text and both lengths.
//!
//! `--weights` is a directory in the `weights/all-minilm-l6-v2/` layout (`text_encoder.safetensors`,
//! `tokenizer.json`, `sentence_bert_config.json`) or a weight file with a `tokenizer.json` beside
//! it (e.g. a T5 encoder exported by python/ardup_ref/export.py, arch `t5_encoder`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use ardup_gpu::models::text::TextEncoder;
use ardup_gpu::models::TextTokenizer;
use ardup_gpu::tensor::DType;
use ardup_gpu::weights::WeightFile;

use super::gpu_args::GpuArgs;

#[derive(Debug, clap::Args)]
pub struct TextArgs {
    #[command(subcommand)]
    pub command: TextCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum TextCommand {
    /// Encode texts to token states, mask and sentence embedding (safetensors).
    Embed(EmbedArgs),
}

#[derive(Debug, clap::Args)]
pub struct EmbedArgs {
    /// Texts to encode (one sample each; quote multi-word texts).
    #[arg(required = true)]
    pub texts: Vec<String>,
    /// Output safetensors file.
    #[arg(long)]
    pub out: PathBuf,
    /// Weights directory (MiniLM layout) or weight file with tokenizer.json beside it.
    #[arg(long, default_value = "weights/all-minilm-l6-v2")]
    pub weights: PathBuf,
    /// Store MiniLM activations in f16 (faster on GPUs; about 1e-3 relative less accurate).
    #[arg(long)]
    pub f16: bool,
    #[command(flatten)]
    pub gpu: GpuArgs,
}

pub fn run(args: TextArgs) -> anyhow::Result<()> {
    match args.command {
        TextCommand::Embed(a) => embed(a),
    }
}

fn embed(args: EmbedArgs) -> anyhow::Result<()> {
    let gpu = args.gpu.open()?;
    let (file, tokenizer) = locate(&args.weights)?;
    let weights = WeightFile::open(&file)?;
    let dtype = if args.f16 && gpu.supports_f16() {
        DType::F16
    } else {
        DType::F32
    };
    // The encoder first: a wrong component is named as such before a tokenizer is looked for.
    let encoder = TextEncoder::load(&gpu, &weights, dtype)
        .with_context(|| format!("loading text encoder {}", file.display()))?;
    let tok = TextTokenizer::from_dir(&tokenizer)
        .with_context(|| format!("loading the tokenizer in {}", tokenizer.display()))?;
    let texts: Vec<&str> = args.texts.iter().map(String::as_str).collect();
    let batch = tok.encode_batch(&texts)?;
    for w in &batch.warnings {
        eprintln!("warning: {w}");
    }
    let emb = encoder.embed(&gpu, &batch)?;
    let mut meta = BTreeMap::new();
    meta.insert("texts".to_string(), serde_json::to_string(&args.texts)?);
    meta.insert(
        "encoder".to_string(),
        weights.meta().arch.clone().unwrap_or_default(),
    );
    emb.write(&args.out, &meta)?;
    let hidden = emb.hidden.as_ref().map(|h| h.shape.clone());
    eprintln!(
        "wrote {} (text.hidden {hidden:?}, lengths {:?})",
        args.out.display(),
        batch.lengths
    );
    Ok(())
}

/// (weight file, directory holding tokenizer.json) for a directory or a file argument.
fn locate(weights: &Path) -> anyhow::Result<(PathBuf, PathBuf)> {
    if weights.is_dir() {
        return Ok((
            weights.join("text_encoder.safetensors"),
            weights.to_path_buf(),
        ));
    }
    let dir = weights
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    Ok((weights.to_path_buf(), dir.to_path_buf()))
}
