#!/usr/bin/env python3
"""Benchmark transformers' Qwen2.5-VL next to lkalert's candle implementation (bench_vlm).

A Qwen2.5-VL-3B-shaped model (text hidden 2048, intermediate 11008, 16 heads, 2 KV heads,
vocab 151936; vision hidden 1280, intermediate 3420, 16 heads, out 2048) cut to 4 text and 4
vision layers, with random weights from a fixed seed, is written once to --checkpoint (about
3 GB, never committed). Both implementations load that same file and run the LKAlert input
shape: a 526x330 frame and two 640x480 masks (grids 24x38, 34x46, 34x46: 1010 image tokens)
plus 174 text tokens, 1190 prompt tokens.

Reported per dtype and batch size, from one generate call each: vision seconds, prefill seconds
(vision + decoder over the prompt, logits at the last position only, as generate computes them),
decode seconds per step (the mean over the following steps), and samples/s: the batch over
prefill + `--steps` decode steps, one LKAlert answer per prompt. The machines here are noisy:
`--rounds R` measures each setting R times, the two implementations side by side in alternating
order (an even R balances the order), and reports medians of the times and of the per-round
ratios, with the range of those ratios.

    python tools/bench_vlm_transformers.py --checkpoint CHECKPOINT_DIR \
        --candle-bin target/release/bench_vlm

On a GPU (`--device cuda`) both run there, each timing point after the GPU's queued work is
done; transformers uses its default attention there (SDPA) unless `--attn` says otherwise.
`--tiny` writes a checkpoint of the same layout with small widths, to check the script itself.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

import numpy as np
import torch
from transformers import LogitsProcessor, LogitsProcessorList, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

GRIDS = [[1, 24, 38], [1, 34, 46], [1, 34, 46]]
PREFIX_TEXT_TOKENS = 20
SUFFIX_TEXT_TOKENS = 154


def build_checkpoint(path: Path, tiny: bool = False) -> None:
    if (path / "config.json").exists():
        return
    torch.manual_seed(0)
    # 3B widths, or small ones with the same layout (head_dim 32: mrope sections sum to 16).
    text = dict(hidden_size=2048, intermediate_size=11008, num_attention_heads=16,
                mrope_section=[16, 24, 24])
    vision = dict(hidden_size=1280, intermediate_size=3420, num_heads=16)
    if tiny:
        text = dict(hidden_size=128, intermediate_size=256, num_attention_heads=4,
                    mrope_section=[4, 6, 6])
        vision = dict(hidden_size=64, intermediate_size=128, num_heads=4)
    cfg = Qwen2_5_VLConfig(
        vocab_size=151936, hidden_size=text["hidden_size"],
        intermediate_size=text["intermediate_size"], num_hidden_layers=4,
        num_attention_heads=text["num_attention_heads"], num_key_value_heads=2, rms_norm_eps=1e-6,
        rope_theta=1e6, max_position_embeddings=128000, tie_word_embeddings=True,
        hidden_act="silu", rope_scaling={"type": "mrope", "mrope_section": text["mrope_section"]},
        vision_config=dict(depth=4, out_hidden_size=text["hidden_size"], patch_size=14,
                           spatial_merge_size=2, temporal_patch_size=2, window_size=112,
                           fullatt_block_indexes=[3], hidden_act="silu", in_channels=3,
                           tokens_per_second=2, **vision),
        attn_implementation="eager",
    )
    model = Qwen2_5_VLForConditionalGeneration(cfg).eval().float()
    model.save_pretrained(str(path), safe_serialization=True)


def lkalert_inputs(cfg, batch: int, grids=None) -> dict:
    """The token layout bench_vlm builds: text, each image in vision_start/end, text."""
    grids = grids or GRIDS
    def text_token(i: int) -> int:
        return 1000 + (i * 7919) % 100_000

    ids = [text_token(i) for i in range(PREFIX_TEXT_TOKENS)]
    for t, h, w in grids:
        ids += [cfg.vision_start_token_id] + [cfg.image_token_id] * (t * h * w // 4) + [cfg.vision_end_token_id]
    ids += [text_token(PREFIX_TEXT_TOKENS + i) for i in range(SUFFIX_TEXT_TOKENS)]
    patches = sum(t * h * w for t, h, w in grids)
    i = np.arange(patches * 1176, dtype=np.int64)
    pixels = ((i * 2654435761) % 1000).astype(np.float32) / 500.0 - 1.0
    input_ids = torch.tensor([ids] * batch)
    return dict(
        input_ids=input_ids,
        attention_mask=torch.ones_like(input_ids),
        mm_token_type_ids=(input_ids == cfg.image_token_id).int(),
        pixel_values=torch.from_numpy(pixels.reshape(patches, 1176)).repeat(batch, 1),
        image_grid_thw=torch.tensor(grids * batch),
    )


def now(device: torch.device) -> float:
    """The time once the work queued so far is done (a GPU runs it after it is queued)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


class StepClock(LogitsProcessor):
    """Called once per generated token: the gaps between calls are the decode steps."""

    def __init__(self, device: torch.device):
        self.times = []
        self.device = device

    def __call__(self, input_ids, scores):
        self.times.append(now(self.device))
        return scores


def on(inputs: dict, device: torch.device, dtype: torch.dtype) -> dict:
    inputs["pixel_values"] = inputs["pixel_values"].to(dtype)
    return {k: v.to(device) for k, v in inputs.items()}


def bench_transformers(path: Path, dtype: str, batches: list[int], steps: int, repeats: int,
                       device: torch.device, attn: str) -> list[dict]:
    torch_dtype = {"f32": torch.float32, "bf16": torch.bfloat16}[dtype]
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        str(path), dtype=torch_dtype, attn_implementation=attn).eval().to(device)
    inner = model.model
    vision_times = []
    vision_start = []
    inner.visual.register_forward_pre_hook(lambda *_: vision_start.append(now(device)))
    inner.visual.register_forward_hook(lambda *_: vision_times.append(now(device) - vision_start[-1]))
    rows = []
    with torch.inference_mode():
        # Warm-up on a small input that still touches every weight.
        warm = on(lkalert_inputs(model.config, 1, [[1, 4, 4]]), device, torch_dtype)
        model.generate(**warm, do_sample=False, max_new_tokens=2, min_new_tokens=2)
        for batch in batches:
            inputs = on(lkalert_inputs(model.config, batch), device, torch_dtype)
            best = None
            for _ in range(repeats):
                # One generate call: prompt forward (vision + decoder, last-position logits),
                # then `steps` decode steps, each timed by the logits-processor clock.
                inner.rope_deltas = None
                clock = StepClock(device)
                start = now(device)
                model.generate(**inputs, do_sample=False, max_new_tokens=1 + steps, min_new_tokens=1 + steps,
                               logits_processor=LogitsProcessorList([clock]))
                t = clock.times
                run = dict(vision_s=vision_times[-1], prefill_s=t[0] - start,
                           decode_s_per_step=(t[-1] - t[0]) / (len(t) - 1))
                best = run if best is None else {k: min(best[k], run[k]) for k in run}
            rows.append(dict(impl="transformers", dtype=dtype, batch=batch, attn=attn,
                             prompt_tokens=int(inputs["input_ids"].shape[1]), **best))
            print(json.dumps(rows[-1]), flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--candle-bin", type=Path)
    ap.add_argument("--dtype", action="append", choices=["f32", "bf16"])
    ap.add_argument("--batch", action="append", type=int)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=1, help="runs per process, the fastest kept")
    ap.add_argument("--rounds", type=int, default=1,
                    help="interleaved transformers/candle rounds per setting, medians reported")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (both implementations)")
    ap.add_argument("--attn", help="transformers' attention: eager (the CPU default) or sdpa")
    ap.add_argument("--tiny", action="store_true", help="small widths, to check the script")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    attn = args.attn or ("eager" if device.type == "cpu" else "sdpa")
    dtypes = args.dtype or ["f32", "bf16"]
    batches = args.batch or [1, 4]
    build_checkpoint(args.checkpoint, args.tiny)
    # Per setting, one (transformers, candle) pair of rows per round, measured side by side.
    pairs = {}
    for dtype in dtypes:
        for b in batches:
            # Interleaved per setting, so both see the same machine load; with several rounds
            # the order alternates, so a drift of the machine's speed favours neither.
            for r in range(args.rounds):
                order = ["transformers", "candle"] if r % 2 == 0 else ["candle", "transformers"]
                got = {}
                for impl in order:
                    if impl == "transformers":
                        got[impl] = bench_transformers(args.checkpoint, dtype, [b], args.steps,
                                                       args.repeats, device, attn)[0]
                        if device.type == "cuda":
                            torch.cuda.empty_cache()  # the GPU's memory back for the candle run
                    elif args.candle_bin:
                        cmd = [str(args.candle_bin), "--model", str(args.checkpoint), "--dtype", dtype,
                               "--batch", str(b), "--steps", str(args.steps), "--repeats", str(args.repeats),
                               "--device", args.device]
                        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
                        print(out, end="", flush=True)
                        got[impl] = json.loads(out.splitlines()[-1])
                if len(got) == 2:
                    # One answer per prompt: the prompt pass, then `steps` decode steps.
                    pair = tuple(dict(x, rate=b / (x["prefill_s"] + args.steps * x["decode_s_per_step"]))
                                 for x in (got["transformers"], got["candle"]))
                    pairs.setdefault((dtype, b), []).append(pair)
    rounds = (f"; times and ratio: medians of {args.rounds} rounds (per-round ratios: min-max)"
              if args.rounds > 1 else "")
    print(f"\n| dtype | batch | stage | transformers | candle | candle / transformers, in time{rounds} |")
    print("|---|---|---|---|---|---|")
    stages = [("vision_s", "vision"), ("prefill_s", "prefill (incl. vision)"),
              ("decode_s_per_step", "decode / step")]
    for dtype in dtypes:
        for b in batches:
            if (dtype, b) not in pairs:
                continue
            med = lambda xs: float(np.median(xs))
            setting = pairs[(dtype, b)]
            for key, label in stages + [("rate", f"samples/s ({args.steps} new tokens)")]:
                ref = med([p[0][key] for p in setting])
                ours = med([p[1][key] for p in setting])
                # In time: candle's over transformers'; for samples/s, transformers' over candle's.
                # The ratio is the median of the per-round ratios (each pair measured side by side).
                ratios = [p[1][key] / p[0][key] if key != "rate" else p[0][key] / p[1][key] for p in setting]
                ratio = med(ratios)
                spread = f" ({min(ratios):.2f}-{max(ratios):.2f})" if len(setting) > 1 else ""
                print(f"| {dtype} | {b} | {label} | {ref:.3f} | {ours:.3f} | {ratio:.2f}x{spread} |")


if __name__ == "__main__":
    main()
