#!/usr/bin/env bash
# A real-size pack on this machine, against transformers in the same run (BENCHMARKS.md,
# "A real-size pack"). Writes a Qwen2.5-VL-3B-shaped pack with random weights when none is
# there (`make_random_pack`: 7.5 GB of bf16), exports one OpenLKA sample with it (the frame and
# masks exactly as the service feeds them), then:
#   1. transformers: `from_pretrained` + `generate` of that sample, 32 new tokens
#      (tools/bench_fullsize_transformers.py), load seconds, per-sample seconds, peak RSS;
#   2. lkalert: a fresh `lkalert serve --model-pack`, seconds to ready, peak RSS, then
#      a) the sample at the default deadline (the first batch on a fresh server: admitted, cut
#         short at its deadline);
#      b) at once, the sample with a deadline long enough, 32 new tokens: a model answer, and its
#         queue time is how long the cut-short batch of (a) still held the worker;
#      c) the sample at the default deadline again: now answered at once (degraded);
#      d) the sample with a long deadline whose client leaves after --abandon-s seconds, then at
#         once (e) another long one: its queue time is how long the abandoned batch held the worker;
#      f) 20 sequential requests at the default deadline: who answered each (the guidance tier's
#         LaneNet, or the CAN rule) and the client's seconds;
#      then RSS after a few idle seconds, the cost estimate from /metrics, SIGTERM's exit status.
# Both halves see a warm page cache (the shards are read once before either starts).
#
#   tools/fullsize-check.sh [--pack DIR] [--out DIR] [--python PY] [--dtype bf16|f32]
#                           [--abandon-s S] [--skip-transformers] [--degraded-only]
# --degraded-only: steps a, c and f alone (no model answer is waited for: about a minute).
# Build first: cargo build --release --locked --bin lkalert --bin make_random_pack
set -euo pipefail
cd "$(dirname "$0")/.."
pack=target/fullsize-pack
out=target/fullsize-check
python=python3
dtype=bf16
abandon_s=20
skip_transformers=
degraded_only=
data=../shared/data/openlka-failure-sample
while (($#)); do
  case $1 in
    --pack) pack=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --python) python=$2; shift 2 ;;
    --dtype) dtype=$2; shift 2 ;;
    --abandon-s) abandon_s=$2; shift 2 ;;
    --skip-transformers) skip_transformers=1; shift ;;
    --degraded-only) degraded_only=1; skip_transformers=1; shift ;;
    *) echo "fullsize-check: unknown argument $1" >&2; exit 2 ;;
  esac
done
bin=target/release/lkalert
maker=target/release/make_random_pack
for b in "$bin" "$maker"; do
  [[ -x $b ]] || { echo "fullsize-check: $b is missing (cargo build --release first)" >&2; exit 2; }
done
mkdir -p "$out"
[[ -f $pack/lkalert-pack.toml ]] || "$maker" --out "$pack"
if [[ $dtype != bf16 ]]; then
  # The same weights computed in another dtype: a copy of the pack whose manifest says so.
  alt=$out/pack-$dtype
  mkdir -p "$alt"
  ln -sfn "$(realpath "$pack/vlm")" "$alt/vlm"
  sed "s/^dtype = .*/dtype = \"$dtype\"/" "$pack/lkalert-pack.toml" > "$alt/lkalert-pack.toml"
  pack=$alt
fi

rm -rf "$out/export"
"$bin" dataset export --model-pack "$pack" --data "$data" --limit 1 --out "$out/export" >"$out/export.log" 2>&1
sample=$(head -n 1 "$out/export/manifest.jsonl")
frame=$data/$(jq -r '.clip' <<<"$sample")/$(printf 'frame_%04d.jpg' "$(jq -r '.frame' <<<"$sample")")
can=$(jq -c '.can' <<<"$sample")
cat "$pack"/vlm/*.safetensors > /dev/null

echo "machine: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) CPUs; uptime: $(uptime | sed 's/.*load/load/')"
if [[ -z $skip_transformers ]]; then
  # As many threads as the service's worker uses (its default: every core).
  "$python" tools/bench_fullsize_transformers.py --pack "$pack" --export "$out/export" --dtype "$dtype" \
    --new-tokens 32 --threads "$(nproc)" 2>"$out/transformers.log" | tee "$out/transformers.json"
fi

port=18432
url=http://127.0.0.1:$port
server=
cleanup() { [[ -n $server ]] && kill "$server" 2>/dev/null || true; }
trap cleanup EXIT
status_kb() { awk -v k="$1:" '$1 == k {print $2}' "/proc/$server/status"; }
gb() { awk -v kb="$1" 'BEGIN {printf "%.2f", kb * 1024 / 1e9}'; }

# predict NAME [deadline_ms] [curl options...]: one request of the sample; the answer goes to
# OUT/NAME.json, the client's seconds are printed.
predict() {
  local name=$1 deadline=$2; shift 2
  local fields=(-F "frame=@$frame" -F "can=$can" -F 'options={"max_new_tokens":32}')
  [[ -n $deadline ]] && fields+=(-F "deadline_ms=$deadline")
  curl -s -o "$out/$name.json" -w '%{time_total}' "$@" "${fields[@]}" "$url/v1/predict" || true
}
summary() {
  jq -c '{answered_by, degraded_reason, batch_size, queue_ms: .timings_ms.queue, total_ms: .timings_ms.total,
          vision_ms: .timings_ms.vision, prefill_ms: .timings_ms.prefill, generate_ms: .timings_ms.generate}' \
    "$out/$1.json" 2>/dev/null || head -c 300 "$out/$1.json"
}

start=$(date +%s.%N)
# The tier runs although the pack's LaneNet is random (its default, auto, would leave it off):
# LaneNet's time does not depend on its weights.
"$bin" serve --bind "127.0.0.1:$port" --model-pack "$pack" --max-deadline-ms 3600000 --guidance-tier-threads 1 >"$out/serve.log" 2>&1 &
server=$!
until curl -fs "$url/readyz" >/dev/null 2>&1; do
  kill -0 "$server" 2>/dev/null || { cat "$out/serve.log" >&2; exit 1; }
  sleep 0.2
done
ready_s=$(awk -v a="$start" -v b="$(date +%s.%N)" 'BEGIN {printf "%.2f", b - a}')
echo "lkalert: ready after $ready_s s, peak RSS $(gb "$(status_kb VmHWM)") GB, RSS $(gb "$(status_kb VmRSS)") GB"
curl -s "$url/v1/model" | jq -c '.model | {dtype, bf16_kernels}'

echo "a) default deadline, fresh server: $(predict a-default '') s $(summary a-default)"
# While the model computes (b), the probes: their slowest answer sizes the probes' timeouts.
if [[ -z $degraded_only ]]; then
(while kill -0 "$server" 2>/dev/null; do
   curl -s -o /dev/null -w '%{time_total}\n' "$url/healthz"; sleep 1
 done > "$out/healthz-times.txt") 2>/dev/null &
prober=$!
echo "b) long deadline, 32 tokens:       $(predict b-model 3600000) s $(summary b-model)"
kill "$prober" 2>/dev/null || true; wait "$prober" 2>/dev/null || true
echo "   /healthz while the model ran: $(sort -g "$out/healthz-times.txt" | awk '{a[NR]=$1} END {printf "%d probes, median %.4f s, slowest %.4f s", NR, a[int((NR+1)/2)], a[NR]}')"
fi
echo "c) default deadline again:         $(predict c-default '') s $(summary c-default)"
if [[ -z $degraded_only ]]; then
  echo "d) client leaves after $abandon_s s:      $(predict d-abandoned 3600000 --max-time "$abandon_s") s"
  echo "e) long deadline, right after:     $(predict e-model 3600000) s $(summary e-model)"
fi
for i in $(seq -w 1 20); do
  echo "$(predict "f-$i" '') $(jq -r '.answered_by + " " + (.timings_ms.guidance | tostring)' "$out/f-$i.json" 2>/dev/null)"
done > "$out/f-times.txt"
echo "f) 20 at the default deadline:     $(awk '{n[$2]++} END {for (k in n) printf "%s %d, ", k, n[k]}' "$out/f-times.txt")$(sort -g "$out/f-times.txt" | awk '{a[NR]=$1} END {printf "client median %.3f s, slowest %.3f s", a[int((NR+1)/2)], a[NR]}')"
curl -s "$url/v1/model" | jq -c '{guidance_tier}'
sleep 5
echo "lkalert: peak RSS $(gb "$(status_kb VmHWM)") GB, RSS after 5 s idle $(gb "$(status_kb VmRSS)") GB"
curl -s "$url/metrics" | grep -E '^lkalert_(batch_cost_seconds|dropped_while_running_total|samples_processed_total|degraded_total)' || true
kill -TERM "$server"
code=0; wait "$server" || code=$?
server=
echo "lkalert: exit status on SIGTERM $code"
