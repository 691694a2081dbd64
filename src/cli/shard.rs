//! `--shard I/N`, shared by `eval`, `label` and `sim collect`.

use ardup_gpu::shard::Shard;

/// clap value parser: a malformed value is refused with the form expected.
pub fn parse(s: &str) -> Result<Shard, String> {
    Shard::parse(s).map_err(|e| e.to_string())
}
