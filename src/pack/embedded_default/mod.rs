//! The embedded default model pack (see `lkalert-pack.toml` beside this file).

use anyhow::Result;

use crate::pack::ModelPack;

macro_rules! checkpoint_file {
    ($pack_path:literal, $fixture:literal) => {
        (
            $pack_path,
            include_bytes!(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/tests/fixtures/vlm/",
                $fixture
            ))
            .as_slice(),
        )
    };
}

/// The pack's files, as `(path in the pack, bytes)`.
static FILES: &[(&str, &[u8])] = &[
    (
        "lkalert-pack.toml",
        include_bytes!("lkalert-pack.toml").as_slice(),
    ),
    checkpoint_file!("vlm/config.json", "qwen2_5_vl_tiny/config.json"),
    checkpoint_file!("vlm/model.safetensors", "qwen2_5_vl_tiny/model.safetensors"),
    checkpoint_file!("vlm/tokenizer.json", "qwen2_5_vl_tiny/tokenizer.json"),
    checkpoint_file!(
        "vlm/tokenizer_config.json",
        "qwen2_5_vl_tiny/tokenizer_config.json"
    ),
    checkpoint_file!(
        "vlm/chat_template.json",
        "qwen2_5_vl_tiny/chat_template.json"
    ),
    checkpoint_file!(
        "vlm/preprocessor_config.json",
        "qwen2_5_vl_tiny/preprocessor_config.json"
    ),
    checkpoint_file!(
        "vlm/generation_config.json",
        "qwen2_5_vl_tiny/generation_config.json"
    ),
    checkpoint_file!(
        "lora/adapter_config.json",
        "qwen2_5_vl_tiny_lora/adapter_config.json"
    ),
    checkpoint_file!(
        "lora/adapter_model.safetensors",
        "qwen2_5_vl_tiny_lora/adapter_model.safetensors"
    ),
];

/// The embedded default pack: what `lkalert serve` runs with no `--model-pack`.
pub fn default_pack() -> Result<ModelPack> {
    ModelPack::embedded(FILES)
}
