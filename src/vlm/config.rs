//! The model configuration, read from the checkpoint's own `config.json`.
//!
//! Two layouts exist in the wild: the hub's flat one (text fields at the top level, a nested
//! `vision_config`) and the one newer transformers writes (a nested `text_config` as well, and
//! `rope_parameters` instead of `rope_scaling`). Text fields are looked up in `text_config` first,
//! because transformers lets the nested value shadow the top-level one.

use std::path::Path;

use anyhow::{bail, Context, Result};
use serde_json::Value;

/// Which vision tower the checkpoint has.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// Qwen2-VL: LayerNorm, QuickGELU MLP, full attention everywhere.
    Qwen2Vl,
    /// Qwen2.5-VL: RMSNorm, SwiGLU MLP, window attention except in `fullatt_block_indexes`.
    Qwen25Vl,
}

#[derive(Debug, Clone, PartialEq)]
pub struct TextConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub rms_norm_eps: f64,
    pub rope_theta: f64,
    pub max_position_embeddings: usize,
    /// Columns of the half head dimension given to the t, h and w position axes.
    pub mrope_section: Vec<usize>,
    pub tie_word_embeddings: bool,
}

impl TextConfig {
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct VisionConfig {
    pub depth: usize,
    /// Width of the ViT blocks (`hidden_size` in Qwen2.5-VL, `embed_dim` in Qwen2-VL).
    pub width: usize,
    pub intermediate_size: usize,
    pub num_heads: usize,
    /// Width of the merger output, equal to the text hidden size.
    pub out_hidden_size: usize,
    pub patch_size: usize,
    pub temporal_patch_size: usize,
    pub spatial_merge_size: usize,
    pub in_channels: usize,
    /// Window side in pixels (Qwen2.5-VL only).
    pub window_size: usize,
    /// Blocks that attend over the whole image instead of windows (Qwen2.5-VL only).
    pub fullatt_block_indexes: Vec<usize>,
}

impl VisionConfig {
    pub fn head_dim(&self) -> usize {
        self.width / self.num_heads
    }

    /// Merged tokens per window side.
    pub fn merged_window_side(&self) -> usize {
        self.window_size / self.spatial_merge_size / self.patch_size
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct VlmConfig {
    pub family: Family,
    pub text: TextConfig,
    pub vision: VisionConfig,
    pub image_token_id: u32,
    pub vision_start_token_id: u32,
    pub vision_end_token_id: u32,
}

impl VlmConfig {
    /// Reads `dir/config.json`.
    pub fn from_dir(dir: &Path) -> Result<Self> {
        let path = dir.join("config.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading model config {}", path.display()))?;
        Self::from_json_str(&text)
            .with_context(|| format!("parsing model config {}", path.display()))
    }

    pub fn from_json_str(text: &str) -> Result<Self> {
        let root: Value = serde_json::from_str(text).context("config.json is not valid JSON")?;
        Self::from_value(&root)
    }

    pub fn from_value(root: &Value) -> Result<Self> {
        let model_type = root
            .get("model_type")
            .and_then(Value::as_str)
            .context("field `model_type` is missing")?;
        let family = match model_type {
            "qwen2_vl" => Family::Qwen2Vl,
            "qwen2_5_vl" => Family::Qwen25Vl,
            other => bail!("unsupported model_type `{other}` (supported: qwen2_vl, qwen2_5_vl)"),
        };
        let text = parse_text(root)?;
        let vision_value = root
            .get("vision_config")
            .context("field `vision_config` is missing")?;
        let vision = parse_vision(family, vision_value).context("in `vision_config`")?;
        let cfg = Self {
            family,
            text,
            vision,
            image_token_id: top_or_text_u32(root, "image_token_id", 151655)?,
            vision_start_token_id: top_or_text_u32(root, "vision_start_token_id", 151652)?,
            vision_end_token_id: top_or_text_u32(root, "vision_end_token_id", 151653)?,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    fn validate(&self) -> Result<()> {
        let t = &self.text;
        let v = &self.vision;
        let nonzero = [
            ("hidden_size", t.hidden_size),
            ("num_attention_heads", t.num_attention_heads),
            ("num_key_value_heads", t.num_key_value_heads),
            ("vocab_size", t.vocab_size),
            ("vision_config.num_heads", v.num_heads),
            ("vision_config.patch_size", v.patch_size),
            ("vision_config.spatial_merge_size", v.spatial_merge_size),
            ("vision_config.temporal_patch_size", v.temporal_patch_size),
        ];
        for (name, value) in nonzero {
            if value == 0 {
                bail!("field `{name}` must be positive");
            }
        }
        if !t.hidden_size.is_multiple_of(t.num_attention_heads) {
            bail!(
                "hidden_size {} is not a multiple of num_attention_heads {}",
                t.hidden_size,
                t.num_attention_heads
            );
        }
        if !t.num_attention_heads.is_multiple_of(t.num_key_value_heads) {
            bail!(
                "num_attention_heads {} is not a multiple of num_key_value_heads {}",
                t.num_attention_heads,
                t.num_key_value_heads
            );
        }
        if t.mrope_section.iter().sum::<usize>() * 2 != t.head_dim() || t.mrope_section.len() != 3 {
            bail!(
                "mrope_section {:?} must have 3 entries summing to head_dim/2 = {}",
                t.mrope_section,
                t.head_dim() / 2
            );
        }
        if !v.width.is_multiple_of(v.num_heads) || !v.head_dim().is_multiple_of(4) {
            bail!(
                "vision width {} / num_heads {} must give a head_dim divisible by 4",
                v.width,
                v.num_heads
            );
        }
        if v.out_hidden_size != t.hidden_size {
            bail!(
                "vision merger output {} differs from the text hidden size {}",
                v.out_hidden_size,
                t.hidden_size
            );
        }
        if self.family == Family::Qwen25Vl && v.merged_window_side() == 0 {
            bail!(
                "vision_config.window_size {} is smaller than one merged patch",
                v.window_size
            );
        }
        if let Some(bad) = v.fullatt_block_indexes.iter().find(|&&i| i >= v.depth) {
            bail!(
                "fullatt_block_indexes entry {bad} is out of range for depth {}",
                v.depth
            );
        }
        Ok(())
    }
}

/// Looks a text field up in `text_config`, then at the top level.
fn text_field<'a>(root: &'a Value, key: &str) -> Option<&'a Value> {
    root.get("text_config")
        .and_then(|t| t.get(key))
        .filter(|v| !v.is_null())
        .or_else(|| root.get(key).filter(|v| !v.is_null()))
}

fn as_usize(value: &Value, key: &str) -> Result<usize> {
    value
        .as_u64()
        .map(|v| v as usize)
        .with_context(|| format!("field `{key}` must be a non-negative integer, got {value}"))
}

fn as_f64(value: &Value, key: &str) -> Result<f64> {
    value
        .as_f64()
        .with_context(|| format!("field `{key}` must be a number, got {value}"))
}

fn text_usize(root: &Value, key: &str) -> Result<usize> {
    let value = text_field(root, key).with_context(|| format!("field `{key}` is missing"))?;
    as_usize(value, key)
}

fn top_or_text_u32(root: &Value, key: &str, default: u32) -> Result<u32> {
    match root
        .get(key)
        .filter(|v| !v.is_null())
        .or_else(|| text_field(root, key))
    {
        Some(v) => Ok(as_usize(v, key)? as u32),
        None => Ok(default),
    }
}

fn parse_text(root: &Value) -> Result<TextConfig> {
    let num_attention_heads = text_usize(root, "num_attention_heads")?;
    let num_key_value_heads = match text_field(root, "num_key_value_heads") {
        Some(v) => as_usize(v, "num_key_value_heads")?,
        None => num_attention_heads,
    };
    // `rope_scaling` (hub, transformers 4) or `rope_parameters` (transformers 5).
    let rope = text_field(root, "rope_parameters").or_else(|| text_field(root, "rope_scaling"));
    let mrope_section = rope.and_then(|r| r.get("mrope_section")).context(
        "field `rope_scaling.mrope_section` (or `rope_parameters.mrope_section`) is missing",
    )?;
    let mrope_section = mrope_section
        .as_array()
        .context("`mrope_section` must be a list")?
        .iter()
        .map(|v| as_usize(v, "mrope_section"))
        .collect::<Result<Vec<_>>>()?;
    let rope_theta = match rope
        .and_then(|r| r.get("rope_theta"))
        .or_else(|| text_field(root, "rope_theta"))
    {
        Some(v) => as_f64(v, "rope_theta")?,
        None => 1e6,
    };
    let rms_norm_eps = match text_field(root, "rms_norm_eps") {
        Some(v) => as_f64(v, "rms_norm_eps")?,
        None => 1e-5, // transformers' class default
    };
    let tie_word_embeddings = match text_field(root, "tie_word_embeddings") {
        Some(v) => v
            .as_bool()
            .context("field `tie_word_embeddings` must be a boolean")?,
        None => false,
    };
    Ok(TextConfig {
        vocab_size: text_usize(root, "vocab_size")?,
        hidden_size: text_usize(root, "hidden_size")?,
        intermediate_size: text_usize(root, "intermediate_size")?,
        num_hidden_layers: text_usize(root, "num_hidden_layers")?,
        num_attention_heads,
        num_key_value_heads,
        rms_norm_eps,
        rope_theta,
        max_position_embeddings: text_usize(root, "max_position_embeddings")?,
        mrope_section,
        tie_word_embeddings,
    })
}

fn vision_usize(v: &Value, key: &str, default: Option<usize>) -> Result<usize> {
    match v.get(key).filter(|x| !x.is_null()) {
        Some(x) => as_usize(x, key),
        None => default.with_context(|| format!("field `{key}` is missing")),
    }
}

fn parse_vision(family: Family, v: &Value) -> Result<VisionConfig> {
    let in_channels = match v.get("in_channels").or_else(|| v.get("in_chans")) {
        Some(x) => as_usize(x, "in_channels")?,
        None => 3,
    };
    let common = |width, intermediate_size, out_hidden_size| -> Result<VisionConfig> {
        Ok(VisionConfig {
            depth: vision_usize(v, "depth", None)?,
            width,
            intermediate_size,
            num_heads: vision_usize(v, "num_heads", None)?,
            out_hidden_size,
            patch_size: vision_usize(v, "patch_size", Some(14))?,
            temporal_patch_size: vision_usize(v, "temporal_patch_size", Some(2))?,
            spatial_merge_size: vision_usize(v, "spatial_merge_size", Some(2))?,
            in_channels,
            window_size: 0,
            fullatt_block_indexes: Vec::new(),
        })
    };
    match family {
        Family::Qwen2Vl => {
            // Here `hidden_size` is the merger output and `embed_dim` the ViT width.
            let width = vision_usize(v, "embed_dim", None)?;
            let ratio = match v.get("mlp_ratio") {
                Some(x) => as_f64(x, "mlp_ratio")?,
                None => 4.0,
            };
            let out = vision_usize(v, "hidden_size", None)?;
            common(width, (width as f64 * ratio) as usize, out)
        }
        Family::Qwen25Vl => {
            let width = vision_usize(v, "hidden_size", None)?;
            let mut cfg = common(
                width,
                vision_usize(v, "intermediate_size", None)?,
                vision_usize(v, "out_hidden_size", None)?,
            )?;
            cfg.window_size = vision_usize(v, "window_size", Some(112))?;
            cfg.fullatt_block_indexes = match v.get("fullatt_block_indexes") {
                Some(list) => list
                    .as_array()
                    .context("field `fullatt_block_indexes` must be a list")?
                    .iter()
                    .map(|x| as_usize(x, "fullatt_block_indexes"))
                    .collect::<Result<_>>()?,
                None => vec![7, 15, 23, 31],
            };
            Ok(cfg)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat_qwen25() -> Value {
        serde_json::json!({
            "model_type": "qwen2_5_vl",
            "vocab_size": 320, "hidden_size": 64, "intermediate_size": 96, "num_hidden_layers": 2,
            "num_attention_heads": 4, "num_key_value_heads": 2, "rms_norm_eps": 1e-6,
            "rope_theta": 1e6, "max_position_embeddings": 4096, "tie_word_embeddings": true,
            "rope_scaling": {"type": "mrope", "mrope_section": [2, 3, 3]},
            "image_token_id": 312, "vision_start_token_id": 310, "vision_end_token_id": 311,
            "vision_config": {"depth": 4, "hidden_size": 32, "intermediate_size": 48, "num_heads": 4,
                "out_hidden_size": 64, "window_size": 56, "fullatt_block_indexes": [1, 3]}
        })
    }

    #[test]
    fn flat_and_nested_layouts_agree() {
        let flat = VlmConfig::from_value(&flat_qwen25()).unwrap();
        let mut nested = flat_qwen25();
        let obj = nested.as_object_mut().unwrap();
        let mut text = serde_json::Map::new();
        for key in [
            "vocab_size",
            "hidden_size",
            "intermediate_size",
            "num_hidden_layers",
            "tie_word_embeddings",
        ] {
            text.insert(key.into(), obj.remove(key).unwrap());
        }
        obj.remove("rope_scaling");
        obj.remove("rope_theta");
        text.insert(
            "rope_parameters".into(),
            serde_json::json!({"rope_type": "default", "mrope_section": [2, 3, 3], "rope_theta": 1e6}),
        );
        obj.insert("text_config".into(), Value::Object(text));
        assert_eq!(VlmConfig::from_value(&nested).unwrap(), flat);
        assert_eq!(flat.family, Family::Qwen25Vl);
        assert_eq!(flat.vision.merged_window_side(), 2);
        assert_eq!(flat.text.head_dim(), 16);
        assert!(flat.text.tie_word_embeddings);
    }

    #[test]
    fn nested_text_config_shadows_top_level() {
        let mut cfg = flat_qwen25();
        cfg["text_config"] = serde_json::json!({"tie_word_embeddings": false});
        assert!(
            !VlmConfig::from_value(&cfg)
                .unwrap()
                .text
                .tie_word_embeddings
        );
    }

    #[test]
    fn qwen2_vl_vision_names() {
        let mut cfg = flat_qwen25();
        cfg["model_type"] = "qwen2_vl".into();
        cfg["vision_config"] = serde_json::json!({"depth": 2, "embed_dim": 32, "hidden_size": 64,
            "mlp_ratio": 4, "num_heads": 4, "in_chans": 3});
        let cfg = VlmConfig::from_value(&cfg).unwrap();
        assert_eq!(cfg.family, Family::Qwen2Vl);
        assert_eq!(cfg.vision.width, 32);
        assert_eq!(cfg.vision.intermediate_size, 128);
        assert_eq!(cfg.vision.out_hidden_size, 64);
    }

    #[test]
    fn bad_configs_are_errors() {
        let mut cfg = flat_qwen25();
        cfg["model_type"] = "llama".into();
        let err = format!("{:#}", VlmConfig::from_value(&cfg).unwrap_err());
        assert!(err.contains("unsupported model_type `llama`"), "{err}");

        let mut cfg = flat_qwen25();
        cfg.as_object_mut().unwrap().remove("hidden_size");
        let err = format!("{:#}", VlmConfig::from_value(&cfg).unwrap_err());
        assert!(err.contains("hidden_size"), "{err}");

        let mut cfg = flat_qwen25();
        cfg["rope_scaling"]["mrope_section"] = serde_json::json!([2, 2, 2]);
        assert!(VlmConfig::from_value(&cfg).is_err());

        assert!(VlmConfig::from_json_str("{not json").is_err());
    }
}
