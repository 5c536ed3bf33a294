//! Prompting: the checkpoint's tokenizer and chat template, rendered and tokenised exactly as the
//! transformers processor (`Qwen2VLProcessor` / `Qwen2_5_VLProcessor`) does it.
//!
//! - The template is rendered with minijinja configured like transformers' Jinja environment
//!   (`trim_blocks`, `lstrip_blocks`, `raise_exception`, a `tojson` that does not HTML-escape,
//!   loop controls) plus Python string methods (`.strip()`, `.startswith()`, …) from
//!   minijinja-contrib's pycompat.
//! - Each `<|image_pad|>` the template emits is then expanded, in order, to that image's number of
//!   LLM tokens, and the text is tokenised without adding special tokens (the template already has
//!   them; Qwen tokenizers add none anyway).
//! - Special-token ids are looked up in the tokenizer, never hard-coded.
//!
//! Known differences from Jinja2 that Qwen-style templates do not hit: maps iterate in key order
//! (Python dicts keep insertion order), booleans print as `true`/`false` (Python: `True`/`False`),
//! and `strftime_now` is not provided.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, ensure, Context, Result};
use minijinja::value::{Kwargs, ValueKind};
use minijinja::{Environment, Error as JinjaError, ErrorKind, Value};
use serde::Deserialize;
use serde_json::json;
use tokenizers::Tokenizer;

pub const IMAGE_PAD: &str = "<|image_pad|>";
pub const VISION_START: &str = "<|vision_start|>";
pub const VISION_END: &str = "<|vision_end|>";
pub const IM_END: &str = "<|im_end|>";
pub const END_OF_TEXT: &str = "<|endoftext|>";

/// Token ids the model code needs, all read from the checkpoint's tokenizer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpecialTokens {
    pub image_pad: u32,
    pub vision_start: u32,
    pub vision_end: u32,
    pub im_end: u32,
    /// Generation stops on any of these: `generation_config.json`'s `eos_token_id` when present,
    /// otherwise the tokenizer's eos token and `<|im_end|>`.
    pub eos: Vec<u32>,
    pub pad: u32,
    /// The single tokens for "Yes" and "No" (the alert probability compares these two).
    pub yes: u32,
    pub no: u32,
}

/// Where the chat template came from (transformers 5's processor looks in this order).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TemplateSource {
    /// The `chat_template` entry of `processor_config.json`: it wins over every file.
    ProcessorConfig(PathBuf),
    /// `chat_template.json` (`{"chat_template": "..."}`), the processor's legacy file.
    ChatTemplateJson(PathBuf),
    /// `chat_template.jinja`, what transformers 4.52+ and 5.x write.
    ChatTemplateJinja(PathBuf),
    /// `additional_chat_templates/default.jinja`, when there is no `chat_template.jinja`.
    AdditionalDefault(PathBuf),
    /// The `chat_template` entry of `tokenizer_config.json` (older checkpoints; transformers 5's
    /// processor no longer falls back to it, its tokenizer and 4.x processors do).
    TokenizerConfig(PathBuf),
}

pub struct Prompter {
    tokenizer: Tokenizer,
    template: String,
    template_source: TemplateSource,
    /// `bos_token`, `eos_token`, … from tokenizer_config.json, visible to the template.
    template_tokens: Vec<(String, String)>,
    special: SpecialTokens,
}

impl std::fmt::Debug for Prompter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Prompter")
            .field("template_source", &self.template_source)
            .field("special", &self.special)
            .finish_non_exhaustive()
    }
}

/// The parts of tokenizer_config.json we use. Token fields are a string or an AddedToken dict.
#[derive(Debug, Default, Deserialize)]
struct TokenizerConfig {
    bos_token: Option<serde_json::Value>,
    eos_token: Option<serde_json::Value>,
    pad_token: Option<serde_json::Value>,
    unk_token: Option<serde_json::Value>,
    chat_template: Option<serde_json::Value>,
}

#[derive(Debug, Default, Deserialize)]
struct GenerationConfig {
    eos_token_id: Option<serde_json::Value>,
    pad_token_id: Option<u32>,
}

impl Prompter {
    /// Loads `tokenizer.json`, `tokenizer_config.json` (optional), the chat template and
    /// `generation_config.json` (optional) from a checkpoint directory.
    pub fn from_dir(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let tokenizer_path = dir.join("tokenizer.json");
        ensure!(
            tokenizer_path.is_file(),
            "tokenizer file {} does not exist",
            tokenizer_path.display()
        );
        let tokenizer = Tokenizer::from_file(&tokenizer_path)
            .map_err(|e| anyhow!("cannot load tokenizer {}: {e}", tokenizer_path.display()))?;
        let tokenizer_config: TokenizerConfig =
            read_optional_json(&dir.join("tokenizer_config.json"))?;
        let generation_config: GenerationConfig =
            read_optional_json(&dir.join("generation_config.json"))?;
        let (template, template_source) = load_template(dir, &tokenizer_config)?;
        let template_tokens = template_tokens(&tokenizer_config);
        let special = special_tokens(&tokenizer, &tokenizer_config, &generation_config)?;
        let prompter = Self {
            tokenizer,
            template,
            template_source,
            template_tokens,
            special,
        };
        // Fail at load time, naming the file, rather than at the first request.
        prompter
            .environment()
            .template_from_str(&prompter.template)
            .map_err(|e| {
                anyhow!(
                    "chat template from {:?} does not parse: {e:#}",
                    prompter.template_source
                )
            })?;
        Ok(prompter)
    }

    pub fn special(&self) -> &SpecialTokens {
        &self.special
    }

    pub fn tokenizer(&self) -> &Tokenizer {
        &self.tokenizer
    }

    pub fn template_source(&self) -> &TemplateSource {
        &self.template_source
    }

    /// One user turn: images first (in order), then the text; generation prompt added. This is
    /// what `processor.apply_chat_template(conversation, add_generation_prompt=True)` returns.
    pub fn render_user_turn(&self, num_images: usize, text: &str) -> Result<String> {
        let mut content: Vec<serde_json::Value> =
            (0..num_images).map(|_| json!({"type": "image"})).collect();
        content.push(json!({"type": "text", "text": text}));
        let messages = json!([{"role": "user", "content": content}]);
        self.render(&messages, true)
    }

    /// `render_user_turn` then `encode`: the prompt ids for one user turn whose images have
    /// `tokens_per_image` LLM tokens each.
    pub fn user_turn_ids(&self, tokens_per_image: &[usize], text: &str) -> Result<Vec<u32>> {
        let rendered = self.render_user_turn(tokens_per_image.len(), text)?;
        self.encode(&rendered, tokens_per_image)
    }

    /// Renders any conversation (`messages` in the transformers format).
    pub fn render(
        &self,
        messages: &serde_json::Value,
        add_generation_prompt: bool,
    ) -> Result<String> {
        let env = self.environment();
        let template = env.template_from_str(&self.template).map_err(|e| {
            anyhow!(
                "chat template from {:?} does not parse: {e:#}",
                self.template_source
            )
        })?;
        let mut ctx = serde_json::Map::new();
        for (name, token) in &self.template_tokens {
            ctx.insert(name.clone(), json!(token));
        }
        ctx.insert("messages".into(), messages.clone());
        ctx.insert("add_generation_prompt".into(), json!(add_generation_prompt));
        template.render(Value::from_serialize(&ctx)).map_err(|e| {
            anyhow!(
                "rendering the chat template from {:?} failed: {e:#}",
                self.template_source
            )
        })
    }

    /// Tokenises a rendered prompt, expanding the i-th `<|image_pad|>` to `tokens_per_image[i]`
    /// copies, as the processor does before tokenising.
    pub fn encode(&self, rendered: &str, tokens_per_image: &[usize]) -> Result<Vec<u32>> {
        let expanded = expand_image_placeholders(rendered, tokens_per_image)?;
        let encoding = self
            .tokenizer
            .encode(expanded, false)
            .map_err(|e| anyhow!("tokenising the prompt failed: {e}"))?;
        Ok(encoding.get_ids().to_vec())
    }

    /// Token ids → text, special tokens skipped.
    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        self.tokenizer
            .decode(ids, true)
            .map_err(|e| anyhow!("decoding token ids failed: {e}"))
    }

    /// minijinja set up like transformers' `ImmutableSandboxedEnvironment` for chat templates.
    fn environment(&self) -> Environment<'static> {
        let mut env = Environment::new();
        env.set_trim_blocks(true);
        env.set_lstrip_blocks(true);
        env.set_unknown_method_callback(minijinja_contrib::pycompat::unknown_method_callback);
        env.add_function("raise_exception", raise_exception);
        env.add_filter("tojson", tojson);
        env
    }
}

/// Replaces the i-th placeholder with `tokens_per_image[i]` placeholders.
pub fn expand_image_placeholders(rendered: &str, tokens_per_image: &[usize]) -> Result<String> {
    let pieces: Vec<&str> = rendered.split(IMAGE_PAD).collect();
    let found = pieces.len() - 1;
    ensure!(
        found == tokens_per_image.len(),
        "the prompt has {found} image placeholder(s) ({IMAGE_PAD}) but {} image(s) were given",
        tokens_per_image.len()
    );
    let total: usize = tokens_per_image.iter().sum();
    let mut out = String::with_capacity(rendered.len() + total * IMAGE_PAD.len());
    for (i, piece) in pieces.iter().enumerate() {
        out.push_str(piece);
        if let Some(&n) = tokens_per_image.get(i) {
            ensure!(n > 0, "image {i} has no tokens");
            for _ in 0..n {
                out.push_str(IMAGE_PAD);
            }
        }
    }
    Ok(out)
}

fn read_optional_json<T: for<'de> Deserialize<'de> + Default>(path: &Path) -> Result<T> {
    if !path.exists() {
        return Ok(T::default());
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("malformed JSON in {}", path.display()))
}

/// The chat template, in transformers 5's processor order (`ProcessorMixin.get_processor_dict`):
/// `processor_config.json`'s `chat_template`, then `chat_template.json`, then
/// `chat_template.jinja`, then `additional_chat_templates/default.jinja`; last, for checkpoints
/// older than any of those files, `tokenizer_config.json`'s `chat_template`.
fn load_template(
    dir: &Path,
    tokenizer_config: &TokenizerConfig,
) -> Result<(String, TemplateSource)> {
    let processor_path = dir.join("processor_config.json");
    if processor_path.is_file() {
        let text = std::fs::read_to_string(&processor_path)
            .with_context(|| format!("reading {}", processor_path.display()))?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("malformed JSON in {}", processor_path.display()))?;
        match value.get("chat_template") {
            None | Some(serde_json::Value::Null) => {}
            Some(serde_json::Value::String(t)) => {
                return Ok((t.clone(), TemplateSource::ProcessorConfig(processor_path)));
            }
            Some(_) => bail!(
                "{}: chat_template is not a string",
                processor_path.display()
            ),
        }
    }
    let json_path = dir.join("chat_template.json");
    if json_path.is_file() {
        let text = std::fs::read_to_string(&json_path)
            .with_context(|| format!("reading {}", json_path.display()))?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("malformed JSON in {}", json_path.display()))?;
        let template = value
            .get("chat_template")
            .and_then(|t| t.as_str())
            .ok_or_else(|| anyhow!("{} has no string \"chat_template\"", json_path.display()))?;
        return Ok((
            template.to_owned(),
            TemplateSource::ChatTemplateJson(json_path),
        ));
    }
    let jinja_path = dir.join("chat_template.jinja");
    if jinja_path.is_file() {
        let template = std::fs::read_to_string(&jinja_path)
            .with_context(|| format!("reading {}", jinja_path.display()))?;
        return Ok((template, TemplateSource::ChatTemplateJinja(jinja_path)));
    }
    let additional = dir.join("additional_chat_templates");
    if additional.is_dir() {
        let default = additional.join("default.jinja");
        if !default.is_file() {
            bail!(
                "{} holds no default.jinja and there is no chat_template.jinja: no default \
                 chat template",
                additional.display()
            );
        }
        let template = std::fs::read_to_string(&default)
            .with_context(|| format!("reading {}", default.display()))?;
        return Ok((template, TemplateSource::AdditionalDefault(default)));
    }
    let config_path = dir.join("tokenizer_config.json");
    match &tokenizer_config.chat_template {
        Some(serde_json::Value::String(t)) => {
            Ok((t.clone(), TemplateSource::TokenizerConfig(config_path)))
        }
        // Several named templates: [{"name": "default", "template": "..."}, ...].
        Some(serde_json::Value::Array(list)) => list
            .iter()
            .find(|t| t.get("name").and_then(|n| n.as_str()) == Some("default"))
            .and_then(|t| t.get("template")?.as_str())
            .map(|t| {
                (
                    t.to_owned(),
                    TemplateSource::TokenizerConfig(config_path.clone()),
                )
            })
            .ok_or_else(|| {
                anyhow!(
                    "{} lists chat templates but none named \"default\"",
                    config_path.display()
                )
            }),
        Some(_) => bail!(
            "{}: chat_template is neither a string nor a list",
            config_path.display()
        ),
        None => bail!(
            "no chat template in {}: expected chat_template.jinja, chat_template.json, a \
             chat_template entry in processor_config.json or tokenizer_config.json",
            dir.display()
        ),
    }
}

/// A tokenizer_config token field: `"<|im_end|>"` or `{"content": "<|im_end|>", ...}`.
fn token_content(value: &Option<serde_json::Value>) -> Option<String> {
    match value.as_ref()? {
        serde_json::Value::String(s) => Some(s.clone()),
        serde_json::Value::Object(m) => m.get("content")?.as_str().map(str::to_owned),
        _ => None,
    }
}

/// transformers passes the tokenizer's special tokens map to the template (set ones only).
fn template_tokens(cfg: &TokenizerConfig) -> Vec<(String, String)> {
    [
        ("bos_token", &cfg.bos_token),
        ("eos_token", &cfg.eos_token),
        ("pad_token", &cfg.pad_token),
        ("unk_token", &cfg.unk_token),
    ]
    .into_iter()
    .filter_map(|(name, v)| Some((name.to_owned(), token_content(v)?)))
    .collect()
}

fn token_id(tokenizer: &Tokenizer, token: &str) -> Result<u32> {
    tokenizer
        .token_to_id(token)
        .ok_or_else(|| anyhow!("the tokenizer has no {token} token"))
}

/// The id of a word that must be a single token ("Yes", "No").
fn single_token(tokenizer: &Tokenizer, word: &str) -> Result<u32> {
    let encoding = tokenizer
        .encode(word, false)
        .map_err(|e| anyhow!("tokenising {word:?} failed: {e}"))?;
    match encoding.get_ids() {
        [id] => Ok(*id),
        ids => bail!("{word:?} is not a single token in this tokenizer (ids {ids:?})"),
    }
}

fn special_tokens(
    tokenizer: &Tokenizer,
    cfg: &TokenizerConfig,
    generation: &GenerationConfig,
) -> Result<SpecialTokens> {
    let im_end = token_id(tokenizer, IM_END)?;
    let eos = match &generation.eos_token_id {
        Some(value) => ids_from_json(value).context("generation_config.json: eos_token_id")?,
        None => {
            let mut eos = Vec::new();
            if let Some(token) = token_content(&cfg.eos_token) {
                eos.push(token_id(tokenizer, &token).context("tokenizer_config.json: eos_token")?);
            }
            if !eos.contains(&im_end) {
                eos.push(im_end);
            }
            eos
        }
    };
    let pad = match (generation.pad_token_id, token_content(&cfg.pad_token)) {
        (_, Some(token)) => {
            token_id(tokenizer, &token).context("tokenizer_config.json: pad_token")?
        }
        (Some(id), None) => id,
        (None, None) => token_id(tokenizer, END_OF_TEXT)?,
    };
    Ok(SpecialTokens {
        image_pad: token_id(tokenizer, IMAGE_PAD)?,
        vision_start: token_id(tokenizer, VISION_START)?,
        vision_end: token_id(tokenizer, VISION_END)?,
        im_end,
        eos,
        pad,
        yes: single_token(tokenizer, "Yes")?,
        no: single_token(tokenizer, "No")?,
    })
}

fn ids_from_json(value: &serde_json::Value) -> Result<Vec<u32>> {
    let as_id = |v: &serde_json::Value| {
        v.as_u64()
            .and_then(|id| u32::try_from(id).ok())
            .ok_or_else(|| anyhow!("{v} is not a token id"))
    };
    match value {
        serde_json::Value::Array(list) => list.iter().map(as_id).collect(),
        single => Ok(vec![as_id(single)?]),
    }
}

fn raise_exception(message: String) -> Result<Value, JinjaError> {
    Err(JinjaError::new(ErrorKind::InvalidOperation, message))
}

/// `tojson` as transformers defines it: Python's `json.dumps(x, ensure_ascii=False, indent=…,
/// sort_keys=…)`, so `", "`/`": "` separators and no HTML escaping (minijinja's own escapes `<`).
fn tojson(value: Value, kwargs: Kwargs) -> Result<String, JinjaError> {
    let indent: Option<usize> = kwargs.get("indent")?;
    let sort_keys: Option<bool> = kwargs.get("sort_keys")?;
    let _ensure_ascii: Option<bool> = kwargs.get("ensure_ascii")?;
    kwargs.assert_all_used()?;
    let mut out = String::new();
    write_json(&value, indent, sort_keys.unwrap_or(false), 0, &mut out)?;
    Ok(out)
}

fn write_json(
    value: &Value,
    indent: Option<usize>,
    sort_keys: bool,
    depth: usize,
    out: &mut String,
) -> Result<(), JinjaError> {
    let newline = |out: &mut String, depth: usize| {
        if let Some(n) = indent {
            out.push('\n');
            out.push_str(&" ".repeat(n * depth));
        }
    };
    let item_sep = if indent.is_some() { "," } else { ", " };
    match value.kind() {
        ValueKind::Undefined | ValueKind::None => out.push_str("null"),
        ValueKind::Bool => out.push_str(if value.is_true() { "true" } else { "false" }),
        ValueKind::Number => out.push_str(&python_number(value)),
        ValueKind::String => out.push_str(
            &serde_json::to_string(value.as_str().unwrap_or_default()).unwrap_or_default(),
        ),
        ValueKind::Seq | ValueKind::Iterable => {
            let items: Vec<Value> = value.try_iter()?.collect();
            if items.is_empty() {
                out.push_str("[]");
                return Ok(());
            }
            out.push('[');
            for (i, item) in items.iter().enumerate() {
                if i > 0 {
                    out.push_str(item_sep);
                }
                newline(out, depth + 1);
                write_json(item, indent, sort_keys, depth + 1, out)?;
            }
            newline(out, depth);
            out.push(']');
        }
        ValueKind::Map => {
            let mut keys: Vec<Value> = value.try_iter()?.collect();
            if sort_keys {
                keys.sort();
            }
            if keys.is_empty() {
                out.push_str("{}");
                return Ok(());
            }
            out.push('{');
            for (i, key) in keys.iter().enumerate() {
                if i > 0 {
                    out.push_str(item_sep);
                }
                newline(out, depth + 1);
                let name = key
                    .as_str()
                    .map(str::to_owned)
                    .unwrap_or_else(|| key.to_string());
                out.push_str(&serde_json::to_string(&name).unwrap_or_default());
                out.push_str(": ");
                write_json(&value.get_item(key)?, indent, sort_keys, depth + 1, out)?;
            }
            newline(out, depth);
            out.push('}');
        }
        _ => {
            return Err(JinjaError::new(
                ErrorKind::InvalidOperation,
                format!("tojson: cannot serialise a {} value", value.kind()),
            ))
        }
    }
    Ok(())
}

/// Numbers as Python's `json.dumps` prints them: integers plainly, floats with a `.0` if whole.
fn python_number(value: &Value) -> String {
    if let Ok(i) = i64::try_from(value.clone()) {
        if !value.to_string().contains(['.', 'e', 'E']) {
            return i.to_string();
        }
    }
    let f = f64::try_from(value.clone()).unwrap_or(f64::NAN);
    if f.is_nan() {
        "NaN".into()
    } else if f.is_infinite() {
        if f > 0.0 { "Infinity" } else { "-Infinity" }.into()
    } else if f.fract() == 0.0 && f.abs() < 1e16 {
        format!("{f:.1}")
    } else {
        format!("{f}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn render(template: &str, ctx: serde_json::Value) -> Result<String> {
        let mut env = Environment::new();
        env.set_trim_blocks(true);
        env.set_lstrip_blocks(true);
        env.set_unknown_method_callback(minijinja_contrib::pycompat::unknown_method_callback);
        env.add_function("raise_exception", raise_exception);
        env.add_filter("tojson", tojson);
        let t = env.template_from_str(template)?;
        Ok(t.render(Value::from_serialize(&ctx))?)
    }

    #[test]
    fn expansion_counts_and_order() {
        let s = format!("a{IMAGE_PAD}b{IMAGE_PAD}c");
        let out = expand_image_placeholders(&s, &[1, 3]).unwrap();
        assert_eq!(out, format!("a{IMAGE_PAD}b{}c", IMAGE_PAD.repeat(3)));
        assert!(expand_image_placeholders(&s, &[1]).is_err());
        assert!(expand_image_placeholders("none", &[2]).is_err());
    }

    #[test]
    fn tojson_like_python() {
        // json.dumps({"a": [1, 2.0, "<x>"], "b": None}) == '{"a": [1, 2.0, "<x>"], "b": null}'
        let out = render(
            "{{ x | tojson }}",
            json!({"x": {"a": [1, 2.0, "<x>"], "b": null}}),
        )
        .unwrap();
        assert_eq!(out, r#"{"a": [1, 2.0, "<x>"], "b": null}"#);
        // json.dumps([1, {"k": "é"}], indent=2)
        let out = render("{{ x | tojson(indent=2) }}", json!({"x": [1, {"k": "é"}]})).unwrap();
        assert_eq!(out, "[\n  1,\n  {\n    \"k\": \"é\"\n  }\n]");
    }

    #[test]
    fn raise_exception_is_an_error() {
        let err = render("{{ raise_exception('bad role') }}", json!({})).unwrap_err();
        assert!(format!("{err:#}").contains("bad role"), "{err:#}");
    }

    #[test]
    fn trim_and_lstrip_blocks_like_transformers() {
        // jinja2 with trim_blocks + lstrip_blocks renders this as "a\nb\n".
        let out = render("  {% if true %}\na\n  {% endif %}\nb\n", json!({})).unwrap();
        assert_eq!(out, "a\nb");
        let out = render(
            "{{ ' x '.strip() }}|{% if 'abc'.startswith('a') %}yes{% endif %}",
            json!({}),
        )
        .unwrap();
        assert_eq!(out, "x|yes");
    }
}
