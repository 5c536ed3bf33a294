//! `lkalert serve …`: the alerting HTTP service.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};

use crate::model::PipelineFactory;
use crate::pack::ModelPack;
use crate::pipeline::ModelFactory;
use crate::server::config::{ConfigArgs, ServerConfig};
use crate::server::RunningServer;

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub config: ConfigArgs,
    /// Model pack directory (with lkalert-pack.toml); the embedded default pack when absent.
    #[arg(long, env = "LKALERT_MODEL_PACK")]
    pub model_pack: Option<PathBuf>,
    #[command(flatten)]
    pub device: super::device::DeviceArgs,
    /// Whether the VLM's bf16 weights, which can be served where they lie in the checkpoint's
    /// memory mapping, are copied into the process's own memory: `auto` (the default: read in,
    /// then kept in the mapping where at least 80 % of it is on 2 MiB pages, as fast as a copy
    /// there, ready in under a second; else read again from the disk into large folios where
    /// that is measured faster than a copy and works, else copied before ready), `before-ready`
    /// (always copied first: ready in 10-97 s for a 3B pack), `never` (kept in the mapping: samples up
    /// to 1.34x slower where the page cache holds the pack in small pages), `background` (ready
    /// at once, copied on low-priority threads while serving: the first requests run far
    /// slower beside the copy). While mapped, the pack's files must not be written over
    /// (replace a pack by a new directory or a rename)
    #[arg(
        long,
        env = "LKALERT_WEIGHTS_IN_MEMORY",
        value_enum,
        default_value_t = WeightsInMemory::Auto
    )]
    pub weights_in_memory: WeightsInMemory,
}

/// See [`ServeArgs::weights_in_memory`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum WeightsInMemory {
    Auto,
    Background,
    BeforeReady,
    Never,
}

pub fn run(args: ServeArgs) -> Result<()> {
    let config = args.config.resolve()?;
    init_logging(config.log_json);
    let pack = match &args.model_pack {
        Some(dir) => ModelPack::open_dir(dir)?,
        None => crate::pack::default_pack()?,
    };
    let device = args.device.device.open()?;
    let factory = build_pipeline(&pack, &config, &device, args.weights_in_memory)?;
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    let served = runtime.block_on(serve(config, factory, pack));
    // `serve` returns within the grace period; a task still blocked then (a frame decode) must
    // not hold the process, as dropping the runtime would.
    runtime.shutdown_background();
    served
}

const COPIED_AT_LOAD: &str = "copied into memory at load";

/// Loads LaneNet and the VLM of `pack` once; the factory gives each worker a pipeline sharing
/// the weights (`config.threads_per_worker` sizes each worker's compute threads).
fn build_pipeline(
    pack: &ModelPack,
    config: &ServerConfig,
    device: &candle_core::Device,
    weights_in_memory: WeightsInMemory,
) -> Result<Arc<dyn PipelineFactory>> {
    let started = std::time::Instant::now();
    // Copied first: read straight into the model's buffers (`pread`), the load measured before
    // the mapping was used, rather than copied out of the mapping after.
    crate::vlm::weights::copy_weights_at_load(weights_in_memory == WeightsInMemory::BeforeReady);
    let mut factory = ModelFactory::load(pack, device, config.threads_per_worker)?;
    let mapped = factory.mapped_weights();
    if !mapped.is_empty() {
        factory.set_weights_placement(place_weights(&mapped, weights_in_memory));
    } else if factory.info().bf16_kernels.is_some() {
        factory.set_weights_placement(COPIED_AT_LOAD.to_string());
    }
    let info = factory.info();
    tracing::info!(
        pack = %info.name,
        backbone = %info.backbone,
        untrained = info.untrained,
        load_ms = started.elapsed().as_millis() as u64,
        "model pack loaded"
    );
    if info.untrained {
        tracing::warn!("serving an UNTRAINED model pack: answers are not meaningful alerts");
    }
    Ok(Arc::new(factory))
}

/// Puts the weights still in the checkpoint's mapping where `mode` says, before the service is
/// ready (or, `background`, starts their copy); says where, for `/v1/model`.
fn place_weights(mapped: &crate::vlm::mapped::MappedWeights, mode: WeightsInMemory) -> String {
    match mode {
        WeightsInMemory::Auto => {
            let started = std::time::Instant::now();
            let placement = crate::vlm::placement::keep_or_copy(mapped);
            tracing::info!(
                ms = started.elapsed().as_millis() as u64,
                "VLM weights {}",
                placement.describe()
            );
            placement.describe()
        }
        WeightsInMemory::Background => {
            // Two threads at most: most of a copy's time is the kernel clearing new pages,
            // and every copy thread takes the allocator's one arena lock.
            let threads = std::thread::available_parallelism().map_or(1, |n| n.get().min(2));
            match mapped.clone().copy_in_background(threads) {
                Ok(()) => "served from the checkpoint's memory mapping until copied into \
                           memory while serving (--weights-in-memory background)"
                    .to_string(),
                Err(e) => {
                    // Only slower: the model computes from the mapping meanwhile.
                    tracing::warn!(error = %e, "weights stay in the checkpoint's mapping");
                    format!("served from the checkpoint's memory mapping: the copy could not start ({e})")
                }
            }
        }
        // Nothing is mapped then (copied at load); should anything be, copy it now.
        WeightsInMemory::BeforeReady => {
            mapped.copy_into_memory(&std::sync::atomic::AtomicBool::new(false));
            COPIED_AT_LOAD.to_string()
        }
        WeightsInMemory::Never => {
            // Read in now, not by the first request's products (a cold page cache would
            // make it wait for the disk, and the cost model learn that wait as its cost).
            let started = std::time::Instant::now();
            let resident = mapped.make_resident();
            tracing::info!(
                matrices = resident.matrices,
                bytes = resident.bytes,
                ms = started.elapsed().as_millis() as u64,
                "VLM weights served from the checkpoint's mapping, read into the page cache"
            );
            let share = crate::vlm::placement::pages(mapped).map_or(String::new(), |p| {
                format!(": {:.0} % of it on 2 MiB pages", p.huge_share() * 100.0)
            });
            format!(
                "served from the checkpoint's memory mapping (--weights-in-memory never){share}"
            )
        }
    }
}

async fn serve(
    config: ServerConfig,
    factory: Arc<dyn PipelineFactory>,
    pack: ModelPack,
) -> Result<()> {
    let server = RunningServer::start(config, factory, pack.prompt).await?;
    let state = std::sync::Arc::downgrade(&server.state);
    super::allocator::release_when_idle(move || state.upgrade().map(|s| s.engine.activity()));
    shutdown_signal().await;
    server.shutdown();
    server.wait().await
}

/// SIGTERM (what an orchestrator sends) or Ctrl-C.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::error!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await
            }
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

fn init_logging(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt().with_env_filter(filter);
    let _ = if json {
        builder.json().try_init()
    } else {
        builder.try_init()
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pack::MANIFEST_FILE;

    fn args(model_pack: Option<PathBuf>) -> ServeArgs {
        ServeArgs {
            config: ConfigArgs::default(),
            model_pack,
            device: crate::cli::device::DeviceArgs {
                device: crate::cli::device::DeviceChoice::Cpu,
            },
            weights_in_memory: WeightsInMemory::Auto,
        }
    }

    #[test]
    fn a_broken_pack_is_refused_before_anything_is_served() {
        let dir = std::env::temp_dir().join(format!("lkalert-serve-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("vlm")).unwrap();
        std::fs::write(
            dir.join(MANIFEST_FILE),
            "name = \"p\"\nrevision = \"1\"\n[vlm]\ncheckpoint = \"vlm\"\n\
             [guidance]\nlanenet = \"random:1\"\nguided = true\n[alert]\nthreshold = 0.5\n",
        )
        .unwrap();
        let err = format!("{:#}", run(args(Some(dir.clone()))).unwrap_err());
        assert!(err.contains("vlm.checkpoint"), "{err}");

        // A pack whose files are there but are not a model fails when the model loads.
        std::fs::write(dir.join("vlm/config.json"), "{}").unwrap();
        let err = format!("{:#}", run(args(Some(dir.clone()))).unwrap_err());
        assert!(err.contains("loading the VLM of model pack `p`"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_embedded_default_pack_loads_and_says_it_is_untrained() {
        let pack = crate::pack::default_pack().unwrap();
        let factory = build_pipeline(
            &pack,
            &ServerConfig::default(),
            &candle_core::Device::Cpu,
            WeightsInMemory::BeforeReady,
        )
        .unwrap();
        let info = factory.info();
        assert!(info.untrained);
        assert!(info.guided);
        assert_eq!(info.adapter.as_deref(), Some("lora"));
        assert!(info.backbone.starts_with("Qwen2.5-VL"), "{}", info.backbone);
        factory.build(0).unwrap();
    }
}
