//! `lkalert guidance …`

#[derive(Debug, clap::Args)]
pub struct GuidanceArgs {}

pub fn run(_args: GuidanceArgs) -> anyhow::Result<()> {
    anyhow::bail!("`lkalert guidance` is not built yet")
}
