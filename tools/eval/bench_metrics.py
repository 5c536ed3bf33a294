"""Throughput of LLaMA-Factory's text metrics (jieba + rouge_chinese + nltk BLEU-4) on the metric
fixture's pairs: the reference for `cargo run --example eval_metrics_bench`.

Run from the repository root: python tools/eval/bench_metrics.py [ROUNDS]
"""

import json
import sys
import time

import jieba
from make_metric_fixture import llamafactory_scores

rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 50
with open("tests/fixtures/eval/metric_pairs.json", encoding="utf-8") as f:
    pairs = [(p["hypothesis"], p["reference"]) for p in json.load(f)["pairs"]]

start = time.perf_counter()
jieba.initialize()
load_s = time.perf_counter() - start
for h, r in pairs:  # warm-up round
    llamafactory_scores(h, r)
start = time.perf_counter()
for _ in range(rounds):
    for h, r in pairs:
        llamafactory_scores(h, r)
secs = time.perf_counter() - start
n = rounds * len(pairs)
print(f"python: {n} pairs in {secs:.3f} s = {n / secs:.0f} pairs/s (dictionary load {load_s:.3f} s)")
