#!/usr/bin/env bash
# Where the full-size pack's weights are served from, and what it costs per sample
# (BENCHMARKS.md, "the default `auto`"). Two servers side by side on the pack that
# tools/fullsize-check.sh writes and exports a sample with: A with one --weights-in-memory mode
# (auto, the default), B with another (before-ready); each round one sample (32 new tokens, a
# long deadline) by each, in alternating order, then transformers' `from_pretrained` +
# `generate` of the same sample (tools/bench_fullsize_transformers.py) where --python is given.
# Prints each server's seconds to ready and its weights' placement (`/v1/model`), each sample's
# timings, peak RSS and how much of each server's memory is on 2 MiB pages; then starts A's mode
# twice more on the page cache as the run left it.
#
#   tools/placement-check.sh [--python PY] [--rounds N] [--a MODE] [--b MODE] [--small-folios]
# --small-folios: first rewrite the pack's shards with 4 KiB writes (and sync), which leaves the
# page cache holding them in 4 KiB folios: the state in which products on the mapping are slow.
# Needs target/fullsize-pack and target/fullsize-check/export (run tools/fullsize-check.sh
# once), a release build, curl and jq; about 5 minutes a round on 2 vCPUs.
set -euo pipefail
cd "$(dirname "$0")/.."
pack=target/fullsize-pack
out=target/fullsize-check
python=
rounds=3
mode_a=auto
mode_b=before-ready
small_folios=
data=../shared/data/openlka-failure-sample
while (($#)); do
  case $1 in
    --python) python=$2; shift 2 ;;
    --rounds) rounds=$2; shift 2 ;;
    --a) mode_a=$2; shift 2 ;;
    --b) mode_b=$2; shift 2 ;;
    --small-folios) small_folios=1; shift ;;
    *) echo "placement-check: unknown argument $1" >&2; exit 2 ;;
  esac
done
bin=target/release/lkalert
[[ -x $bin ]] || { echo "placement-check: $bin is missing (cargo build --release)" >&2; exit 2; }
[[ -f $out/export/manifest.jsonl ]] || {
  echo "placement-check: no exported sample in $out (run tools/fullsize-check.sh once)" >&2
  exit 2
}
sample=$(head -n 1 "$out/export/manifest.jsonl")
frame=$data/$(jq -r '.clip' <<<"$sample")/$(printf 'frame_%04d.jpg' "$(jq -r '.frame' <<<"$sample")")
can=$(jq -c '.can' <<<"$sample")
lscpu | grep -E '^(Model name|CPU family|Model):'
uptime
if [[ -n $small_folios ]]; then
  for f in "$pack"/vlm/*.safetensors; do
    dd if="$f" of="$f.rewrite" bs=4k status=none
    mv "$f.rewrite" "$f"
  done
  sync
  echo "shards rewritten with 4 KiB writes"
fi

pids=()
logs=$(mktemp -d)
trap 'kill "${pids[@]}" 2>/dev/null || true; rm -rf "$logs"' EXIT
start() { # PORT MODE LOG: starts a server, waits until ready, prints the seconds
  local t0
  if curl -fs "http://127.0.0.1:$1/readyz" >/dev/null 2>&1; then
    echo "placement-check: port $1 already answers (a server of an earlier run?)" >&2
    exit 1
  fi
  t0=$(date +%s.%N)
  LKALERT_WEIGHTS_IN_MEMORY=$2 "$bin" serve --bind "127.0.0.1:$1" --model-pack "$pack" \
    --max-deadline-ms 3600000 --guidance-tier-threads 0 >"$3" 2>&1 &
  pids+=($!)
  until curl -fs "http://127.0.0.1:$1/readyz" >/dev/null 2>&1; do
    kill -0 "${pids[-1]}" 2>/dev/null || { echo "placement-check: the server on $1 died" >&2; cat "$3" >&2; exit 1; }
    sleep 0.05
  done
  echo "$2 on $1: ready $(awk -v a="$t0" -v b="$(date +%s.%N)" 'BEGIN {printf "%.2f", b - a}') s;" \
    "$(curl -fs "http://127.0.0.1:$1/v1/model" | jq -r '.model.weights_placement')"
}
sample() { # PORT NAME
  local answer
  answer=$(curl -fsS -F "frame=@$frame" -F "can=$can" -F 'options={"max_new_tokens":32}' \
    -F deadline_ms=3600000 "http://127.0.0.1:$1/v1/predict")
  echo "$2 $(jq -c '.timings_ms | {total, vision, prefill, generate}' <<<"$answer")"
}
memory() { # PID NAME
  echo "$2 $(grep VmHWM "/proc/$1/status" | tr -s ' \t' ' ')" \
    "$(grep -E 'FilePmdMapped|AnonHugePages' "/proc/$1/smaps_rollup" | tr -s ' \t' ' ' | tr '\n' ' ')"
}

start 18601 "$mode_a" "$logs/a.log"
start 18602 "$mode_b" "$logs/b.log"
for r in $(seq 1 "$rounds"); do
  echo "round $r, $(uptime | sed 's/.*load/load/')"
  if ((r % 2)); then sample 18601 A; sample 18602 B; else sample 18602 B; sample 18601 A; fi
  if [[ -n $python ]]; then
    "$python" tools/bench_fullsize_transformers.py --pack "$pack" --export "$out/export" \
      --dtype bf16 --new-tokens 32 --threads 2 2>"$logs/t.log" | sed 's/^/T /'
  fi
done
memory "${pids[0]}" A
memory "${pids[1]}" B
kill "${pids[@]}" 2>/dev/null || echo "placement-check: a server had already stopped" >&2
wait || true
pids=()
for i in 1 2; do
  start 18603 "$mode_a" "$logs/c.log"
  kill "${pids[@]}"
  wait || true
  pids=()
done
