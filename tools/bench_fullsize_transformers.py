#!/usr/bin/env python3
"""transformers on a real-size pack: the reference half of tools/fullsize-check.sh.

Loads the pack's checkpoint with `from_pretrained` (in --dtype), builds the input of one sample of
an `lkalert dataset export` made with the same pack (the frame and the two lane masks exactly as
the service feeds them, and the user turn's text) through the checkpoint's own processor (the PIL
image processor, its tokenizer and chat template), and runs `generate` greedily for exactly
--new-tokens tokens. Prints one JSON line: load seconds, prompt tokens, prefill seconds (to the
first token), seconds per later step, the whole sample's seconds, and the peak resident set
size after loading and at the end (getrusage's ru_maxrss).

    python tools/bench_fullsize_transformers.py --pack PACK_DIR --export EXPORT_DIR
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import torch
from PIL import Image
from transformers import LogitsProcessor, LogitsProcessorList, Qwen2_5_VLForConditionalGeneration, Qwen2_5_VLProcessor

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_vlm_fixtures import load_processor  # noqa: E402


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


class StepClock(LogitsProcessor):
    """Records the time each step's logits are ready (the first one ends the prefill)."""

    def __init__(self):
        self.times: list[float] = []

    def __call__(self, input_ids, scores):
        self.times.append(time.perf_counter())
        return scores


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pack", type=Path, required=True)
    ap.add_argument("--export", type=Path, required=True, help="an `lkalert dataset export` of this pack")
    ap.add_argument("--dtype", choices=["bf16", "f32"], default="bf16")
    ap.add_argument("--new-tokens", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model_dir = args.pack / "vlm"
    dtype = {"bf16": torch.bfloat16, "f32": torch.float32}[args.dtype]

    t = time.perf_counter()
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        str(model_dir), dtype=dtype, attn_implementation="eager"
    ).eval()
    load_s = time.perf_counter() - t
    load_peak = peak_rss_gb()

    sample = json.loads((args.export / "lkalert.json").read_text())[0]
    images = [Image.open(args.export / p).convert("RGB") for p in sample["images"]]
    user = next(m for m in sample["messages"] if m["role"] == "user")
    text = user["content"].replace("<image>", "")
    conversation = [{"role": "user", "content": [{"type": "image"}] * len(images) + [{"type": "text", "text": text}]}]
    processor = load_processor(model_dir, Qwen2_5_VLProcessor)
    prompt = processor.apply_chat_template(conversation, add_generation_prompt=True, tokenize=False)
    inputs = processor(text=[prompt], images=images, return_tensors="pt")
    inputs["pixel_values"] = inputs["pixel_values"].to(dtype)
    prompt_tokens = int(inputs["input_ids"].shape[1])

    clock = StepClock()
    with torch.inference_mode():
        t = time.perf_counter()
        out = model.generate(
            **inputs, max_new_tokens=args.new_tokens, min_new_tokens=args.new_tokens, do_sample=False,
            logits_processor=LogitsProcessorList([clock]),
        )
        total_s = time.perf_counter() - t
    new = int(out.shape[1]) - prompt_tokens
    steps = [b - a for a, b in zip(clock.times, clock.times[1:])]
    print(json.dumps({
        "impl": "transformers", "dtype": args.dtype, "threads": args.threads,
        "load_s": round(load_s, 3), "prompt_tokens": prompt_tokens, "image_grid_thw": inputs["image_grid_thw"].tolist(),
        "new_tokens": new, "prefill_s": round(clock.times[0] - t, 3),
        "decode_s_per_step": round(sum(steps) / len(steps), 4) if steps else None,
        "sample_s": round(total_s, 3), "peak_rss_after_load_gb": round(load_peak, 2),
        "peak_rss_gb": round(peak_rss_gb(), 2),
    }), flush=True)


if __name__ == "__main__":
    main()
