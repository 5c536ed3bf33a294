//! Checkpoint tensors: memory-mapped safetensors (one file or sharded through
//! `model.safetensors.index.json`), both tensor-name conventions, shape checks that name the
//! tensor, and LoRA deltas merged in as the decoder weights are read.

use std::collections::{BTreeSet, HashSet};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Shape, Tensor};

use super::lora::LoraAdapter;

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

/// Reads the checkpoint's tensors in the model's dtype, on the model's device.
pub struct Weights {
    files: MmapedSafetensors,
    names: HashSet<String>,
    pub layout: NameLayout,
    dtype: DType,
    device: Device,
    lora: Option<LoraAdapter>,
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
        // SAFETY: the files are mapped read-only; like every safetensors loader we rely on them not
        // being truncated while the model loads.
        let files = unsafe { MmapedSafetensors::multi(&paths) }
            .with_context(|| format!("memory-mapping safetensors in {}", dir.display()))?;
        let names: HashSet<String> = files.tensors().into_iter().map(|(n, _)| n).collect();
        let layout =
            NameLayout::detect(&names).with_context(|| format!("weights in {}", dir.display()))?;
        Ok(Self {
            files,
            names,
            layout,
            dtype,
            device: device.clone(),
            lora,
        })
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

    /// A vision-tower tensor, e.g. `blocks.0.attn.qkv.weight`.
    pub fn visual(&self, rel: &str, shape: impl Into<Shape>) -> Result<Tensor> {
        let name = format!("{}{rel}", self.layout.visual);
        self.load(&name, shape.into(), None)
    }

    /// The untied `lm_head.weight`, or `None` when the checkpoint has none.
    pub fn lm_head(&self, shape: impl Into<Shape>) -> Result<Option<Tensor>> {
        match self.layout.lm_head.clone() {
            Some(name) => Ok(Some(self.load(&name, shape.into(), None)?)),
            None => Ok(None),
        }
    }

    fn load(&self, name: &str, shape: Shape, delta: Option<Tensor>) -> Result<Tensor> {
        if !self.names.contains(name) {
            bail!("tensor `{name}` is missing from the checkpoint");
        }
        let view = self
            .files
            .get(name)
            .with_context(|| format!("reading tensor `{name}`"))?;
        if view.shape() != shape.dims() {
            bail!(
                "tensor `{name}` has shape {:?}, expected {:?}",
                view.shape(),
                shape.dims()
            );
        }
        let raw = self
            .files
            .load(name, &Device::Cpu)
            .with_context(|| format!("loading tensor `{name}`"))?;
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
