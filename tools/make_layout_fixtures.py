#!/usr/bin/env python3
"""Record the checkpoint layout that transformers 5 writes for the tiny VLM fixtures.

For each of tests/fixtures/vlm/qwen2_vl_tiny/ and tests/fixtures/vlm/qwen2_5_vl_tiny/ this script

1. loads `AutoProcessor.from_pretrained(dir)` and `AutoTokenizer.from_pretrained(dir)` with the
   installed transformers (the reference is 5.27.1),
2. calls the real `tokenizer.save_pretrained(tmp)` and `processor.save_pretrained(tmp)`, each into its
   own empty directory, and then both into one directory in the order LLaMA-Factory's export uses
   (tokenizer first, then processor), and checks the combined result is exactly the processor's save,
3. copies only the small non-weight files the processor save wrote into
   tests/fixtures/vlm/layouts/transformers5/<checkpoint>/ (`tokenizer.json` only when it differs from
   the source checkpoint's), and writes `expected.json` there: which files each save wrote, which of
   them equal the source files (and, key by key, how the JSON ones differ), the effective image-processor settings and the rendered chat
   template for a fixed conversation,
4. verifies the layout: a directory made of the source weights, config.json,
   generation_config.json, tokenizer.json (the layout's when copied, else the source's) and ONLY the
   layout files (no preprocessor_config.json, no chat_template.json) must give, through
   AutoProcessor, the same image-processor settings, the same rendered chat template, the same
   input_ids / pixel_values / image_grid_thw, and the model must load from it to the same weights.
   The result goes into expected.json ("verification").

Run from the repository root (no network, CPU only, a few seconds):

    python tools/make_layout_fixtures.py

Packages: those of tools/requirements-vlm.txt plus torchvision (0.29.2 was used with torch 2.15.0):
in transformers 5 `AutoProcessor` for Qwen2-VL / Qwen2.5-VL builds a `Qwen2VLVideoProcessor`, which
requires torchvision, and the image processor then defaults to the torchvision backend
(`Qwen2VLImageProcessor`); only the settings matter here, not the backend. The output is
deterministic: JSON is written with sorted keys, no temporary path is recorded (checked).
"""

from __future__ import annotations

import filecmp
import json
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import tokenizers
import torch
import torchvision
import transformers
from PIL import Image
from transformers import AutoModelForImageTextToText, AutoProcessor, AutoTokenizer

REPO = Path(__file__).resolve().parent.parent
VLM = REPO / "tests" / "fixtures" / "vlm"
OUT = VLM / "layouts" / "transformers5"
CHECKPOINTS = ["qwen2_vl_tiny", "qwen2_5_vl_tiny"]
IMAGE = VLM / "images" / "synthetic_84x140.png"
WEIGHT_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth", ".gguf")
# Files of the source checkpoint that are not part of the processor/tokenizer layout.
MODEL_FILES = ("config.json", "generation_config.json")
# The image-processor settings a Rust loader has to read.
IMAGE_FIELDS = ["size", "min_pixels", "max_pixels", "patch_size", "merge_size", "temporal_patch_size",
                "image_mean", "image_std", "resample", "rescale_factor", "do_resize", "do_rescale",
                "do_normalize", "do_convert_rgb"]
VERSIONS = {"python": sys.version.split()[0], "transformers": transformers.__version__,
            "tokenizers": tokenizers.__version__, "torch": torch.__version__.split("+")[0],
            "torchvision": torchvision.__version__.split("+")[0], "numpy": np.__version__,
            "pillow": Image.__version__}
CONVERSATION = [
    {"role": "user", "content": [
        {"type": "image"}, {"type": "image"},
        {"type": "text", "text": "  Two views of the lane. Will lane keeping assist fail? \n"},
    ]},
]


def listing(d: Path) -> list[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*") if p.is_file())


def image_settings(proc) -> dict:
    ip = proc.image_processor
    out = {}
    for k in IMAGE_FIELDS:
        v = getattr(ip, k, None)
        if hasattr(v, "to_dict"):
            v = v.to_dict()
        elif hasattr(v, "__dict__") and not isinstance(v, (int, float, str, list, dict)):
            v = {a: b for a, b in vars(v).items() if b is not None}
        if isinstance(v, dict):
            v = {a: b for a, b in v.items() if b is not None}
        if isinstance(v, tuple):
            v = list(v)
        if hasattr(v, "value") and not isinstance(v, (int, float)):  # enum
            v = int(v.value)
        elif isinstance(v, int) and not isinstance(v, bool):
            v = int(v)
        if v is not None:  # transformers 5 folds min_pixels/max_pixels into size: no attribute left
            out[k] = v
    out["class"] = type(ip).__name__
    return out


def rendered(proc) -> dict:
    r = {
        "add_generation_prompt": proc.apply_chat_template(CONVERSATION, add_generation_prompt=True, tokenize=False),
        "no_generation_prompt": proc.apply_chat_template(CONVERSATION, add_generation_prompt=False, tokenize=False),
    }
    return r


def encode(proc, text: str):
    img = Image.open(IMAGE).convert("RGB")
    bf = proc(text=[text], images=[img, img], return_tensors="pt")
    return {k: bf[k] for k in ("input_ids", "attention_mask", "pixel_values", "image_grid_thw")}


def json_diff(src: Path, new: Path) -> dict:
    """Top-level (and model.*) keys whose values differ between two JSON files (source vs saved)."""
    a, b = json.loads(src.read_text()), json.loads(new.read_text())
    diff = {}
    for k in sorted(set(a) | set(b)):
        if k == "model" and isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
            for mk in sorted(set(a[k]) | set(b[k])):
                if a[k].get(mk) != b[k].get(mk):
                    diff[f"model.{mk}"] = {"source": a[k].get(mk), "saved": b[k].get(mk)}
        elif a.get(k) != b.get(k):
            diff[k] = {"source": a.get(k), "saved": b.get(k)}
    for v in diff.values():  # keep the record small: vocab/merges are never expected to differ
        for side in ("source", "saved"):
            if isinstance(v[side], (dict, list)) and len(json.dumps(v[side])) > 400:
                v[side] = f"<{type(v[side]).__name__} of {len(v[side])}>"
    return diff


def make_one(name: str, tmp: Path) -> dict:
    src = VLM / name
    proc = AutoProcessor.from_pretrained(str(src))
    tok = AutoTokenizer.from_pretrained(str(src))

    # Each save alone, then the LLaMA-Factory export order (tokenizer, then processor) into one dir.
    d_proc, d_tok, d_both = tmp / name / "processor", tmp / name / "tokenizer", tmp / name / "both"
    ret_proc = proc.save_pretrained(str(d_proc))
    ret_tok = tok.save_pretrained(str(d_tok))
    tok.save_pretrained(str(d_both))
    proc.save_pretrained(str(d_both))
    files_proc, files_tok, files_both = listing(d_proc), listing(d_tok), listing(d_both)
    assert files_both == sorted(set(files_proc) | set(files_tok)), (files_both, files_proc, files_tok)
    for f in files_both:  # the processor's files win where both wrote the same name
        if f in files_proc:
            assert filecmp.cmp(d_both / f, d_proc / f, shallow=False), f
    assert set(files_tok) <= set(files_proc), "tokenizer.save_pretrained wrote a file the processor save did not"
    weights = [f for f in files_proc if f.endswith(WEIGHT_SUFFIXES)]
    assert not weights, weights

    identical = {f: filecmp.cmp(src / f, d_proc / f, shallow=False) for f in files_proc if (src / f).is_file()}
    copied, skipped = [], {}
    dst = OUT / name
    shutil.rmtree(dst, ignore_errors=True)
    dst.mkdir(parents=True)
    for f in files_proc:
        if f == "tokenizer.json" and identical.get(f):
            skipped[f] = "identical to the source checkpoint's tokenizer.json"
            continue
        (dst / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(d_proc / f, dst / f)
        copied.append(f)
    for f in copied:  # nothing machine-specific may end up in the repository
        text = (dst / f).read_text(encoding="utf-8")
        assert str(tmp) not in text and str(REPO) not in text, (f, "contains a local path")

    diffs = {f: json_diff(src / f, d_proc / f) for f, same in identical.items() if not same and f.endswith(".json")}
    result = {
        "source": f"tests/fixtures/vlm/{name}",
        "source_files": sorted(f for f in listing(src) if not f.endswith(WEIGHT_SUFFIXES) and not f.endswith(".index.json")),
        "loaded": {"processor": type(proc).__name__, "image_processor": type(proc.image_processor).__name__,
                   "video_processor": type(proc.video_processor).__name__, "tokenizer": type(tok).__name__},
        "processor_save_pretrained": {
            "returned": [Path(p).name for p in ret_proc],
            "wrote": files_proc,
        },
        "tokenizer_save_pretrained": {
            "returned": sorted(Path(p).name for p in ret_tok),
            "wrote": files_tok,
        },
        "tokenizer_then_processor_same_dir": {
            "wrote": files_both,
            "equals_processor_save": True,
        },
        "not_written": sorted(f for f in ["preprocessor_config.json", "video_preprocessor_config.json",
                                          "chat_template.json", "special_tokens_map.json", "added_tokens.json",
                                          "vocab.json", "merges.txt", "additional_chat_templates"]
                              if f not in files_proc and not any(x.startswith(f + "/") for x in files_proc)),
        "identical_to_source": identical,
        "copied": copied,
        "not_copied": skipped,
        "json_diff_vs_source": diffs,
    }
    result["verification"] = verify(name, src, dst, copied, proc, tmp)
    result["versions"] = VERSIONS
    (dst / "expected.json").write_text(json.dumps(result, indent=2, sort_keys=True, ensure_ascii=False) + "\n")
    return result


def verify(name: str, src: Path, layout: Path, copied: list[str], original_proc, tmp: Path) -> dict:
    d = tmp / name / "verify"
    d.mkdir(parents=True)
    for f in listing(src):
        if f.endswith(WEIGHT_SUFFIXES) or f.endswith(".index.json") or f in MODEL_FILES:
            shutil.copyfile(src / f, d / f)
    if "tokenizer.json" not in copied:
        shutil.copyfile(src / "tokenizer.json", d / "tokenizer.json")
    for f in copied:
        (d / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(layout / f, d / f)
    assert not (d / "preprocessor_config.json").exists() and not (d / "chat_template.json").exists()

    orig = original_proc
    new = AutoProcessor.from_pretrained(str(d))
    s_orig, s_new = image_settings(orig), image_settings(new)
    r_orig, r_new = rendered(orig), rendered(new)
    e_orig, e_new = encode(orig, r_orig["add_generation_prompt"]), encode(new, r_new["add_generation_prompt"])
    tensors_equal = {k: bool(torch.equal(e_orig[k], e_new[k])) for k in e_orig}
    tok_orig, tok_new = AutoTokenizer.from_pretrained(str(src)), AutoTokenizer.from_pretrained(str(d))
    ids_text = [tok_orig.encode(t) == tok_new.encode(t) for t in
                [r_orig["add_generation_prompt"], "Yes", "No", " lane departure left False \n\n x"]]

    m_orig = AutoModelForImageTextToText.from_pretrained(str(src), dtype=torch.float32)
    m_new = AutoModelForImageTextToText.from_pretrained(str(d), dtype=torch.float32)
    sa, sb = m_orig.state_dict(), m_new.state_dict()
    weights_equal = sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)

    ok = (s_orig == s_new and r_orig == r_new and all(tensors_equal.values()) and all(ids_text) and weights_equal)
    assert ok, dict(settings=(s_orig, s_new), rendered=(r_orig, r_new), tensors=tensors_equal, ids=ids_text,
                    weights=weights_equal)
    return {
        "directory": sorted(listing(d)),
        "image_processor_settings_equal": s_orig == s_new,
        "image_processor_settings": s_new,
        "chat_template_output_equal": r_orig == r_new,
        "rendered": r_new,
        "processor_outputs_equal": tensors_equal,
        "input_ids_len": int(e_new["input_ids"].shape[1]),
        "image_grid_thw": e_new["image_grid_thw"].tolist(),
        "tokenizer_encode_equal": all(ids_text),
        "model_weights_equal": bool(weights_equal),
        "tokenizer_chat_template_is_processor_template": new.tokenizer.chat_template == new.chat_template,
    }


def main() -> None:
    torch.set_num_threads(1)
    summary = {}
    with tempfile.TemporaryDirectory() as t:
        tmp = Path(t)
        for name in CHECKPOINTS:
            summary[name] = make_one(name, tmp)
    for name, r in summary.items():
        print(f"{name}: processor wrote {r['processor_save_pretrained']['wrote']}; copied {r['copied']}; "
              f"not copied {list(r['not_copied'])}; verification ok")
    total = sum(p.stat().st_size for p in OUT.rglob("*") if p.is_file())
    print(f"layouts: {total / 1e3:.1f} kB in {OUT.relative_to(REPO)}")


if __name__ == "__main__":
    main()
