#!/usr/bin/env bash
# Builds docker/Dockerfile's image on a real container engine and runs it:
#
#   docker/check.sh [BINARY]
#
#   1. engine: podman, else docker (whichever answers `info`); when neither does, installs
#      Debian's podman with apt (root or sudo). Podman runs with a private containers.conf:
#      runc, cgroupfs, ulimits within this host's hard limits.
#   2. base image: the runtime stage's `FROM` (debian:bookworm-slim) when the engine has it or
#      can pull it within LKALERT_CHECK_PULL_TIMEOUT_S (15 s); otherwise made here by
#      `debootstrap --variant=minbase` and imported under that name (kept as a cache, labelled
#      org.lkalert.check.base=debootstrap).
#   3. image: the Dockerfile's runtime stage, verbatim, around BINARY (default
#      target/release/lkalert, built with the Dockerfile's `cargo build` line when missing) in
#      place of the build stage's output. Any Linux x86-64 build of `--bin lkalert` will do
#      (the tests pass the debug one).
#   4. run as `docker run` does in docker/README.md, plus --read-only (a tmpfs at /tmp),
#      --cap-drop ALL and no-new-privileges, and check: HEALTHCHECK healthy, /healthz, /readyz, /metrics, a real
#      OpenLKA frame answered exactly as the same binary answers it outside the container
#      (probability, raw_text, alert, guidance, and /v1/model), the process's uid/gid 10001, no
#      capabilities, no new privileges, a read-only root; then a model pack mounted read-only at
#      /models and named by LKALERT_MODEL_PACK is the one served; then the STOPSIGNAL via
#      `stop -t GRACE` (the image's LKALERT_GRACE_PERIOD_S) ends it with status 0 within GRACE.
#   5. the full multi-stage build (the Dockerfile as written, its Rust toolchain stage in a
#      container), run and answering the frame as outside: when the engine has or can pull the
#      toolchain image; with LKALERT_CHECK_FULL_BUILD=1 also where it cannot, on a toolchain
#      image made from the host's rustc of the same version (then it must pass);
#      LKALERT_CHECK_FULL_BUILD=0 skips it.
#
# Prints one `check: PASS …` or `check: FAIL …` line per check, exits non-zero on any failure,
# and removes the containers and images it made (not the base image).
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
clip="${LKALERT_CHECK_CLIP:-$repo/../shared/data/openlka-failure-sample/CHEVROLET_SILVERADO/dc7716b32bf25574/0000006c--f420f7aa12/1--2}"
# The README's example: frame 0 of that clip with the CAN snapshot its CSV gives.
can='{"vEgo":17.07647,"aEgo":-0.04076,"op_lat_enable":false,"op_lane_left_prob":0.92225,"op_lane_right_prob":0.99054,"op_ll_left_prob":0.00471,"op_ll_right_prob":0.00219,"op_curvature_desired":0.01231,"steer_angle_torque_sensor":863.00029,"steer_torque":23990.58477}'
started=$SECONDS

work="$(mktemp -d)"
containers=()
images=()
host_pid=""
cleanup() {
  local c i
  for c in "${containers[@]}"; do "${engine[@]}" rm -f "$c" >/dev/null 2>&1 || true; done
  for i in "${images[@]}"; do "${engine[@]}" rmi -f "$i" >/dev/null 2>&1 || true; done
  [[ -n "$host_pid" ]] && kill -KILL "$host_pid" 2>/dev/null || true
  rm -rf "$work"
}
engine=(true)
trap cleanup EXIT
# Killed (a test's timeout, ^C): still clean up.
trap 'exit 1' INT TERM

# The engine, the base image and the runtime image: shared with compose-check.sh.
# shellcheck source=docker/engine-lib.sh
source "$repo/docker/engine-lib.sh"

# --- the binary, the frame, 1. the engine, 2. the base image ----------------------------------
engine_prepare "${1:-}"

# --- 3. the image ----------------------------------------------------------------------------
image="localhost/lkalert-check:$$"
engine_runtime_image "$image"
hc="$("${engine[@]}" image inspect --format '{{json .Config.Healthcheck}}' "$image")"
if [[ "$hc" == *healthcheck* ]]; then pass "image: HEALTHCHECK kept: $hc"; else fail "image: no HEALTHCHECK ($hc)"; fi
user="$("${engine[@]}" image inspect --format '{{.Config.User}}' "$image")"
[[ "$user" == 10001:10001 ]] && pass "image: USER $user" || fail "image: USER '$user', not 10001:10001"

# --- 4. run it -------------------------------------------------------------------------------
grace="$(instructions | grep -oE 'LKALERT_GRACE_PERIOD_S=[0-9]+' | head -n 1 | cut -d= -f2)"
[[ -n "$grace" ]] || die "the image sets no LKALERT_GRACE_PERIOD_S"
free_port() { echo $((20000 + RANDOM % 30000)); }
http() { curl -sS -o "$work/body" -w '%{http_code}' --max-time 30 "$@" 2>"$work/curl.err" || echo 000; }
predict() { # URL OUT: the README's frame; the JSON answer in OUT
  local code
  # A generous deadline and no degraded answer: the model's answer, or an error, even on a
  # loaded machine (a CAN-rule answer would compare equal for the wrong reason).
  code="$(http "$1/v1/predict" -F "frame=@$clip/frame_0000.jpg" -F "can=$can" \
    -F deadline_ms=30000 -F 'options={"degraded":"never"}')"
  cp "$work/body" "$2"
  [[ "$code" == 200 ]]
}
answer() { jq -S '{answered_by, probability, raw_text, alert, guidance}' "$1"; }

# The same binary outside, as the image runs it: the image's ENV, no MKL (the image has none).
host_port="$(free_port)"
(
  cd "$work"
  for kv in $(instructions | sed -nE 's/^ENV +//p'); do export "${kv?}"; done
  export LKALERT_BIND="127.0.0.1:$host_port" LKALERT_MKL="$work/no-mkl-in-the-image"
  exec "$binary" serve
) >"$work/host.log" 2>&1 &
host_pid=$!
up() { # URL PID-OR-CONTAINER: waits until /healthz answers 200
  for _ in $(seq 1 240); do
    [[ "$(http "$1/healthz")" == 200 ]] && return 0
    sleep 0.25
  done
  return 1
}
up "http://127.0.0.1:$host_port" || { cat "$work/host.log"; die "outside: the binary never got healthy"; }
predict "http://127.0.0.1:$host_port" "$work/outside.json" || { cat "$work/outside.json"; die "outside: the frame was not answered 200"; }
http "http://127.0.0.1:$host_port/v1/model" >/dev/null; jq -S .model "$work/body" >"$work/outside-model.json"
kill -TERM "$host_pid"; wait "$host_pid" || true; host_pid=""
say "outside: probability $(jq .probability "$work/outside.json") raw_text $(jq .raw_text "$work/outside.json")"

# As the Kubernetes Deployment runs it: read-only root, a writable /tmp (its emptyDir; the
# service writes the embedded pack out there), no capabilities, no new privileges. Podman mounts
# a tmpfs at /tmp with --read-only by itself, docker does not.
hardening=(--read-only --tmpfs /tmp --cap-drop ALL --security-opt no-new-privileges)
start() { # NAME PORT [ARGS…]: docker run -d … (of $run_image, default the runtime image)
  local name="$1" port="$2"; shift 2
  containers+=("$name")
  # (Podman's complaints that no systemd is there to time health checks go to engine.log.)
  "${engine[@]}" run -d --name "$name" "${hardening[@]}" -p "127.0.0.1:$port:8080" "$@" "${run_image:-$image}" \
    >/dev/null 2>>"$work/engine.log" || { cat "$work/engine.log"; return 1; }
}

# 4a. the embedded default pack, as `docker run --rm -p 8080:8080 lkalert:0.1.0`.
c1="lkalert-check-$$-default"
port="$(free_port)"; url="http://127.0.0.1:$port"
start "$c1" "$port" || die "run: $c1 did not start"
if healthy "$c1"; then pass "run: HEALTHCHECK healthy ($([[ $kind == podman ]] && echo "podman healthcheck run" || echo "docker's own health status"))"; else logs "$c1"; die "run: HEALTHCHECK never healthy"; fi
for path in /healthz /readyz /metrics; do
  code="$(http "$url$path")"
  [[ "$code" == 200 ]] && pass "probe: $path -> 200 (published port)" || fail "probe: $path -> $code"
done
grep -q '^lkalert_' "$work/body" && pass "metrics: lkalert_* series exported" || fail "metrics: no lkalert_* series"
if predict "$url" "$work/inside.json"; then
  if [[ "$(answer "$work/inside.json")" == "$(answer "$work/outside.json")" ]]; then
    pass "frame: answered 200 exactly as outside (probability $(jq .probability "$work/inside.json"))"
  else
    diff <(answer "$work/outside.json") <(answer "$work/inside.json") || true
    fail "frame: the container's answer differs from the binary's outside"
  fi
else
  cat "$work/inside.json"; fail "frame: not answered 200"
fi
http "$url/v1/model" >/dev/null
if [[ "$(jq -S .model "$work/body")" == "$(cat "$work/outside-model.json")" ]]; then
  pass "model: /v1/model as outside (dtype $(jq -r .model.dtype "$work/body"), $(jq -r .model.name "$work/body"))"
else
  diff "$work/outside-model.json" <(jq -S .model "$work/body") || true
  fail "model: /v1/model differs from outside"
fi
status="$("${engine[@]}" exec "$c1" cat /proc/1/status || true)"
field() { awk -v k="$1:" '$1 == k {$1 = ""; print substr($0, 2)}' <<<"$status"; }
[[ "$(field Uid)" == '10001 10001 10001 10001' ]] && pass "process: uid 10001" || fail "process: Uid $(field Uid)"
[[ "$(field Gid)" == '10001 10001 10001 10001' ]] && pass "process: gid 10001" || fail "process: Gid $(field Gid)"
if [[ "$(field CapEff)$(field CapPrm)$(field CapBnd)" =~ ^0+$ ]]; then
  pass "process: no capabilities (effective, permitted, bounding)"
else
  fail "process: capabilities CapEff $(field CapEff) CapBnd $(field CapBnd)"
fi
[[ "$(field NoNewPrivs)" == 1 ]] && pass "process: no new privileges" || fail "process: NoNewPrivs $(field NoNewPrivs)"
if out="$("${engine[@]}" exec "$c1" touch /usr/local/bin/probe 2>&1)"; then
  fail "root filesystem: writable"
elif [[ "$out" == *"Read-only file system"* ]]; then
  pass "root filesystem: read-only"
else
  fail "root filesystem: write refused for another reason: $out"
fi

# 4b. the STOPSIGNAL: the service drains and exits 0 within its grace period.
stopsignal="$(instructions | sed -nE 's/^STOPSIGNAL +//p')"
t0=$(date +%s%N)
"${engine[@]}" stop -t "$grace" "$c1" >/dev/null 2>>"$work/engine.log" || true
ms=$((($(date +%s%N) - t0) / 1000000))
code="$("${engine[@]}" inspect --format '{{.State.ExitCode}}' "$c1" || true)"
if [[ "$code" == 0 ]] && ((ms < grace * 1000)) && logs "$c1" | grep -q 'shutting down'; then
  pass "stop: $stopsignal -> drained, exit 0 after $((ms / 1000)).$(printf %03d $((ms % 1000))) s (stop -t $grace)"
else
  logs "$c1"; fail "stop: exit '$code' after $ms ms (stop -t $grace)"
fi

# 4c. a model pack mounted read-only at /models: the embedded default's files under another
# name, so /v1/model tells which pack is served; same weights, so the same answer.
pack="$work/packs/mounted-check"
mkdir -p "$pack"
sed -E 's/^name = .*/name = "lkalert-check-mounted-pack"/' "$repo/src/pack/embedded_default/lkalert-pack.toml" >"$pack/lkalert-pack.toml"
cp -r "$repo/tests/fixtures/vlm/qwen2_5_vl_tiny" "$pack/vlm"
cp -r "$repo/tests/fixtures/vlm/qwen2_5_vl_tiny_lora" "$pack/lora"
chmod -R a+rX "$work/packs"
c2="lkalert-check-$$-pack"
port="$(free_port)"; url="http://127.0.0.1:$port"
start "$c2" "$port" -v "$work/packs:/models:ro" -e LKALERT_MODEL_PACK=/models/mounted-check \
  || die "run: $c2 did not start"
if healthy "$c2"; then
  http "$url/v1/model" >/dev/null
  name="$(jq -r .model.name "$work/body")"
  [[ "$name" == lkalert-check-mounted-pack ]] && pass "pack: /models/mounted-check (read-only mount) served" \
    || fail "pack: serves '$name', not the mounted pack"
  if predict "$url" "$work/pack.json" && [[ "$(answer "$work/pack.json")" == "$(answer "$work/outside.json")" ]]; then
    pass "pack: frame answered as outside"
  else
    fail "pack: frame answer $(jq -c '{probability}' "$work/pack.json" 2>/dev/null)"
  fi
  if out="$("${engine[@]}" exec "$c2" touch /models/probe 2>&1)"; then
    fail "pack: /models writable"
  else
    [[ "$out" == *"Read-only file system"* ]] && pass "pack: /models read-only" || fail "pack: /models: $out"
  fi
else
  logs "$c2"; fail "pack: the container with the mounted pack never got healthy"
fi
"${engine[@]}" stop -t "$grace" "$c2" >/dev/null 2>>"$work/engine.log" || true

# --- 5. the full multi-stage build --------------------------------------------------------
# The Dockerfile as written, toolchain stage included, where its Rust image can be had: the
# engine's own or pulled (LKALERT_CHECK_FULL_BUILD unset: only then; CI's machines reach no
# registry, and the release build takes minutes), or, with LKALERT_CHECK_FULL_BUILD=1, made
# here from the host's toolchain (engine_toolchain_image). The image built is run and must
# answer the frame as the binary outside does. LKALERT_CHECK_FULL_BUILD=0 skips it.
build_from="$(expand "$(instructions | sed -nE 's/^FROM +([^ ]+) +AS +build$/\1/p')")"
[[ "$build_from" == */* ]] || build_from="docker.io/library/$build_from"
full="${LKALERT_CHECK_FULL_BUILD:-auto}"
made_here="$("${engine[@]}" image inspect --format '{{index .Config.Labels "org.lkalert.check.image"}}' "$build_from" 2>/dev/null || true)"
toolchain=""
if [[ "$full" == 0 ]]; then
  say "skip: full multi-stage build (LKALERT_CHECK_FULL_BUILD=0)"
elif [[ "$made_here" != host-toolchain ]] && pull "$build_from"; then
  toolchain="$build_from (the engine's own or pulled)"
elif [[ "$full" == 1 ]]; then
  engine_toolchain_image "$build_from" && toolchain="$build_from (made from the host's toolchain)" \
    || fail "image: full build required but $build_from can neither be pulled nor made here"
else
  say "skip: full multi-stage build ($build_from not pulled within ${pull_timeout}s; LKALERT_CHECK_FULL_BUILD=1 makes it from the host's toolchain)"
fi
if [[ -n "$toolchain" ]]; then
  t=$SECONDS
  # The build stage's image is left untagged (3 GB): removed below, not other dangling images.
  dangling() { "${engine[@]}" images -q --no-trunc -f dangling=true | sort; }
  dangling >"$work/dangling-before"
  if "${build[@]}" -q -f "$dockerfile" -t "$image-full" "$repo" >"$work/full.log" 2>&1; then
    images+=("$image-full")
    pass "image: full multi-stage build from $toolchain in $((SECONDS - t)) s"
    c3="lkalert-check-$$-full"
    port="$(free_port)"; url="http://127.0.0.1:$port"
    if run_image="$image-full" start "$c3" "$port" && healthy "$c3"; then
      if predict "$url" "$work/full.json" && [[ "$(answer "$work/full.json")" == "$(answer "$work/outside.json")" ]]; then
        pass "full build: frame answered exactly as outside (probability $(jq .probability "$work/full.json"))"
      else
        diff <(answer "$work/outside.json") <(answer "$work/full.json") || true
        fail "full build: the frame's answer differs from the binary's outside"
      fi
    else
      logs "$c3"; fail "full build: the image built from the Dockerfile never got healthy"
    fi
    "${engine[@]}" stop -t "$grace" "$c3" >/dev/null 2>>"$work/engine.log" || true
  else
    tail -n 30 "$work/full.log"; fail "image: the full multi-stage build failed"
  fi
  for i in $(comm -13 "$work/dangling-before" <(dangling)); do images+=("$i"); done
fi

if ((failures)); then
  say "FAILED: $failures check(s) ($((SECONDS - started)) s)"
  exit 1
fi
say "ok: all checks passed on $kind in $((SECONDS - started)) s"
