#!/usr/bin/env python3
"""Build the tiny Qwen2-VL / Qwen2.5-VL parity fixtures under tests/fixtures/vlm/.

Everything is built locally (no hub access): a small byte-level BPE tokenizer with the Qwen special
tokens, a Qwen-style chat template, two tiny random checkpoints laid out the way users have them on
disk, a PEFT LoRA adapter for each, and the outputs transformers computes for a few prompts
(pixel_values, image_grid_thw, input_ids, 3-D position ids, image embeddings, logits, greedy tokens,
yes-probability). The Rust test-suite reads the result and never runs Python.

Run from the repository root:

    python tools/make_vlm_fixtures.py

See tests/fixtures/vlm/README.md for the layout and the package versions used.
"""

from __future__ import annotations

import glob
import json
import math
import os
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.numpy import save_file as save_np
from safetensors.torch import load_file as load_pt
from safetensors.torch import save_file as save_pt

import peft
import tokenizers
import transformers
from peft import LoraConfig, PeftModel, get_peft_model
from tokenizers import AddedToken, Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
from transformers import (
    Qwen2_5_VLConfig,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2_5_VLProcessor,
    Qwen2Tokenizer,
    Qwen2VLConfig,
    Qwen2VLForConditionalGeneration,
    Qwen2VLProcessor,
)
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

REPO = Path(__file__).resolve().parent.parent
OUT = REPO / "tests" / "fixtures" / "vlm"
DATA = Path("..") / "shared" / "data"  # relative to the repository root, like the Rust tests
CLIP = DATA / "openlka-failure-sample/CHEVROLET_SILVERADO_1500_2020/dc7716b32bf25574/00000011--858b557bc6/1--5"

# Images: name -> path relative to the repository root.
IMAGES = {
    "frame": str(CLIP / "frame_0004.jpg"),  # 526x330, not a multiple of 28: resized by smart_resize
    "binary": str(CLIP / "binary_0004.jpg"),  # 640x480 LaneNet binary mask figure
    "instance": str(CLIP / "instance_0004.jpg"),  # 640x480 LaneNet instance-embedding figure
    "synthetic": "tests/fixtures/vlm/images/synthetic_84x140.png",  # multiples of 28: no resampling
    # RGBA: transformers 5 composites alpha onto white; 142 % 4 != 0 exercises PIL's scalar tail.
    "alpha": "tests/fixtures/vlm/images/alpha_70x142.png",
}

CAN_TEXT = (
    "Vehicle signals: vEgo 17.54 m/s, aEgo -0.11 m/s^2, steering angle -2.3 deg, "
    "steering torque 0.00, curvature desired -0.00127, curvature actual -0.00085, "
    "lanes visible True, left lane visible False, right lane visible True, "
    "lane departure left False, lane departure right False. "
    "Based on the frame, the binary lane mask and the instance lane mask, "
    "will lane keeping assist fail in the next seconds? Answer Yes or No and give the reason."
)

# Each case is a list of prompts (rows); a row is one user turn: images first (in order), then text.
CASES = {
    "a_lkalert": [{"images": ["frame", "binary", "instance"], "text": CAN_TEXT}],
    "b_single": [{"images": ["synthetic"], "text": "Is the lane visible?"}],
    "c_batch": [
        {"images": ["binary"], "text": "Lane mask only. Will LKA fail? \n"},
        {"images": ["synthetic", "frame"], "text": "Two views of the road ahead. " + CAN_TEXT[:160]},
    ],
}

SPECIAL_TOKENS = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|object_ref_start|>",
    "<|object_ref_end|>",
    "<|box_start|>",
    "<|box_end|>",
    "<|quad_start|>",
    "<|quad_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|vision_pad|>",
    "<|image_pad|>",
    "<|video_pad|>",
]
BPE_VOCAB = 480  # byte alphabet (256) + merges; the special tokens follow
MODEL_VOCAB = 512  # >= tokenizer size, like the hub models (151936 > 151665)
MAX_NEW_TOKENS = 12

# Our Qwen-style chat template. The Qwen2.5-VL checkpoint gets the Qwen logic (with add_vision_id);
# the Qwen2-VL one a variant that calls Python string methods, so a renderer must support them.
TEMPLATE_QWEN25 = (
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}"
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    "<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n"
    "{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}"
    "{% if add_vision_id %}Picture {{ image_count.value }}: {% endif %}"
    "<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}"
    "{% set video_count.value = video_count.value + 1 %}"
    "{% if add_vision_id %}Video {{ video_count.value }}: {% endif %}"
    "<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}"
    "{% endfor %}<|im_end|>\n{% endif %}{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)
TEMPLATE_QWEN2 = """{%- if messages[0]['role'] != 'system' %}
{{- '<|im_start|>system\\nYou are a helpful driving assistant.<|im_end|>\\n' }}
{%- endif %}
{%- for message in messages %}
    {{- '<|im_start|>' + message['role'] + '\\n' }}
    {%- if message['content'] is string %}
        {{- message['content'].strip() }}
    {%- else %}
        {%- for content in message['content'] %}
            {%- if content['type'] == 'image' %}
                {{- '<|vision_start|><|image_pad|><|vision_end|>' }}
            {%- elif content['type'] == 'text' %}
                {{- content['text'].strip() }}
            {%- endif %}
        {%- endfor %}
    {%- endif %}
    {{- '<|im_end|>\\n' }}
{%- endfor %}
{%- if add_generation_prompt %}
    {{- '<|im_start|>assistant\\n' }}
{%- endif %}
"""

DECODER_MODULES = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]


# --------------------------------------------------------------------------------------------------
# Tokenizer
# --------------------------------------------------------------------------------------------------
def training_corpus() -> list[str]:
    texts = []
    for path in sorted(glob.glob(str(DATA / "openlka-failure-sample/**/annotation.json"), recursive=True)):
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
        items = data if isinstance(data, list) else [data]
        for item in items:
            texts.extend(v for v in item.values() if isinstance(v, str))
    texts.append(CAN_TEXT)
    # The answers start with "Yes" or "No": make them frequent enough to be single tokens.
    texts.extend(["Yes. The lane markings are faded.", "No."] * 2000)
    return texts


def build_tokenizer() -> Tokenizer:
    tok = Tokenizer(models.BPE())
    tok.normalizer = normalizers.NFC()
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split(
                Regex(
                    r"""(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?\p{L}+|\p{N}| ?[^\s\p{L}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+"""
                ),
                behavior="isolated",
            ),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=BPE_VOCAB,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(training_corpus(), trainer=trainer)
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in SPECIAL_TOKENS])
    for word in ["Yes", "No"]:
        ids = tok.encode(word, add_special_tokens=False).ids
        assert len(ids) == 1, f"{word!r} is not a single token: {ids}"
    assert tok.get_vocab_size() <= MODEL_VOCAB
    return tok


def hf_tokenizer(tok: Tokenizer) -> Qwen2Tokenizer:
    t = Qwen2Tokenizer(
        tokenizer_object=tok,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        unk_token=None,
        model_max_length=4096,
        clean_up_tokenization_spaces=False,
    )
    return t


def token_ids(tok: Tokenizer) -> dict[str, int]:
    return {t: tok.token_to_id(t) for t in SPECIAL_TOKENS}


# --------------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------------
def randomise(model: torch.nn.Module, seed: int) -> None:
    """Every parameter random, norm weights around 1, so a missing bias or norm shows.

    The decoder gets a larger spread than the vision tower: with small weights a tiny random decoder
    just repeats one token, which would make greedy-token parity a weak check.
    """
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            std = 0.1 if "visual" in name else 0.2
            p.copy_(torch.randn(p.shape, generator=g) * std)
            if re.search(r"(norm|ln_q)[^.]*\.weight$", name) or name.endswith("norm.weight"):
                p.add_(1.0)


def text_kwargs(ids: dict[str, int], tie: bool) -> dict:
    return dict(
        vocab_size=MODEL_VOCAB,
        hidden_size=64,
        intermediate_size=96,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        rms_norm_eps=1e-6,
        rope_theta=1e6,
        max_position_embeddings=4096,
        tie_word_embeddings=tie,
        hidden_act="silu",
        rope_scaling={"type": "mrope", "mrope_section": [2, 3, 3]},
        bos_token_id=ids["<|endoftext|>"],
        eos_token_id=ids["<|im_end|>"],
        pad_token_id=ids["<|endoftext|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        vision_token_id=ids["<|vision_pad|>"],
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
    )


def build_qwen25(ids: dict[str, int], seed: int):
    cfg = Qwen2_5_VLConfig(
        **text_kwargs(ids, tie=True),
        vision_config=dict(
            depth=4,
            hidden_size=32,
            intermediate_size=48,
            num_heads=4,
            out_hidden_size=64,
            patch_size=14,
            spatial_merge_size=2,
            temporal_patch_size=2,
            window_size=56,
            fullatt_block_indexes=[1, 3],
            hidden_act="silu",
            in_channels=3,
            tokens_per_second=2,
        ),
        attn_implementation="eager",
    )
    model = Qwen2_5_VLForConditionalGeneration(cfg).eval().float()
    randomise(model, seed)
    return model


def build_qwen2(ids: dict[str, int], seed: int):
    cfg = Qwen2VLConfig(
        **text_kwargs(ids, tie=False),
        vision_config=dict(
            depth=3,
            embed_dim=32,
            hidden_size=64,
            mlp_ratio=4,
            num_heads=4,
            patch_size=14,
            spatial_merge_size=2,
            temporal_patch_size=2,
            hidden_act="quick_gelu",
            in_channels=3,
        ),
        attn_implementation="eager",
    )
    model = Qwen2VLForConditionalGeneration(cfg).eval().float()
    randomise(model, seed)
    return model


def hub_flat_config(model_dir: Path, ids: dict[str, int]) -> None:
    """Rewrite config.json the way the hub ships Qwen2.5-VL: text fields flat, rope_scaling."""
    cfg = json.loads((model_dir / "config.json").read_text())
    text = cfg.pop("text_config", {})
    flat = {k: v for k, v in cfg.items() if k not in ("rope_parameters",)}
    for k, v in text.items():
        if k in ("rope_parameters", "model_type", "architectures", "dtype", "output_hidden_states", "return_dict"):
            continue
        flat.setdefault(k, v)
    rope = text.get("rope_parameters") or cfg.get("rope_parameters") or {}
    flat["rope_theta"] = rope.get("rope_theta", 1e6)
    flat["rope_scaling"] = {"type": "mrope", "mrope_section": rope.get("mrope_section", [2, 3, 3])}
    flat["tie_word_embeddings"] = True
    for k in ["image_token_id", "video_token_id", "vision_start_token_id", "vision_end_token_id"]:
        flat[k] = ids[{"image_token_id": "<|image_pad|>", "video_token_id": "<|video_pad|>",
                       "vision_start_token_id": "<|vision_start|>", "vision_end_token_id": "<|vision_end|>"}[k]]
    (model_dir / "config.json").write_text(json.dumps(flat, indent=2, sort_keys=True) + "\n")


def nested_only_config(model_dir: Path) -> None:
    """Keep only the nested text_config (no duplicated flat text fields) and rope_parameters."""
    cfg = json.loads((model_dir / "config.json").read_text())
    text = cfg["text_config"]
    keep = {"architectures", "model_type", "text_config", "vision_config", "image_token_id", "video_token_id",
            "vision_start_token_id", "vision_end_token_id", "transformers_version", "dtype", "tie_word_embeddings"}
    out = {k: v for k, v in cfg.items() if k in keep}
    assert "rope_parameters" in text and "mrope_section" in text["rope_parameters"], text
    text["tie_word_embeddings"] = False
    out["tie_word_embeddings"] = False
    (model_dir / "config.json").write_text(json.dumps(out, indent=2, sort_keys=True) + "\n")


def to_new_layout(model_dir: Path) -> None:
    """Rename on-disk tensors to the in-memory transformers>=4.52 names, shard by shard."""

    def rename(k: str) -> str:
        if k.startswith("visual."):
            return "model." + k
        if k.startswith("model.") and not k.startswith(("model.language_model.", "model.visual.")):
            return "model.language_model." + k[len("model."):]
        return k

    index_path = model_dir / "model.safetensors.index.json"
    index = json.loads(index_path.read_text())
    for shard in sorted(set(index["weight_map"].values())):
        tensors = load_pt(str(model_dir / shard))
        save_pt({rename(k): v.contiguous() for k, v in tensors.items()}, str(model_dir / shard),
                metadata={"format": "pt"})
    index["weight_map"] = {rename(k): v for k, v in sorted(index["weight_map"].items())}
    index_path.write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")


def write_generation_config(model_dir: Path, ids: dict[str, int]) -> None:
    gen = {
        "bos_token_id": ids["<|endoftext|>"],
        "eos_token_id": [ids["<|im_end|>"], ids["<|endoftext|>"]],
        "pad_token_id": ids["<|endoftext|>"],
        "do_sample": False,
        "transformers_version": transformers.__version__,
    }
    (model_dir / "generation_config.json").write_text(json.dumps(gen, indent=2) + "\n")


def write_tokenizer_and_processor(model_dir: Path, tok: Tokenizer, preprocessor: dict, template: str,
                                  template_file: str) -> None:
    hf_tok = hf_tokenizer(tok)
    hf_tok.save_pretrained(str(model_dir))
    # Overwrite with the exact tokenizers-library serialisation we built.
    tok.save(str(model_dir / "tokenizer.json"))
    (model_dir / "preprocessor_config.json").write_text(json.dumps(preprocessor, indent=2) + "\n")
    for stale in ["chat_template.jinja", "chat_template.json"]:
        (model_dir / stale).unlink(missing_ok=True)
    if template_file == "chat_template.json":
        (model_dir / template_file).write_text(json.dumps({"chat_template": template}, indent=2) + "\n")
    else:
        (model_dir / template_file).write_text(template)
    tc = json.loads((model_dir / "tokenizer_config.json").read_text())
    assert "chat_template" not in tc


def load_processor(model_dir: Path, processor_cls):
    """The processor a user gets from the checkpoint directory, with the PIL image backend."""
    image_processor = Qwen2VLImageProcessorPil.from_pretrained(str(model_dir))
    tokenizer = Qwen2Tokenizer.from_pretrained(str(model_dir))
    template_json = model_dir / "chat_template.json"
    if template_json.exists():
        template = json.loads(template_json.read_text())["chat_template"]
    else:
        template = (model_dir / "chat_template.jinja").read_text()

    class ImageTextProcessor(processor_cls):
        # Video support needs torchvision, which the image path does not: skip only that check.
        def check_argument_for_proper_class(self, argument_name, argument):
            if argument_name == "video_processor" and argument is None:
                return None
            return super().check_argument_for_proper_class(argument_name, argument)

    return ImageTextProcessor(image_processor=image_processor, tokenizer=tokenizer, video_processor=None,
                              chat_template=template)


# --------------------------------------------------------------------------------------------------
# LoRA
# --------------------------------------------------------------------------------------------------
def write_adapter(model, adapter_dir: Path, seed: int, rslora: bool, regex_targets: bool) -> None:
    targets = (
        r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)"
        if regex_targets
        else list(DECODER_MODULES)
    )
    cfg = LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0, target_modules=targets, use_rslora=rslora,
                     bias="none", task_type="CAUSAL_LM")
    peft_model = get_peft_model(model, cfg)
    g = torch.Generator().manual_seed(seed)
    n = 0
    with torch.no_grad():
        for name, p in peft_model.named_parameters():
            if "lora_" in name:
                assert "visual" not in name, name
                p.copy_(torch.randn(p.shape, generator=g) * 0.1)
                n += 1
    assert n == 2 * 2 * len(DECODER_MODULES), n  # A and B, 2 layers, 7 modules
    peft_model.save_pretrained(str(adapter_dir))
    # Name the base model relative to the fixture directory, not by this machine's path.
    cfg_path = adapter_dir / "adapter_config.json"
    adapter_cfg = json.loads(cfg_path.read_text())
    adapter_cfg["base_model_name_or_path"] = adapter_dir.name.removesuffix("_lora")
    if isinstance(adapter_cfg["target_modules"], list):  # PEFT keeps a set: make the file reproducible
        adapter_cfg["target_modules"] = sorted(adapter_cfg["target_modules"])
    cfg_path.write_text(json.dumps(adapter_cfg, indent=2, sort_keys=True) + "\n")
    # Leave the base model untouched for the caller.
    peft_model.unload()
    for f in adapter_dir.glob("README.md"):
        f.unlink()


# --------------------------------------------------------------------------------------------------
# Reference outputs
# --------------------------------------------------------------------------------------------------
def load_images() -> dict[str, Image.Image]:
    out = {}
    for name, rel in IMAGES.items():
        out[name] = Image.open(REPO / rel)
        out[name].load()
    return out


def image_fixtures(proc, images) -> dict[str, np.ndarray]:
    ip = proc.image_processor
    tensors = {}
    for name, img in images.items():
        bf = ip(images=[img], return_tensors="np")
        tensors[f"{name}.pixel_values"] = np.ascontiguousarray(bf["pixel_values"].astype(np.float32))
        tensors[f"{name}.image_grid_thw"] = bf["image_grid_thw"][0].astype(np.int64)
        # The uint8 image after PIL's bicubic resize, for a one-grey-level comparison.
        _, gh, gw = bf["image_grid_thw"][0]
        h, w = int(gh) * ip.patch_size, int(gw) * ip.patch_size
        rgb = Image.fromarray(ip.convert_to_rgb(img))  # alpha composited onto white (transformers 5)
        resized = np.asarray(rgb.resize((w, h), resample=Image.BICUBIC), dtype=np.uint8)
        tensors[f"{name}.resized_u8"] = np.ascontiguousarray(resized)
        # Check the processor really did that: normalise our resized image and compare.
        mean = np.array(ip.image_mean, dtype=np.float32)
        std = np.array(ip.image_std, dtype=np.float32)
        x = ((resized.astype(np.float64) * (1 / 255)).astype(np.float32) - mean) / std
        x = x.transpose(2, 0, 1)
        m, p = ip.merge_size, ip.patch_size
        c = x.reshape(3, h // p // m, m, p, w // p // m, m, p).transpose(1, 4, 2, 5, 0, 3, 6)
        c = np.broadcast_to(c[:, :, :, :, :, None], (*c.shape[:5], 2, p, p)).reshape(-1, 3 * 2 * p * p)
        assert np.array_equal(c, tensors[f"{name}.pixel_values"]), name
    return tensors


def conversation(row: dict) -> list[dict]:
    content = [{"type": "image"} for _ in row["images"]] + [{"type": "text", "text": row["text"]}]
    return [{"role": "user", "content": content}]


def encode_row(proc, row: dict, images):
    rendered = proc.apply_chat_template(conversation(row), add_generation_prompt=True, tokenize=False)
    imgs = [images[n] for n in row["images"]]
    inputs = proc(text=[rendered], images=imgs, return_tensors="pt")
    return rendered, inputs


def run_row(model, proc, inputs, ids):
    m = model.get_base_model() if isinstance(model, PeftModel) else model
    inner = m.model
    image_token = ids["<|image_pad|>"]
    mm = inputs["mm_token_type_ids"]
    assert torch.equal(mm, (inputs["input_ids"] == image_token).int()), "unexpected mm_token_type_ids"
    with torch.no_grad():
        position_ids, rope_deltas = inner.get_rope_index(
            inputs["input_ids"], mm_token_type_ids=mm, image_grid_thw=inputs["image_grid_thw"],
            attention_mask=inputs["attention_mask"])
        feats = inner.get_image_features(inputs["pixel_values"], inputs["image_grid_thw"])
        image_embeds = torch.cat(list(feats.pooler_output), dim=0)
        inner.rope_deltas = None
        out = model(**inputs)
        last_logits = out.logits[0, -1].float()
        inner.rope_deltas = None
        gen = model.generate(**inputs, do_sample=False, max_new_tokens=MAX_NEW_TOKENS,
                             output_scores=True, return_dict_in_generate=True)
        inner.rope_deltas = None
    prompt_len = inputs["input_ids"].shape[1]
    new = gen.sequences[0, prompt_len:]
    step_logits = torch.stack([s[0] for s in gen.scores]).float()
    return dict(position_ids=position_ids[:, 0], rope_deltas=rope_deltas[0], image_embeds=image_embeds,
                last_logits=last_logits, generated_ids=new, step_logits=step_logits)


def yes_probability(logits: torch.Tensor, yes: int, no: int) -> float:
    lp = torch.log_softmax(logits.double(), dim=-1)
    return float(torch.sigmoid(lp[yes] - lp[no]))


def min_margin(step_logits: torch.Tensor, n_steps: int) -> float:
    top2 = torch.topk(step_logits[:n_steps], 2, dim=-1).values
    return float((top2[:, 0] - top2[:, 1]).min())


def padded_batch(model, proc, rows, images):
    proc.tokenizer.padding_side = "left"
    rendered = [proc.apply_chat_template(conversation(r), add_generation_prompt=True, tokenize=False) for r in rows]
    imgs = [[images[n] for n in r["images"]] for r in rows]
    inputs = proc(text=rendered, images=imgs, padding=True, return_tensors="pt")
    m = model.get_base_model() if isinstance(model, PeftModel) else model
    with torch.no_grad():
        m.model.rope_deltas = None
        out = model(**inputs)
        m.model.rope_deltas = None
        gen = model.generate(**inputs, do_sample=False, max_new_tokens=MAX_NEW_TOKENS)
        m.model.rope_deltas = None
    return inputs, out.logits[:, -1].float(), gen[:, inputs["input_ids"].shape[1]:]


def stop_index(ids: list[int], eos: list[int]) -> int | None:
    for i, t in enumerate(ids):
        if t in eos:
            return i
    return None


def write_expected(name: str, model, proc, tok: Tokenizer, images, variant: str, ids) -> dict:
    out_dir = OUT / "expected" / name / variant
    out_dir.mkdir(parents=True, exist_ok=True)
    eos = [ids["<|im_end|>"], ids["<|endoftext|>"]]
    yes, no = tok.token_to_id("Yes"), tok.token_to_id("No")
    summary = {}
    for case, rows in CASES.items():
        tensors, meta_rows = {}, []
        for r, row in enumerate(rows):
            rendered, inputs = encode_row(proc, row, images)
            res = run_row(model, proc, inputs, ids)
            gen_ids = res["generated_ids"].tolist()
            stop = stop_index(gen_ids, eos)
            n_steps = len(gen_ids)
            margin = min_margin(res["step_logits"], n_steps)
            tensors[f"{r}.input_ids"] = inputs["input_ids"][0].numpy().astype(np.int64)
            tensors[f"{r}.image_grid_thw"] = inputs["image_grid_thw"].numpy().astype(np.int64)
            tensors[f"{r}.position_ids"] = res["position_ids"].numpy().astype(np.int64)
            tensors[f"{r}.rope_deltas"] = res["rope_deltas"].numpy().astype(np.int64).reshape(1)
            tensors[f"{r}.image_embeds"] = res["image_embeds"].numpy().astype(np.float32)
            tensors[f"{r}.last_logits"] = res["last_logits"].numpy().astype(np.float32)
            tensors[f"{r}.generated_ids"] = np.array(gen_ids, dtype=np.int64)
            tensors[f"{r}.step_logits"] = res["step_logits"].numpy().astype(np.float32)
            n_img_tokens = [int(g.prod()) // 4 for g in inputs["image_grid_thw"]]
            assert int((inputs["input_ids"] == ids["<|image_pad|>"]).sum()) == sum(n_img_tokens)
            meta_rows.append({
                "images": row["images"],
                "text": row["text"],
                "rendered": rendered,
                "prompt_tokens": int(inputs["input_ids"].shape[1]),
                "num_image_tokens": n_img_tokens,
                "generated_ids": gen_ids,
                "generated_text": proc.tokenizer.decode(gen_ids, skip_special_tokens=True),
                "stopped_on_eos_at": stop,
                "yes_probability": yes_probability(res["last_logits"], yes, no),
                "min_top2_logit_margin": margin,
            })
        meta = {"rows": meta_rows, "max_new_tokens": MAX_NEW_TOKENS}
        if len(rows) > 1:
            pinputs, plogits, pgen = padded_batch(model, proc, rows, images)
            tensors["padded.input_ids"] = pinputs["input_ids"].numpy().astype(np.int64)
            tensors["padded.attention_mask"] = pinputs["attention_mask"].numpy().astype(np.int64)
            tensors["padded.last_logits"] = plogits.numpy().astype(np.float32)
            tensors["padded.generated_ids"] = pgen.numpy().astype(np.int64)
            diffs = [float((plogits[r] - torch.from_numpy(tensors[f"{r}.last_logits"])).abs().max())
                     for r in range(len(rows))]
            meta["padded"] = {
                "padding_side": "left",
                "last_logits_max_abs_diff_vs_alone": diffs,
                "generated_ids": pgen.tolist(),
            }
        save_np(tensors, str(out_dir / f"{case}.safetensors"))
        (out_dir / f"{case}.json").write_text(json.dumps(meta, indent=2) + "\n")
        summary[case] = meta
    return summary


# --------------------------------------------------------------------------------------------------
def state_dicts_equal(a, b) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys(), set(sa) ^ set(sb)
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def make_synthetic(path: Path) -> None:
    """84x140 (h x w): smooth gradients plus a few lane-like stripes; 6x10 patches, partial windows."""
    h, w = 84, 140
    y, x = np.mgrid[0:h, 0:w]
    r = (x * 255 / (w - 1)).astype(np.uint8)
    g = (y * 255 / (h - 1)).astype(np.uint8)
    b = ((x + y) * 7 % 256).astype(np.uint8)
    img = np.stack([r, g, b], -1)
    for x0 in (30, 70, 110):
        img[:, x0:x0 + 3] = 255
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(img, "RGB").save(path, optimize=True)


def make_alpha(path: Path) -> None:
    """70x142 (h x w) RGBA: colour gradients under an alpha ramp with fully transparent and fully
    opaque bands."""
    h, w = 70, 142
    y, x = np.mgrid[0:h, 0:w]
    r = (255 - x * 255 // (w - 1)).astype(np.uint8)
    g = (y * 255 // (h - 1)).astype(np.uint8)
    b = ((x * 3 + y * 5) % 256).astype(np.uint8)
    a = np.clip((x - 10) * 2, 0, 255).astype(np.uint8)
    a[:, -12:] = 255
    a[::7, :] = 0
    Image.fromarray(np.stack([r, g, b, a], -1), "RGBA").save(path, optimize=True)


def build_checkpoint(kind: str, tok: Tokenizer, ids: dict[str, int], seed: int):
    if kind == "qwen2_5_vl_tiny":
        model = build_qwen25(ids, seed)
        model_cls, proc_cls = Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor
    else:
        model = build_qwen2(ids, seed)
        model_cls, proc_cls = Qwen2VLForConditionalGeneration, Qwen2VLProcessor
    d = OUT / kind
    shutil.rmtree(d, ignore_errors=True)
    if kind == "qwen2_5_vl_tiny":
        # Legacy hub layout: one file, `model.`/`visual.` names, flat config, tied head.
        model.save_pretrained(str(d), safe_serialization=True)
        hub_flat_config(d, ids)
        preprocessor = {
            "image_processor_type": "Qwen2VLImageProcessor",
            "processor_class": "Qwen2_5_VLProcessor",
            "do_convert_rgb": True, "do_normalize": True, "do_rescale": True, "do_resize": True,
            "image_mean": [0.48145466, 0.4578275, 0.40821073],
            "image_std": [0.26862954, 0.26130258, 0.27577711],
            "min_pixels": 3136, "max_pixels": 25088,
            "merge_size": 2, "patch_size": 14, "temporal_patch_size": 2,
            "resample": 3, "rescale_factor": 0.00392156862745098,
        }
        write_tokenizer_and_processor(d, tok, preprocessor, TEMPLATE_QWEN25, "chat_template.json")
    else:
        # New layout: sharded, `model.language_model.`/`model.visual.` names, nested text_config, untied.
        model.save_pretrained(str(d), safe_serialization=True, max_shard_size="150KB")
        assert (d / "model.safetensors.index.json").exists()
        to_new_layout(d)
        nested_only_config(d)
        preprocessor = {
            "image_processor_type": "Qwen2VLImageProcessor",
            "processor_class": "Qwen2VLProcessor",
            "size": {"shortest_edge": 3136, "longest_edge": 37632},
            "merge_size": 2, "patch_size": 14, "temporal_patch_size": 2,
        }
        write_tokenizer_and_processor(d, tok, preprocessor, TEMPLATE_QWEN2, "chat_template.jinja")
    write_generation_config(d, ids)
    # What a user loads from disk must be the model we built, bit for bit.
    loaded = model_cls.from_pretrained(str(d), attn_implementation="eager", dtype=torch.float32).eval()
    state_dicts_equal(model, loaded)
    for field in ["hidden_size", "num_attention_heads", "num_key_value_heads", "rms_norm_eps", "vocab_size",
                  "rope_parameters"]:
        want, got = getattr(model.config.text_config, field), getattr(loaded.config.text_config, field)
        assert want == got, (kind, field, want, got)
    va, vb = (dict(c.vision_config.to_dict(), dtype=None) for c in (model.config, loaded.config))
    assert va == vb, (kind, {k: (va.get(k), vb.get(k)) for k in set(va) | set(vb) if va.get(k) != vb.get(k)})
    assert model.config.tie_word_embeddings == loaded.config.tie_word_embeddings == (kind == "qwen2_5_vl_tiny")
    proc = load_processor(d, proc_cls)
    return loaded, model_cls, proc


# (h, w) from 84x140: down, up, one axis each, then sizes for which Pillow 13 runs the vertical
# pass first (height shrinks by more than twice the width: 54 > 4, and a wider, shorter image).
RESIZE_CHECKS = [(50, 90), (130, 200), (84, 61), (23, 140), (30, 138), (60, 150), (41, 120)]


def write_resize_checks(img: Image.Image) -> None:
    """PIL bicubic on the lossless synthetic PNG: a bit-exact check of a resampler, free of any
    JPEG-decoder differences."""
    rgb = img.convert("RGB")
    tensors = {f"{h}x{w}": np.ascontiguousarray(np.asarray(rgb.resize((w, h), resample=Image.BICUBIC)))
               for h, w in RESIZE_CHECKS}
    save_np(tensors, str(OUT / "expected" / "resize_checks.safetensors"))


def write_decoded_jpegs(images) -> None:
    """PIL's (libjpeg-turbo's) decode of the JPEG inputs, stored lossless: JPEG decoders differ by
    a level or two, so the resize/normalise parity is checked from these exact pixels."""
    out = OUT / "expected" / "decoded"
    out.mkdir(parents=True, exist_ok=True)
    for name, path in IMAGES.items():
        if path.endswith(".jpg"):
            images[name].convert("RGB").save(out / f"{name}.png", optimize=True)


def make_attempt(kind, tok, ids, images, seed, rslora, regex) -> dict:
    model, model_cls, proc = build_checkpoint(kind, tok, ids, seed)
    img_t = image_fixtures(proc, images)
    base = write_expected(kind, model, proc, tok, images, "base", ids)
    adapter_dir = OUT / f"{kind}_lora"
    shutil.rmtree(adapter_dir, ignore_errors=True)
    write_adapter(model, adapter_dir, seed + 7, rslora, regex)
    base_model = model_cls.from_pretrained(str(OUT / kind), attn_implementation="eager", dtype=torch.float32).eval()
    lora_model = PeftModel.from_pretrained(base_model, str(adapter_dir)).eval()
    lora = write_expected(kind, lora_model, proc, tok, images, "lora", ids)
    rows = [row for s in (base, lora) for c in s.values() for row in c["rows"]]
    margin = min(row["min_top2_logit_margin"] for row in rows)
    bad_tokens = {ids["<|image_pad|>"], ids["<|video_pad|>"], ids["<|vision_start|>"]}
    no_vision_tokens = all(not (set(row["generated_ids"]) & bad_tokens) for row in rows)
    # Degenerate repetition of one token would make token parity a weak check.
    varied = all(len(set(row["generated_ids"])) >= 3 for row in rows)
    stops = any(row["stopped_on_eos_at"] is not None for row in rows)
    return dict(base=base, lora=lora, img_t=img_t, adapter_dir=adapter_dir, margin=margin,
                usable=margin > 1e-3 and no_vision_tokens and varied, stops_on_eos=stops)


def main() -> None:
    torch.manual_seed(0)
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    os.chdir(REPO)  # image paths are relative to the repository root
    make_synthetic(REPO / IMAGES["synthetic"])
    make_alpha(REPO / IMAGES["alpha"])
    tok = build_tokenizer()
    ids = token_ids(tok)
    images = load_images()
    versions = {"python": sys.version.split()[0], "torch": torch.__version__,
                "transformers": transformers.__version__, "peft": peft.__version__,
                "tokenizers": tokenizers.__version__, "numpy": np.__version__,
                "pillow": Image.__version__, "image_processor_backend": "Qwen2VLImageProcessorPil (PIL)"}
    manifest = {"versions": versions, "images": IMAGES, "cases": CASES,
                "special_token_ids": ids, "yes_id": tok.token_to_id("Yes"), "no_id": tok.token_to_id("No"),
                "checkpoints": {}}
    shutil.rmtree(OUT / "expected", ignore_errors=True)
    for kind, seed, rslora, regex in [("qwen2_5_vl_tiny", 25, True, True), ("qwen2_vl_tiny", 2, False, False)]:
        # Choose the seed so that greedy decoding is well separated (top-2 gap) at every step:
        # a random model can produce near-ties that would make exact token parity fragile. Prefer
        # a seed where some prompt stops early on eos, so the fixtures exercise the stop rule.
        chosen = None
        for attempt in range(40):
            result = make_attempt(kind, tok, ids, images, seed + 1000 * attempt, rslora, regex)
            if result["usable"] and chosen is None:
                chosen = attempt
            if result["usable"] and result["stops_on_eos"]:
                chosen = attempt
                break
            print(f"{kind}: seed attempt {attempt}: usable={result['usable']} "
                  f"eos={result['stops_on_eos']} margin={result['margin']:.2e}", flush=True)
        if chosen is None:
            raise SystemExit(f"{kind}: no seed with well separated greedy tokens")
        if chosen != attempt:
            result = make_attempt(kind, tok, ids, images, seed + 1000 * chosen, rslora, regex)
        attempt = chosen
        base, lora, img_t, adapter_dir, margins = (
            result["base"], result["lora"], result["img_t"], result["adapter_dir"], [result["margin"]])
        save_np(img_t, str(OUT / "expected" / kind / "images.safetensors"))
        # Sanity: the adapter changes the outputs, and image placeholders expanded as expected.
        for case in CASES:
            for rb, rl in zip(base[case]["rows"], lora[case]["rows"]):
                assert rb["generated_ids"] != rl["generated_ids"] or abs(rb["yes_probability"] - rl["yes_probability"]) > 1e-4
        a = base["a_lkalert"]["rows"][0]["num_image_tokens"]
        grids = [img_t[f"{n}.image_grid_thw"] for n in CASES["a_lkalert"][0]["images"]]
        assert a == [int(np.prod(g)) // 4 for g in grids], (a, grids)
        lora_cfg = json.loads((adapter_dir / "adapter_config.json").read_text())
        manifest["checkpoints"][kind] = {
            "seed": seed + 1000 * attempt,
            "lora": {"dir": f"{kind}_lora", "r": lora_cfg["r"], "lora_alpha": lora_cfg["lora_alpha"],
                     "use_rslora": lora_cfg["use_rslora"], "target_modules": lora_cfg["target_modules"]},
            "min_top2_logit_margin": min(margins),
            "cases": {v: {c: [{"prompt_tokens": r["prompt_tokens"], "generated_ids": r["generated_ids"],
                               "stopped_on_eos_at": r["stopped_on_eos_at"],
                               "yes_probability": r["yes_probability"]} for r in m["rows"]]
                          for c, m in s.items()} for v, s in (("base", base), ("lora", lora))},
        }
        print(kind, json.dumps(manifest["checkpoints"][kind]["cases"]["base"]["a_lkalert"]), flush=True)
    write_resize_checks(images["synthetic"])
    write_decoded_jpegs(images)
    (OUT / "expected" / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    total = sum(f.stat().st_size for f in OUT.rglob("*") if f.is_file())
    print(f"fixtures: {total / 1e6:.2f} MB in {OUT.relative_to(REPO)}")


if __name__ == "__main__":
    main()
