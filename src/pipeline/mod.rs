//! The model behind the service: LaneNet guidance, then the VLM, on a whole batch.
//!
//! [`ModelFactory`] loads a model pack once (LaneNet weights, the VLM checkpoint with its LoRA
//! merged) and hands every worker a [`ModelWorker`] that shares those weights. A worker runs
//! a batch in two stages, each over the whole batch:
//!
//! 1. guidance: LaneNet on the frames of the guided items, rendered in the dataset's figure
//!    style (the fine-tuned models were trained on those figures);
//! 2. VLM: one user turn per item — the frame, then (guided) the binary and instance images,
//!    then the CAN text — answered greedily in one batched forward.

pub mod priority;

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use image::{DynamicImage, ImageFormat, RgbImage};

use crate::guidance::{self, Guidance, LaneNet, Style};
use crate::model::{
    parse_answer, GuidanceOutput, GuidanceRunner, GuidanceSummary, ItemError, ItemOutput,
    ModelInfo, Pipeline, PipelineFactory, PreparedItem, StageTimings, Wanted,
};
use crate::pack::{LaneNetWeights, ModelPack, PackSource};
use crate::vlm::config::Family;
use crate::vlm::dtype;
use crate::vlm::pipeline::{Cancelled, PromptTooLong, Request, Vlm};

/// Weights shared by every worker (candle tensors are reference-counted and read-only).
struct Shared {
    vlm: Vlm,
    lanenet: Option<LaneNet>,
    alert_threshold: f32,
    info: ModelInfo,
}

/// Loads a model pack once and builds a pipeline per worker.
pub struct ModelFactory {
    shared: Arc<Shared>,
    threads_per_worker: usize,
}

impl ModelFactory {
    /// Loads the pack's LaneNet (if any) and VLM on `device`. `threads_per_worker` sizes the
    /// compute thread pool each worker runs its batches on.
    pub fn load(pack: &ModelPack, device: &Device, threads_per_worker: usize) -> Result<Self> {
        let manifest = &pack.manifest;
        let named = (manifest.vlm.dtype.as_ref()).and_then(|d| d.for_device(device.is_cuda()));
        let dtype = match named {
            None => DType::F32,
            Some(name) => dtype::parse(name).with_context(|| {
                format!("manifest `vlm.dtype` = {name:?}: expected f32, bf16 or f16")
            })?,
        };
        let files = PackFiles::open(pack)?;
        let lanenet = load_lanenet(pack, &files, device)?;
        let adapter = manifest.vlm.adapter.as_ref().map(|a| files.path(a));
        // bf16 weights are packed for MKL in one column slice per thread of the pool they are
        // loaded in (`vlm::packed`), so the VLM loads in a pool of a worker's size.
        let load_pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads_per_worker.max(1))
            .build()
            .context("starting the model's loading threads")?;
        let vlm = load_pool
            .install(|| {
                Vlm::load(
                    &files.path(&manifest.vlm.checkpoint),
                    adapter.as_deref(),
                    dtype,
                    device,
                )
            })
            .with_context(|| format!("loading the VLM of model pack `{}`", manifest.name))?;
        let plan = vlm.dtype();
        let mut info = pack.model_info(
            &backbone(&vlm),
            dtype::name(plan.computes),
            &device_name(device),
        );
        info.requested_dtype = dtype::name(plan.requested).to_string();
        info.dtype_note = plan.reason.map(str::to_string);
        if matches!(device, candle_core::Device::Cpu) && plan.computes == candle_core::DType::BF16 {
            info.bf16_kernels = crate::vlm::bf16::plan().ok().map(|p| p.describe());
        }
        Ok(Self {
            shared: Arc::new(Shared {
                vlm,
                lanenet,
                alert_threshold: manifest.alert.threshold,
                info,
            }),
            threads_per_worker: threads_per_worker.max(1),
        })
    }
}

impl ModelFactory {
    /// The VLM's weights that are read from the checkpoint's mapping until copied into memory
    /// (`vlm::mapped`): a handle that does not keep the model alive.
    pub fn mapped_weights(&self) -> crate::vlm::mapped::MappedWeights {
        self.shared.vlm.model().mapped_weights().clone()
    }

    /// Says in [`ModelInfo::weights_placement`] where the VLM's weights ended up; called once,
    /// at load, before any pipeline shares the model.
    pub fn set_weights_placement(&mut self, placement: String) {
        match Arc::get_mut(&mut self.shared) {
            Some(shared) => shared.info.weights_placement = Some(placement),
            None => tracing::warn!(
                "the model is already shared: its weights' placement is not reported"
            ),
        }
    }
}

impl PipelineFactory for ModelFactory {
    fn info(&self) -> ModelInfo {
        self.shared.info.clone()
    }

    fn build(&self, worker: usize) -> Result<Box<dyn Pipeline>> {
        // Each worker computes on its own pool, so two workers' batches do not compete for one
        // global pool and `threads_per_worker` means what it says; its threads yield the CPU
        // to request handling (`priority`).
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(self.threads_per_worker)
            .thread_name(move |i| format!("lkalert-w{worker}-{i}"))
            .start_handler(|_| priority::lower_this_thread())
            .build()
            .context("starting a worker's compute threads")?;
        Ok(Box::new(ModelWorker {
            shared: Arc::clone(&self.shared),
            pool,
        }))
    }

    fn guidance_runner(&self, threads: usize) -> Option<Result<Box<dyn GuidanceRunner>>> {
        self.shared.lanenet.as_ref()?;
        // Normal priority, unlike the workers' threads: the tier answers requests the VLM
        // cannot, so its LaneNet must not wait behind the VLM's batch for the CPU.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .thread_name(|i| format!("lkalert-guidance-{i}"))
            .build()
            .context("starting the guidance tier's threads");
        Some(pool.map(|pool| {
            Box::new(LaneNetRunner {
                shared: Arc::clone(&self.shared),
                pool,
            }) as Box<dyn GuidanceRunner>
        }))
    }
}

/// The pack's LaneNet alone, for the guidance tier.
struct LaneNetRunner {
    shared: Arc<Shared>,
    pool: rayon::ThreadPool,
}

impl GuidanceRunner for LaneNetRunner {
    fn summarise(&mut self, frame: &RgbImage) -> Result<GuidanceSummary, ItemError> {
        let lanenet = self
            .shared
            .lanenet
            .as_ref()
            .expect("built only with a LaneNet");
        let frames = std::slice::from_ref(frame);
        let run = self.pool.install(|| lanenet.run_batch(frames));
        run.map(|g| guidance_summary(&g[0]))
            .map_err(|e| ItemError::Model(format!("LaneNet guidance failed: {e:#}")))
    }
}

/// One worker's view of the model.
pub struct ModelWorker {
    shared: Arc<Shared>,
    pool: rayon::ThreadPool,
}

impl Pipeline for ModelWorker {
    fn run_batch(
        &mut self,
        batch: &[PreparedItem],
        wanted: Wanted<'_>,
    ) -> Vec<Result<ItemOutput, ItemError>> {
        let shared = &self.shared;
        self.pool.install(|| run_batch(shared, batch, wanted))
    }
}

/// The guidance of one guided item: what the VLM sees and what the answer reports.
struct ItemGuidance {
    binary: RgbImage,
    instance: RgbImage,
    output: GuidanceOutput,
}

fn run_batch(
    shared: &Shared,
    batch: &[PreparedItem],
    wanted: Wanted<'_>,
) -> Vec<Result<ItemOutput, ItemError>> {
    let started = Instant::now();
    // Fixed here, so an item that guidance skipped is never run without its masks.
    let wanted_at_start: Vec<bool> = (0..batch.len()).map(|i| wanted.contains(i)).collect();
    let guidance = match guidance_stage(shared, batch, &wanted_at_start) {
        Ok(g) => g,
        Err(e) => {
            let error = ItemError::Model(format!("LaneNet guidance failed: {e:#}"));
            return vec![Err(error); batch.len()];
        }
    };
    let guidance_time = started.elapsed();

    let requests: Vec<Request> = batch
        .iter()
        .zip(&guidance)
        .map(|(item, g)| {
            let mut images = vec![DynamicImage::ImageRgb8(item.frame.as_ref().clone())];
            if let Some(g) = g {
                images.push(DynamicImage::ImageRgb8(g.binary.clone()));
                images.push(DynamicImage::ImageRgb8(g.instance.clone()));
            }
            Request {
                images,
                text: item.prompt.clone(),
                max_new_tokens: item.options.max_new_tokens,
            }
        })
        .collect();
    // Asked again here: an item may have stopped being wanted during guidance.
    let generations = shared
        .vlm
        .generate_batch_while(&requests, &|i| wanted_at_start[i] && wanted.contains(i));

    generations
        .into_iter()
        .zip(guidance)
        .map(|(generation, g)| {
            if generation.as_ref().is_err_and(|e| e.is::<Cancelled>()) {
                return Err(ItemError::Cancelled);
            }
            let generation = generation.map_err(|e| match e.downcast_ref::<PromptTooLong>() {
                // The request's fault: blame the part that makes most of the prompt, the frame
                // (its image tokens) or the CAN snapshot (the rendered text).
                Some(too_long) => ItemError::Invalid {
                    field: if 2 * too_long.image_tokens > too_long.tokens {
                        "frame".into()
                    } else {
                        "can".into()
                    },
                    reason: too_long.to_string(),
                },
                None => ItemError::Model(format!("{e:#}")),
            })?;
            let probability = generation.yes_probability as f32;
            let parsed = parse_answer(&generation.text);
            Ok(ItemOutput {
                alert: probability >= shared.alert_threshold,
                probability,
                explanation: parsed.explanation.filter(|_| parsed.yes == Some(true)),
                raw_text: generation.text,
                guidance: g.map(|g| g.output),
                timings: StageTimings {
                    guidance: millis(guidance_time),
                    vision: millis(generation.timings.vision),
                    prefill: millis(generation.timings.prefill),
                    generate: millis(generation.timings.generate),
                },
            })
        })
        .collect()
}

/// LaneNet on the frames of the guided items still wanted (one batched forward), rendered as
/// the dataset's figures. `None` for the others.
fn guidance_stage(
    shared: &Shared,
    batch: &[PreparedItem],
    wanted: &[bool],
) -> Result<Vec<Option<ItemGuidance>>> {
    let guided: Vec<usize> = (0..batch.len())
        .filter(|&i| batch[i].options.guided && wanted[i])
        .collect();
    let mut out: Vec<Option<ItemGuidance>> = batch.iter().map(|_| None).collect();
    if guided.is_empty() {
        return Ok(out);
    }
    let Some(lanenet) = &shared.lanenet else {
        bail!("the model pack has no LaneNet weights, so it cannot run guided");
    };
    let frames: Vec<RgbImage> = guided
        .iter()
        .map(|&i| batch[i].frame.as_ref().clone())
        .collect();
    let results = lanenet.run_batch(&frames)?;
    for (&i, g) in guided.iter().zip(results) {
        let (binary, instance) = vlm_images(&g)?;
        let with_images = batch[i].options.return_guidance;
        let output = GuidanceOutput {
            summary: guidance_summary(&g),
            binary_png: with_images.then(|| png(&binary)).transpose()?,
            instance_png: with_images.then(|| png(&instance)).transpose()?,
        };
        out[i] = Some(ItemGuidance {
            binary,
            instance,
            output,
        });
    }
    Ok(out)
}

/// The two guidance images the VLM reads for a frame: the dataset's figures, as the fine-tuned
/// models saw them.
fn vlm_images(g: &Guidance) -> Result<(RgbImage, RgbImage)> {
    guidance::render(g, Style::OpenLka)
}

/// The pack's LaneNet on `device`, if it has one.
fn load_lanenet(pack: &ModelPack, files: &PackFiles, device: &Device) -> Result<Option<LaneNet>> {
    Ok(match pack.manifest.guidance.lanenet_weights()? {
        None => None,
        Some(LaneNetWeights::Random { seed }) => Some(LaneNet::random(seed, device)?),
        Some(LaneNetWeights::File(file)) => Some(LaneNet::load(&files.path(&file), device)?),
    })
}

/// A pack's LaneNet alone, rendering a frame's guidance images exactly as the serving
/// pipeline feeds them to the VLM: what `lkalert dataset export` writes, so that the inputs a
/// model is fine-tuned on are the inputs it is served.
pub struct GuidanceImages {
    lanenet: LaneNet,
}

impl GuidanceImages {
    /// The pack's LaneNet on `device`; `None` when the pack has none (it runs unguided).
    pub fn load(pack: &ModelPack, device: &Device) -> Result<Option<Self>> {
        let files = PackFiles::open(pack)?;
        Ok(load_lanenet(pack, &files, device)?.map(|lanenet| Self { lanenet }))
    }

    /// The LaneNet itself (to score it, or run it without rendering).
    pub fn into_lanenet(self) -> LaneNet {
        self.lanenet
    }

    /// `(binary, instance)` per frame, in order.
    pub fn render_batch(&self, frames: &[RgbImage]) -> Result<Vec<(RgbImage, RgbImage)>> {
        self.lanenet
            .run_batch(frames)?
            .iter()
            .map(vlm_images)
            .collect()
    }
}

/// The numbers an answer reports of a frame's guidance.
pub fn guidance_summary(g: &Guidance) -> GuidanceSummary {
    let s = &g.summary;
    let pixels = (guidance::INPUT_WIDTH * guidance::INPUT_HEIGHT) as f32;
    GuidanceSummary {
        lane_pixel_fraction: s.lane_pixels as f32 / pixels,
        lane_count: s.lane_count as u32,
        clustered: !s.clustering_skipped,
        coverage_left: s.coverage_left,
        coverage_right: s.coverage_right,
        nearest_left_offset: s.nearest_left_offset,
        nearest_right_offset: s.nearest_right_offset,
        mask_width: guidance::INPUT_WIDTH as u32,
        mask_height: guidance::INPUT_HEIGHT as u32,
    }
}

fn png(img: &RgbImage) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), ImageFormat::Png)
        .context("encoding a guidance image as PNG")?;
    Ok(out)
}

fn millis(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn backbone(vlm: &Vlm) -> String {
    let cfg = &vlm.model().config;
    let family = match cfg.family {
        Family::Qwen2Vl => "Qwen2-VL",
        Family::Qwen25Vl => "Qwen2.5-VL",
    };
    format!(
        "{family} (text hidden {}, {} layers; vision width {}, {} blocks)",
        cfg.text.hidden_size, cfg.text.num_hidden_layers, cfg.vision.width, cfg.vision.depth
    )
}

fn device_name(device: &Device) -> String {
    match device {
        Device::Cpu => "cpu".to_string(),
        Device::Cuda(_) => "cuda".to_string(),
        Device::Metal(_) => "metal".to_string(),
    }
}

/// The pack's files on disk: the pack's own folder, or, for a pack compiled into the binary,
/// a private temporary copy that is removed once the weights are loaded (they are read or
/// memory-mapped at load; a mapping outlives the file's name).
struct PackFiles {
    root: PathBuf,
    temporary: bool,
}

impl PackFiles {
    fn open(pack: &ModelPack) -> Result<Self> {
        match &pack.source {
            PackSource::Dir(dir) => Ok(Self {
                root: dir.clone(),
                temporary: false,
            }),
            PackSource::Embedded(files) => {
                let nanos = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map_or(0, |d| d.subsec_nanos());
                let root = std::env::temp_dir()
                    .join(format!("lkalert-pack-{}-{nanos}", std::process::id()));
                for (relative, bytes) in files.iter() {
                    let path = root.join(relative);
                    if let Some(parent) = path.parent() {
                        std::fs::create_dir_all(parent)
                            .with_context(|| format!("creating {}", parent.display()))?;
                    }
                    std::fs::write(&path, bytes)
                        .with_context(|| format!("writing {}", path.display()))?;
                }
                Ok(Self {
                    root,
                    temporary: true,
                })
            }
        }
    }

    fn path(&self, relative: &str) -> PathBuf {
        self.root.join(Path::new(relative))
    }
}

impl Drop for PackFiles {
    fn drop(&mut self) {
        if self.temporary {
            let _ = std::fs::remove_dir_all(&self.root);
        }
    }
}
