//! The `lkalert` command line. Each subcommand lives in its own module.

use clap::{Parser, Subcommand};

pub mod allocator;
pub mod dataset;
pub mod device;
pub mod eval;
pub mod guidance;
pub mod healthcheck;
pub mod lanenet;
pub mod replay;
pub mod serve;
pub mod vlm;

#[derive(Debug, Parser)]
#[command(
    name = "lkalert",
    version,
    about = "Lane Keeping Assist failure alerts"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the vision-language model by hand (check a checkpoint).
    #[command(subcommand)]
    Vlm(vlm::VlmCommand),
    /// Compute LaneNet guidance images for frames.
    Guidance(guidance::GuidanceArgs),
    /// LaneNet training data from the public LaneNet's masks, and scores against them.
    #[command(subcommand)]
    Lanenet(lanenet::LanenetCommand),
    /// Serve POST /predict.
    Serve(Box<serve::ServeArgs>),
    /// Evaluate a model pack on a labelled set with the paper's metrics.
    Eval(Box<eval::EvalArgs>),
    /// Make fine-tuning data from a labelled set, with the inputs the service feeds the model.
    #[command(subcommand)]
    Dataset(dataset::DatasetCommand),
    /// Exit 0 when a URL answers HTTP 200 (the container HEALTHCHECK).
    Healthcheck(healthcheck::HealthcheckArgs),
    /// Play an OpenLKA clip against a running server and print the alert timeline.
    Replay(replay::ReplayArgs),
}

/// Runs the parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Vlm(cmd) => vlm::run(cmd),
        Command::Guidance(args) => guidance::run(args),
        Command::Lanenet(cmd) => lanenet::run(cmd),
        Command::Serve(args) => serve::run(*args),
        Command::Eval(args) => eval::run(*args),
        Command::Dataset(cmd) => dataset::run(cmd),
        Command::Healthcheck(args) => healthcheck::run(args),
        Command::Replay(args) => replay::run(args),
    }
}
