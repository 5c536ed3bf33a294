//! Model packs: everything a pipeline needs to load one model, described by a small manifest.
//!
//! A pack is a directory holding `lkalert-pack.toml` and the files it names, or the same files
//! embedded in the binary (`include_bytes!`) as `(relative path, bytes)` pairs. Paths in the
//! manifest are relative to the pack and may not leave it, so a directory pack and its
//! embedded twin read the same files.
//!
//! ```toml
//! name = "lkalert-qwen2.5-vl-3b-lora"
//! revision = "2026-01-20"
//! untrained = false            # true for random/tiny weights: answers are flagged
//!
//! [vlm]
//! checkpoint = "vlm"           # folder with config.json, *.safetensors, tokenizer.json
//! adapter = "lora"             # optional PEFT LoRA folder (adapter_config.json, adapter_model.safetensors)
//!
//! [guidance]
//! lanenet = "lanenet.safetensors"   # or "random:<seed>" for randomly initialised weights
//! guided = true                # feed the lane masks to the VLM by default
//!
//! [prompt]
//! template = "prompt.j2"       # optional; the built-in default when absent
//!
//! [alert]
//! threshold = 0.5              # P("Yes") at or above which an answer is an alert
//! smoothing_window_s = 1.5     # optional: a vehicle's frames averaged over this many seconds
//! alert_on = 0.5               # optional: the vehicle's alert turns on at this smoothed P…
//! alert_off = 0.4              # optional: …and off below this
//!
//! [generation]
//! max_new_tokens = 64          # the most a request may ask for
//! ```

use std::borrow::Cow;
use std::path::{Component, Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Deserialize;

use crate::can::PromptTemplate;
use crate::model::ModelInfo;

mod embedded_default;
pub use embedded_default::default_pack;

mod copy;
pub use copy::{AlertSettings, REPORT_DIR};

pub const MANIFEST_FILE: &str = "lkalert-pack.toml";

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PackManifest {
    pub name: String,
    pub revision: String,
    #[serde(default)]
    pub untrained: bool,
    pub vlm: VlmSection,
    pub guidance: GuidanceSection,
    #[serde(default)]
    pub prompt: PromptSection,
    pub alert: AlertSection,
    #[serde(default)]
    pub generation: GenerationSection,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VlmSection {
    /// Folder of the checkpoint (config.json, safetensors, tokenizer).
    pub checkpoint: String,
    /// Optional LoRA adapter folder.
    pub adapter: Option<String>,
    /// Dtype to run in: one for every device (`dtype = "bf16"`), or one per device kind
    /// (`dtype = { cpu = "f32", cuda = "bf16" }`); f32 where absent.
    pub dtype: Option<DtypeSetting>,
}

/// `vlm.dtype` of a manifest.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum DtypeSetting {
    Every(String),
    PerDevice(PerDeviceDtype),
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerDeviceDtype {
    pub cpu: Option<String>,
    pub cuda: Option<String>,
}

impl DtypeSetting {
    /// The dtype named for a device kind (`cpu` or `cuda`), if any.
    pub fn for_device(&self, cuda: bool) -> Option<&str> {
        match self {
            DtypeSetting::Every(d) => Some(d),
            DtypeSetting::PerDevice(p) if cuda => p.cuda.as_deref(),
            DtypeSetting::PerDevice(p) => p.cpu.as_deref(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GuidanceSection {
    /// LaneNet weights file, or `random:<seed>`.
    pub lanenet: Option<String>,
    pub guided: bool,
}

#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PromptSection {
    pub template: Option<String>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlertSection {
    pub threshold: f32,
    /// Seconds of a vehicle's frames its smoothed probability averages.
    #[serde(default)]
    pub smoothing_window_s: Option<f32>,
    /// Smoothed probability at which a vehicle's alert turns on (default: `threshold`).
    #[serde(default)]
    pub alert_on: Option<f32>,
    /// Smoothed probability below which it turns off again (default: the server's margin
    /// below `alert_on`).
    #[serde(default)]
    pub alert_off: Option<f32>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GenerationSection {
    pub max_new_tokens: usize,
}

impl Default for GenerationSection {
    fn default() -> Self {
        GenerationSection { max_new_tokens: 64 }
    }
}

/// Where the LaneNet weights come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LaneNetWeights {
    File(String),
    Random { seed: u64 },
}

impl GuidanceSection {
    pub fn lanenet_weights(&self) -> Result<Option<LaneNetWeights>> {
        let Some(spec) = &self.lanenet else {
            return Ok(None);
        };
        match spec.strip_prefix("random:") {
            Some(seed) => {
                let seed = seed.parse().with_context(|| {
                    format!("manifest `guidance.lanenet` = {spec:?}: the seed is not an unsigned integer")
                })?;
                Ok(Some(LaneNetWeights::Random { seed }))
            }
            None => Ok(Some(LaneNetWeights::File(spec.clone()))),
        }
    }
}

/// The bytes of a pack: a folder, or files compiled into the binary.
#[derive(Debug, Clone)]
pub enum PackSource {
    Dir(PathBuf),
    Embedded(&'static [(&'static str, &'static [u8])]),
}

/// A loaded, checked pack: the manifest, its compiled prompt, and access to its files.
#[derive(Debug)]
pub struct ModelPack {
    pub manifest: PackManifest,
    pub prompt: PromptTemplate,
    pub source: PackSource,
}

impl ModelPack {
    pub fn open_dir(dir: impl AsRef<Path>) -> Result<Self> {
        Self::load(PackSource::Dir(dir.as_ref().to_path_buf()))
    }

    pub fn embedded(files: &'static [(&'static str, &'static [u8])]) -> Result<Self> {
        Self::load(PackSource::Embedded(files))
    }

    fn load(source: PackSource) -> Result<Self> {
        let describe = source.describe();
        let manifest_bytes = source
            .read(MANIFEST_FILE)
            .with_context(|| format!("model pack {describe}"))?;
        let text = std::str::from_utf8(&manifest_bytes)
            .with_context(|| format!("model pack {describe}: {MANIFEST_FILE} is not UTF-8"))?;
        let manifest: PackManifest = toml::from_str(text)
            .with_context(|| format!("model pack {describe}: parsing {MANIFEST_FILE}"))?;
        manifest
            .check(&source)
            .with_context(|| format!("model pack {describe}"))?;
        let prompt = match &manifest.prompt.template {
            Some(file) => {
                let bytes = source.read(file)?;
                let text = std::str::from_utf8(&bytes)
                    .with_context(|| format!("model pack {describe}: {file} is not UTF-8"))?;
                PromptTemplate::new(text)
                    .with_context(|| format!("model pack {describe}: prompt template {file}"))?
            }
            None => PromptTemplate::default_template(),
        };
        Ok(ModelPack {
            manifest,
            prompt,
            source,
        })
    }

    /// The bytes of a file of the pack (a path relative to the pack).
    pub fn read(&self, relative: &str) -> Result<Cow<'static, [u8]>> {
        self.source.read(relative)
    }

    /// What `/v1/model` and every answer report, from the manifest plus what only the loaded
    /// pipeline knows (backbone name, dtype, device).
    pub fn model_info(&self, backbone: &str, dtype: &str, device: &str) -> ModelInfo {
        let m = &self.manifest;
        ModelInfo {
            name: m.name.clone(),
            revision: m.revision.clone(),
            untrained: m.untrained,
            backbone: backbone.to_string(),
            dtype: dtype.to_string(),
            requested_dtype: dtype.to_string(),
            dtype_note: None,
            bf16_kernels: None,
            weights_placement: None,
            device: device.to_string(),
            adapter: m.vlm.adapter.clone(),
            guidance: m.guidance.lanenet.clone(),
            guided: m.guidance.guided,
            alert_threshold: m.alert.threshold,
            smoothing: crate::model::AlertSmoothing {
                window_s: m.alert.smoothing_window_s,
                on: m.alert.alert_on,
                off: m.alert.alert_off,
            },
            max_new_tokens_limit: m.generation.max_new_tokens,
        }
    }

    /// The on-disk path of a file or folder of a directory pack; `None` for an embedded pack.
    pub fn path(&self, relative: &str) -> Option<PathBuf> {
        match &self.source {
            PackSource::Dir(dir) => Some(dir.join(relative)),
            PackSource::Embedded(_) => None,
        }
    }
}

impl PackManifest {
    /// Checks values and that every file the manifest names is in the pack.
    fn check(&self, source: &PackSource) -> Result<()> {
        if self.name.trim().is_empty() {
            bail!("manifest `name` is empty");
        }
        if !(0.0..=1.0).contains(&self.alert.threshold) {
            bail!(
                "manifest `alert.threshold` = {} is not a probability in 0 to 1",
                self.alert.threshold
            );
        }
        let a = &self.alert;
        for (name, value) in [("alert_on", a.alert_on), ("alert_off", a.alert_off)] {
            if value.is_some_and(|v| !(0.0..=1.0).contains(&v)) {
                bail!("manifest `alert.{name}` = {value:?} is not a probability in 0 to 1");
            }
        }
        if let (Some(on), Some(off)) = (a.alert_on, a.alert_off) {
            if off > on {
                bail!("manifest `alert.alert_off` = {off} is above `alert.alert_on` = {on}");
            }
        }
        if a.smoothing_window_s
            .is_some_and(|w| !(w > 0.0 && w <= 60.0))
        {
            bail!(
                "manifest `alert.smoothing_window_s` = {:?} must be above 0 and at most 60",
                a.smoothing_window_s
            );
        }
        if self.generation.max_new_tokens == 0 {
            bail!("manifest `generation.max_new_tokens` must be at least 1");
        }
        source
            .require(&format!("{}/config.json", self.vlm.checkpoint))
            .context("manifest `vlm.checkpoint`")?;
        if let Some(adapter) = &self.vlm.adapter {
            source
                .require(&format!("{adapter}/adapter_config.json"))
                .context("manifest `vlm.adapter`")?;
        }
        match self.guidance.lanenet_weights()? {
            Some(LaneNetWeights::File(file)) => source
                .require(&file)
                .context("manifest `guidance.lanenet`")?,
            Some(LaneNetWeights::Random { .. }) => {}
            None if self.guidance.guided => {
                bail!("manifest `guidance.guided` is true but `guidance.lanenet` is not set")
            }
            None => {}
        }
        if let Some(template) = &self.prompt.template {
            source
                .require(template)
                .context("manifest `prompt.template`")?;
        }
        Ok(())
    }
}

impl PackSource {
    fn describe(&self) -> String {
        match self {
            PackSource::Dir(dir) => dir.display().to_string(),
            PackSource::Embedded(_) => "(embedded)".to_string(),
        }
    }

    fn read(&self, relative: &str) -> Result<Cow<'static, [u8]>> {
        check_relative(relative)?;
        match self {
            PackSource::Dir(dir) => {
                let path = dir.join(relative);
                let bytes =
                    std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
                Ok(Cow::Owned(bytes))
            }
            PackSource::Embedded(files) => files
                .iter()
                .find(|(name, _)| *name == relative)
                .map(|(_, bytes)| Cow::Borrowed(*bytes))
                .with_context(|| format!("the embedded pack has no file {relative}")),
        }
    }

    fn require(&self, relative: &str) -> Result<()> {
        check_relative(relative)?;
        let present = match self {
            PackSource::Dir(dir) => dir.join(relative).exists(),
            PackSource::Embedded(files) => files.iter().any(|(name, _)| *name == relative),
        };
        if !present {
            bail!("{relative} is not in the pack");
        }
        Ok(())
    }
}

/// Pack paths stay inside the pack: relative, no `..`.
fn check_relative(relative: &str) -> Result<()> {
    let path = Path::new(relative);
    let escapes = path
        .components()
        .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir));
    if relative.is_empty() || escapes {
        bail!("pack path {relative:?} must be relative and stay inside the pack");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const MANIFEST: &str = r#"
name = "tiny"
revision = "r1"
untrained = true
[vlm]
checkpoint = "vlm"
[guidance]
lanenet = "random:7"
guided = true
[prompt]
template = "prompt.j2"
[alert]
threshold = 0.5
"#;

    static FILES: &[(&str, &[u8])] = &[
        (MANIFEST_FILE, MANIFEST.as_bytes()),
        ("vlm/config.json", b"{}"),
        ("prompt.j2", b"speed {{ vEgo }}"),
    ];

    #[test]
    fn loads_an_embedded_pack_and_its_prompt() {
        let pack = ModelPack::embedded(FILES).unwrap();
        assert_eq!(pack.manifest.name, "tiny");
        assert_eq!(
            pack.manifest.guidance.lanenet_weights().unwrap(),
            Some(LaneNetWeights::Random { seed: 7 })
        );
        assert_eq!(pack.manifest.generation.max_new_tokens, 64);
        let text = pack
            .prompt
            .render(&crate::can::CanSnapshot::example(), true)
            .unwrap();
        assert_eq!(text, "speed 17.076");
        assert_eq!(&*pack.read("vlm/config.json").unwrap(), b"{}");
        let info = pack.model_info("Qwen2-VL-2B", "f32", "cpu");
        assert!(info.untrained && info.guided);
        assert_eq!(info.guidance.as_deref(), Some("random:7"));
        assert_eq!((info.alert_threshold, info.max_new_tokens_limit), (0.5, 64));
        assert!(pack.path("vlm").is_none());
    }

    #[test]
    fn dtype_is_one_for_every_device_or_one_per_device() {
        let parse = |dtype: &str| -> VlmSection {
            toml::from_str(&format!("checkpoint = \"vlm\"\ndtype = {dtype}")).unwrap()
        };
        let every = parse("\"bf16\"").dtype.unwrap();
        assert_eq!(
            (every.for_device(false), every.for_device(true)),
            (Some("bf16"), Some("bf16"))
        );
        let split = parse("{ cpu = \"f32\", cuda = \"bf16\" }").dtype.unwrap();
        assert_eq!(
            (split.for_device(false), split.for_device(true)),
            (Some("f32"), Some("bf16"))
        );
        let cuda_only = parse("{ cuda = \"f16\" }").dtype.unwrap();
        assert_eq!(cuda_only.for_device(false), None);
        let typo: Result<VlmSection, _> =
            toml::from_str("checkpoint = \"vlm\"\ndtype = { gpu = \"bf16\" }");
        assert!(typo.is_err());
    }

    #[test]
    fn directory_pack_reports_missing_files_and_bad_values() {
        let dir = std::env::temp_dir().join(format!("lkalert-pack-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("vlm")).unwrap();
        std::fs::write(dir.join("vlm/config.json"), "{}").unwrap();
        std::fs::write(dir.join(MANIFEST_FILE), MANIFEST).unwrap();
        let err = format!("{:#}", ModelPack::open_dir(&dir).unwrap_err());
        assert!(
            err.contains("prompt.template") && err.contains("prompt.j2"),
            "{err}"
        );

        std::fs::write(dir.join("prompt.j2"), "{{ vEgo }}").unwrap();
        ModelPack::open_dir(&dir).unwrap();

        let bad = MANIFEST.replace("threshold = 0.5", "threshold = 1.5");
        std::fs::write(dir.join(MANIFEST_FILE), bad).unwrap();
        let err = format!("{:#}", ModelPack::open_dir(&dir).unwrap_err());
        assert!(err.contains("alert.threshold"), "{err}");

        let bad = MANIFEST.replace("checkpoint = \"vlm\"", "checkpoint = \"../vlm\"");
        std::fs::write(dir.join(MANIFEST_FILE), bad).unwrap();
        let err = format!("{:#}", ModelPack::open_dir(&dir).unwrap_err());
        assert!(err.contains("stay inside the pack"), "{err}");

        let bad = MANIFEST.replace("random:7", "random:seven");
        std::fs::write(dir.join(MANIFEST_FILE), bad).unwrap();
        let err = format!("{:#}", ModelPack::open_dir(&dir).unwrap_err());
        assert!(err.contains("guidance.lanenet"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
