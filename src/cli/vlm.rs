//! `lkalert vlm …`

use clap::Subcommand;

#[derive(Debug, Subcommand)]
pub enum VlmCommand {}

pub fn run(cmd: VlmCommand) -> anyhow::Result<()> {
    match cmd {}
}
