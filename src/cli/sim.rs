//! `ardup-gpu sim ...` (filled in by the tabletop-suite work).

#[derive(Debug, clap::Args)]
pub struct SimArgs {}

pub fn run(_args: SimArgs) -> anyhow::Result<()> {
    anyhow::bail!("the tabletop suite is not built yet")
}
