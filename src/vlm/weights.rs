//! Checkpoint tensors: memory-mapped safetensors (one file or sharded through
//! `model.safetensors.index.json`), both tensor-name conventions, shape checks that name the
//! tensor, and LoRA deltas merged in as the decoder weights are read.
//!
//! Each float tensor is read once with `pread`, straight into the model's own buffer: the
//! kernel copies from the page cache, where reading through the mapping costs a page fault per
//! few KiB, and no mapped page becomes resident (a mapped page stays so until the whole
//! checkpoint is unmapped, and loading a model would peak at twice its size: a 3B bf16
//! checkpoint 15 GB instead of 7.5). Other dtypes are copied out of the mapping, whose pages
//! are then released (`MADV_DONTNEED`). The mapping serves the headers, and the bf16 matrices
//! that our kernels multiply in place ([`Weights::text_matrix`], [`super::mapped`]).

use std::collections::{BTreeSet, HashMap, HashSet};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use candle_core::safetensors::Load;
use candle_core::{DType, Device, Shape, Tensor};
use memmap2::Mmap;
use safetensors::tensor::{SafeTensors, TensorInfo, TensorView};

use super::lora::LoraAdapter;
use super::mapped::{release_pages, MappedBf16, MappedWeights, Matrix};
use super::products;

/// Where the decoder and the vision tower live in the checkpoint's tensor names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NameLayout {
    /// `model.language_model.` (new transformers), `model.` (hub) or `language_model.model.` (MLX).
    pub text: String,
    /// `model.visual.` (new transformers) or `visual.` (hub).
    pub visual: String,
    /// The untied output head, if the checkpoint has one.
    pub lm_head: Option<String>,
}

impl NameLayout {
    /// Picks the convention the tensor names follow.
    pub fn detect(names: &HashSet<String>) -> Result<Self> {
        let has_prefix = |p: &str| names.iter().any(|n| n.starts_with(p));
        let text = ["model.language_model.", "language_model.model.", "model."]
            .into_iter()
            .find(|p| names.contains(&format!("{p}embed_tokens.weight")))
            .context("no `embed_tokens.weight` tensor under any known prefix (model., model.language_model.)")?;
        let visual = ["model.visual.", "visual."]
            .into_iter()
            .find(|p| has_prefix(p))
            .context("no vision tower tensors (visual.* or model.visual.*) in the checkpoint")?;
        let lm_head = ["lm_head.weight", "language_model.lm_head.weight"]
            .into_iter()
            .find(|n| names.contains(*n))
            .map(str::to_string);
        Ok(Self {
            text: text.to_string(),
            visual: visual.to_string(),
            lm_head,
        })
    }
}

/// The mapped safetensors files and where each tensor lies in them.
struct MappedFiles {
    maps: Vec<Arc<Mmap>>,
    /// The same files, for `pread`.
    handles: Vec<File>,
    /// Tensor name → (file, its entry in the header, where the file's data starts).
    index: HashMap<String, (usize, TensorInfo, usize)>,
}

impl MappedFiles {
    /// Maps every file and reads its header.
    fn open(paths: &[PathBuf]) -> Result<Self> {
        let mut maps = Vec::with_capacity(paths.len());
        let mut handles = Vec::with_capacity(paths.len());
        let mut index = HashMap::new();
        for (i, path) in paths.iter().enumerate() {
            let file = File::open(path).with_context(|| format!("opening {}", path.display()))?;
            // SAFETY: the file is mapped read-only; like every safetensors loader we rely on it
            // not being truncated while the model loads.
            let map = unsafe { Mmap::map(&file) }
                .with_context(|| format!("memory-mapping {}", path.display()))?;
            // Where the file is read through the mapping, into large folios mapped with 2 MiB
            // pages (`mapping_pages`: products there run as fast as on a copy). Best effort.
            #[cfg(target_os = "linux")]
            let _ = map.advise(memmap2::Advice::HugePage);
            let (header_len, metadata) = SafeTensors::read_metadata(&map)
                .with_context(|| format!("{} is not a safetensors file", path.display()))?;
            let data_start = 8 + header_len;
            for (name, info) in metadata.tensors() {
                let (start, end) = info.data_offsets;
                if data_start + end > map.len() || start > end {
                    bail!("tensor `{name}` lies outside {}", path.display());
                }
                if index
                    .insert(name.clone(), (i, info.clone(), data_start))
                    .is_some()
                {
                    bail!("tensor `{name}` is in more than one safetensors file");
                }
            }
            maps.push(Arc::new(map));
            handles.push(file);
        }
        Ok(Self {
            maps,
            handles,
            index,
        })
    }

    fn names(&self) -> HashSet<String> {
        self.index.keys().cloned().collect()
    }

    fn shape(&self, name: &str) -> Option<&[usize]> {
        self.index
            .get(name)
            .map(|(_, info, _)| info.shape.as_slice())
    }

    /// Tensor `name` where it lies in the mapping, when it is stored in bf16 and can be read
    /// there ([`MappedBf16::new`]).
    fn in_place_bf16(&self, name: &str) -> Option<MappedBf16> {
        let (file, info, data_start) = self.index.get(name)?;
        if info.dtype != safetensors::Dtype::BF16 {
            return None;
        }
        let (start, end) = info.data_offsets;
        MappedBf16::new(
            self.maps[*file].clone(),
            data_start + start,
            data_start + end,
            &info.shape,
        )
    }

    /// A copy of tensor `name` on the CPU, in its stored dtype: read from the file (floats),
    /// or copied from the mapping, whose pages that hold only this tensor are released after.
    fn take(&self, name: &str) -> Result<Tensor> {
        let (file, info, data_start) = self
            .index
            .get(name)
            .with_context(|| format!("tensor `{name}` is missing from the checkpoint"))?;
        let map = &self.maps[*file];
        let (start, end) = (
            data_start + info.data_offsets.0,
            data_start + info.data_offsets.1,
        );
        if let Some(tensor) = read_floats(&self.handles[*file], info, start, end)
            .with_context(|| format!("reading tensor `{name}`"))?
        {
            return Ok(tensor);
        }
        let view = TensorView::new(info.dtype, info.shape.clone(), &map[start..end])
            .with_context(|| format!("reading tensor `{name}`"))?;
        let tensor = view
            .load(&Device::Cpu)
            .with_context(|| format!("loading tensor `{name}`"))?;
        release_pages(map, start, end);
        Ok(tensor)
    }
}

/// A float tensor's bytes `start..end` of `file` read into a buffer of its dtype; `None` for
/// other dtypes (and on a big-endian host: safetensors stores little-endian values).
fn read_floats(file: &File, info: &TensorInfo, start: usize, end: usize) -> Result<Option<Tensor>> {
    fn read_as<T: candle_core::WithDType + Default>(
        file: &File,
        shape: &[usize],
        start: usize,
        end: usize,
    ) -> Result<Tensor> {
        use std::os::unix::fs::FileExt;
        let n: usize = shape.iter().product();
        if n * std::mem::size_of::<T>() != end - start {
            bail!("its {} bytes do not hold a {shape:?} tensor", end - start);
        }
        let mut values = vec![T::default(); n];
        // SAFETY: `T` is a plain float type (every bit pattern is a value) and the slice covers
        // exactly the vector's initialised elements.
        let bytes = unsafe {
            std::slice::from_raw_parts_mut(values.as_mut_ptr().cast::<u8>(), end - start)
        };
        file.read_exact_at(bytes, start as u64)?;
        Ok(Tensor::from_vec(values, shape, &Device::Cpu)?)
    }
    if cfg!(target_endian = "big") {
        return Ok(None);
    }
    let shape = info.shape.as_slice();
    Ok(Some(match info.dtype {
        safetensors::Dtype::BF16 => read_as::<half::bf16>(file, shape, start, end)?,
        safetensors::Dtype::F16 => read_as::<half::f16>(file, shape, start, end)?,
        safetensors::Dtype::F32 => read_as::<f32>(file, shape, start, end)?,
        _ => return Ok(None),
    }))
}

/// Reads the checkpoint's tensors in the model's dtype, on the model's device.
pub struct Weights {
    files: MappedFiles,
    names: HashSet<String>,
    pub layout: NameLayout,
    dtype: DType,
    device: Device,
    lora: Option<LoraAdapter>,
    /// Whether bf16 matrices stay in the mapping ([`Weights::text_matrix`]).
    in_place: bool,
    /// Those handed out so far.
    mapped: std::sync::Mutex<MappedWeights>,
}

thread_local! {
    static COPY_EVERY_WEIGHT: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Whether this process may use weights in place at all (see [`copy_weights_at_load`]).
static IN_PLACE_ALLOWED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Makes every model loaded from now on copy its weights at load (`pread` into its buffers,
/// the fastest copy measured) instead of using them in place: for a service that copies
/// before it is ready anyway.
pub fn copy_weights_at_load(yes: bool) {
    IN_PLACE_ALLOWED.store(!yes, std::sync::atomic::Ordering::Relaxed);
}

/// Runs `f` with every weight opened on this thread copied out of the checkpoint, none used in
/// place, so the tests can compare the two.
#[doc(hidden)]
pub fn with_every_weight_copied<R>(f: impl FnOnce() -> R) -> R {
    products::with_flag_set(&COPY_EVERY_WEIGHT, f)
}

impl Weights {
    /// Memory-maps the safetensors file(s) of checkpoint `dir`.
    pub fn open(
        dir: &Path,
        dtype: DType,
        device: &Device,
        lora: Option<LoraAdapter>,
    ) -> Result<Self> {
        let paths = safetensors_files(dir)?;
        let files = MappedFiles::open(&paths)
            .with_context(|| format!("safetensors in {}", dir.display()))?;
        let names = files.names();
        let layout =
            NameLayout::detect(&names).with_context(|| format!("weights in {}", dir.display()))?;
        // In place only where the products of a bf16 weight are ours: candle (and so a model
        // loaded under `with_candle_products`) multiplies tensors, not mapped slices.
        let in_place = dtype == DType::BF16
            && matches!(device, Device::Cpu)
            && products::takes_bf16_products()
            && !COPY_EVERY_WEIGHT.get()
            && IN_PLACE_ALLOWED.load(std::sync::atomic::Ordering::Relaxed);
        Ok(Self {
            files,
            names,
            layout,
            dtype,
            device: device.clone(),
            lora,
            in_place,
            mapped: Default::default(),
        })
    }

    /// The matrices handed out in the checkpoint's mapping (see [`super::mapped`]).
    pub fn into_mapped(self) -> MappedWeights {
        let mut mapped = self.mapped.into_inner().unwrap_or_else(|e| e.into_inner());
        if !mapped.is_empty() {
            for (map, file) in self.files.maps.iter().zip(self.files.handles) {
                mapped.push_file(map, file);
            }
        }
        mapped
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// A decoder tensor, e.g. `layers.0.self_attn.q_proj.weight`, with any LoRA delta merged in.
    pub fn text(&self, rel: &str, shape: impl Into<Shape>) -> Result<Tensor> {
        let name = format!("{}{rel}", self.layout.text);
        let delta = match &self.lora {
            Some(lora) => lora.delta(rel)?,
            None => None,
        };
        self.load(&name, shape.into(), delta)
    }

    /// A decoder matrix, e.g. `layers.0.mlp.up_proj.weight`: in the mapping where it is stored
    /// in bf16, computed in bf16 by our kernels and has no LoRA delta; else as [`Self::text`].
    pub fn text_matrix(&self, rel: &str, shape: impl Into<Shape>) -> Result<Matrix> {
        let name = format!("{}{rel}", self.layout.text);
        let delta = match &self.lora {
            Some(lora) => lora.delta(rel)?,
            None => None,
        };
        self.matrix(&name, shape.into(), delta)
    }

    /// A vision-tower matrix, in place where it can be ([`Self::text_matrix`]).
    pub fn visual_matrix(&self, rel: &str, shape: impl Into<Shape>) -> Result<Matrix> {
        let name = format!("{}{rel}", self.layout.visual);
        self.matrix(&name, shape.into(), None)
    }

    /// The untied `lm_head.weight` as a matrix ([`Self::text_matrix`]), or `None` when the
    /// checkpoint has none.
    pub fn lm_head_matrix(&self, shape: impl Into<Shape>) -> Result<Option<Matrix>> {
        match self.layout.lm_head.clone() {
            Some(name) => Ok(Some(self.matrix(&name, shape.into(), None)?)),
            None => Ok(None),
        }
    }

    fn matrix(&self, name: &str, shape: Shape, delta: Option<Tensor>) -> Result<Matrix> {
        if self.in_place && delta.is_none() {
            self.check_shape(name, &shape)?;
            if let Some(mapped) = self.files.in_place_bf16(name) {
                let mapped = Arc::new(mapped);
                self.mapped
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .push(&mapped);
                return Ok(Matrix::Mapped(mapped));
            }
        }
        Ok(Matrix::Loaded(self.load(name, shape, delta)?))
    }

    /// A vision-tower tensor, e.g. `blocks.0.attn.qkv.weight`.
    pub fn visual(&self, rel: &str, shape: impl Into<Shape>) -> Result<Tensor> {
        let name = format!("{}{rel}", self.layout.visual);
        self.load(&name, shape.into(), None)
    }

    fn check_shape(&self, name: &str, shape: &Shape) -> Result<()> {
        if !self.names.contains(name) {
            bail!("tensor `{name}` is missing from the checkpoint");
        }
        let stored = self.files.shape(name).unwrap_or_default();
        if stored != shape.dims() {
            bail!(
                "tensor `{name}` has shape {stored:?}, expected {:?}",
                shape.dims()
            );
        }
        Ok(())
    }

    fn load(&self, name: &str, shape: Shape, delta: Option<Tensor>) -> Result<Tensor> {
        self.check_shape(name, &shape)?;
        let raw = self.files.take(name)?;
        let merged = match delta {
            Some(delta) => {
                if delta.dims() != shape.dims() {
                    bail!(
                        "LoRA delta for `{name}` has shape {:?}, the weight has {:?}",
                        delta.dims(),
                        shape.dims()
                    );
                }
                (raw.to_dtype(DType::F32)? + delta)?
            }
            None => raw,
        };
        Ok(merged.to_dtype(self.dtype)?.to_device(&self.device)?)
    }

    /// Checks that every LoRA module found a decoder weight to merge into.
    pub fn check_lora_used(&self) -> Result<()> {
        if let Some(lora) = &self.lora {
            let missing: BTreeSet<&str> = lora
                .modules()
                .filter(|m| {
                    !self
                        .names
                        .contains(&format!("{}{m}.weight", self.layout.text))
                })
                .collect();
            if !missing.is_empty() {
                bail!("LoRA adapter targets modules the decoder does not have: {missing:?}");
            }
        }
        Ok(())
    }
}

/// The safetensors files of a checkpoint: the shards named in the index, or `model.safetensors`.
pub fn safetensors_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let index = dir.join("model.safetensors.index.json");
    if index.exists() {
        let text = std::fs::read_to_string(&index)
            .with_context(|| format!("reading {}", index.display()))?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not valid JSON", index.display()))?;
        let map = value
            .get("weight_map")
            .and_then(|m| m.as_object())
            .with_context(|| format!("{} has no `weight_map` object", index.display()))?;
        let mut shards = BTreeSet::new();
        for file in map.values() {
            let file = file.as_str().with_context(|| {
                format!("{}: weight_map values must be file names", index.display())
            })?;
            shards.insert(file.to_string());
        }
        let paths: Vec<PathBuf> = shards.into_iter().map(|f| dir.join(f)).collect();
        if let Some(missing) = paths.iter().find(|p| !p.exists()) {
            bail!(
                "shard {} named in {} does not exist",
                missing.display(),
                index.display()
            );
        }
        return Ok(paths);
    }
    let single = dir.join("model.safetensors");
    if single.exists() {
        return Ok(vec![single]);
    }
    bail!(
        "no model.safetensors or model.safetensors.index.json in {}",
        dir.display()
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(list: &[&str]) -> HashSet<String> {
        list.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn every_stored_dtype_reads_back_its_values() {
        use half::{bf16, f16};
        let dir = std::env::temp_dir().join(format!("lkalert-weights-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("model.safetensors");
        let values: Vec<f32> = (0..7).map(|i| i as f32 * 0.5 - 1.0).collect();
        let halves =
            |to: fn(f32) -> [u8; 2]| -> Vec<u8> { values.iter().flat_map(|&v| to(v)).collect() };
        let tensors = [
            // An odd element count first, so the tensors after it start at unaligned offsets.
            (
                "a.bf16",
                safetensors::Dtype::BF16,
                halves(|v| bf16::from_f32(v).to_le_bytes()),
            ),
            (
                "b.f16",
                safetensors::Dtype::F16,
                halves(|v| f16::from_f32(v).to_le_bytes()),
            ),
            (
                "c.f32",
                safetensors::Dtype::F32,
                values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ),
            (
                "d.i64",
                safetensors::Dtype::I64,
                (0..7i64).flat_map(|v| v.to_le_bytes()).collect(),
            ),
        ];
        let views: Vec<(&str, TensorView)> = tensors
            .iter()
            .map(|(name, dtype, bytes)| (*name, TensorView::new(*dtype, vec![7], bytes).unwrap()))
            .collect();
        safetensors::serialize_to_file(views, None, &path).unwrap();
        let files = MappedFiles::open(&[path]).unwrap();
        for name in ["a.bf16", "b.f16", "c.f32"] {
            let got: Vec<f32> = files
                .take(name)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap()
                .to_vec1()
                .unwrap();
            assert_eq!(got, values, "{name}");
        }
        let ints: Vec<i64> = files.take("d.i64").unwrap().to_vec1().unwrap();
        assert_eq!(ints, (0..7).collect::<Vec<_>>());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn detects_both_prefix_conventions() {
        let hub = NameLayout::detect(&names(&[
            "model.embed_tokens.weight",
            "visual.patch_embed.proj.weight",
        ]))
        .unwrap();
        assert_eq!(
            (hub.text.as_str(), hub.visual.as_str(), hub.lm_head),
            ("model.", "visual.", None)
        );
        let new = NameLayout::detect(&names(&[
            "model.language_model.embed_tokens.weight",
            "model.visual.patch_embed.proj.weight",
            "lm_head.weight",
        ]))
        .unwrap();
        assert_eq!(new.text, "model.language_model.");
        assert_eq!(new.visual, "model.visual.");
        assert_eq!(new.lm_head.as_deref(), Some("lm_head.weight"));
        assert!(NameLayout::detect(&names(&["visual.x"])).is_err());
    }
}
