#!/usr/bin/env python3
"""transformers' reference timings for benches/vlm_inputs.rs: the same three LKAlert images and
prompt through Qwen2VLImageProcessorPil (hub and tiny-fixture configs) and the processor's chat
template + tokeniser. Run from the repository root: python tools/bench_vlm_inputs.py"""

import json
import statistics
import sys
import time
from pathlib import Path

from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_vlm_fixtures import CAN_TEXT, IMAGES, OUT, load_processor  # noqa: E402
from transformers import Qwen2_5_VLProcessor  # noqa: E402
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil  # noqa: E402

ROUNDS = 20


def median_ms(f) -> float:
    f()
    times = []
    for _ in range(ROUNDS):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e3


def main() -> None:
    paths = [IMAGES[n] for n in ("frame", "binary", "instance")]

    def decode():
        return [Image.open(p).convert("RGB") for p in paths]

    images = decode()
    print(f"decode 3 JPEGs (PIL)                    {median_ms(decode):.2f} ms")
    hub = Qwen2VLImageProcessorPil(min_pixels=3136, max_pixels=12845056)
    tiny = Qwen2VLImageProcessorPil.from_pretrained(str(OUT / "qwen2_5_vl_tiny"))
    for name, ip in [("hub config", hub), ("tiny fixture config", tiny)]:
        tokens = int(ip(images=images, return_tensors="np")["image_grid_thw"].prod(-1).sum()) // 4
        t = median_ms(lambda: [ip(images=[img], return_tensors="np") for img in images])
        print(f"preprocess 3 images, {name:<20} {t:.2f} ms  ({tokens} image tokens)")

    proc = load_processor(OUT / "qwen2_5_vl_tiny", Qwen2_5_VLProcessor)
    proc.image_processor = hub
    conv = [{"role": "user", "content": [{"type": "image"}] * 3 + [{"type": "text", "text": CAN_TEXT}]}]

    # What the processor does for the text: render, expand each placeholder, tokenise.
    grids = hub(images=images, return_tensors="np")["image_grid_thw"]

    def prompt():
        text = proc.apply_chat_template(conv, add_generation_prompt=True, tokenize=False)
        for g in grids:
            text = text.replace("<|image_pad|>", "<|placeholder|>" * (int(g.prod()) // 4), 1)
        text = text.replace("<|placeholder|>", "<|image_pad|>")
        return proc.tokenizer([text], add_special_tokens=False)["input_ids"][0]

    n = len(prompt())
    print(f"render + tokenise LKAlert prompt        {median_ms(prompt):.2f} ms  ({n} tokens)")


if __name__ == "__main__":
    main()
