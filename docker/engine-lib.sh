# Shell functions shared by docker/check.sh and docker/compose-check.sh (sourced, not run):
# the engine (podman with its own containers.conf, else docker; installs podman when neither
# answers), the base image (pulled, else made by debootstrap and imported), and the service
# image's runtime stage around a given binary. The caller sets `repo`, `work` (a scratch
# folder it removes) and the arrays `images` and `containers` (what its cleanup removes).

dockerfile="$repo/docker/Dockerfile"
pull_timeout="${LKALERT_CHECK_PULL_TIMEOUT_S:-15}"
failures=0

say() { printf 'check: %s\n' "$*"; }
pass() { printf 'check: PASS %s\n' "$*"; }
fail() { printf 'check: FAIL %s\n' "$*"; failures=$((failures + 1)); }
# A failure the later checks cannot go on from.
die() { printf 'check: FAIL %s\n' "$*"; exit 1; }
# Root, or sudo for what needs root (the engine, apt, debootstrap).
if [[ "$(id -u)" == 0 ]]; then root=(); else root=(sudo); fi
as_root() { "${root[@]}" "$@"; }

# Joins backslash-continued lines so each Dockerfile instruction is one line.
instructions() { sed -e ':a' -e '/\\$/N; s/\\\n//; ta' "$dockerfile" | grep -vE '^ *(#|$)'; }
# The value of `ARG NAME=VALUE` before the first FROM.
arg() { instructions | sed -nE "s/^ARG +$1=(.*)$/\1/p" | head -n 1; }
expand() {
  local s="$1" name
  for name in $(grep -oE '\$\{[A-Z_]+\}' <<<"$s" | tr -d '${}' | sort -u); do
    s="${s//\$\{$name\}/$(arg "$name")}"
  done
  printf '%s' "$s"
}

# engine_binary [BINARY]: sets `binary` (default target/release/lkalert, built with the
# Dockerfile's cargo line when missing) and `build_cmd`.
engine_binary() {
  build_cmd="$(instructions | grep -E '^RUN +cargo build' | head -n 1 | sed -E 's/^RUN +//')"
  [[ "$build_cmd" == *"--release"* ]] || die "the image's build is not a release build: $build_cmd"
  binary="${1:-${LKALERT_CHECK_BINARY:-$repo/target/release/lkalert}}"
  if [[ ! -x "$binary" && -z "${1:-}${LKALERT_CHECK_BINARY:-}" ]]; then
    say "binary: none at $binary; $build_cmd"
    (cd "$repo" && eval "$build_cmd")
  fi
  [[ -x "$binary" ]] || die "binary: none at $binary"
  binary="$(cd "$(dirname "$binary")" && pwd)/$(basename "$binary")"
  say "binary: $binary"
}

# engine_tools: curl and jq, from apt when missing.
engine_tools() {
  local tools=()
  command -v curl >/dev/null || tools+=(curl ca-certificates)
  command -v jq >/dev/null || tools+=(jq)
  if ((${#tools[@]})); then
    say "tools: installing ${tools[*]} (apt)"
    as_root apt-get update -qq
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${tools[@]}" >/dev/null
  fi
}

podman_conf() {
  # No systemd here: cgroupfs and file events. crun 1.8 (bookworm) refuses nested cgroup v1
  # layouts that runc accepts. Podman's default ulimits (1048576 files and processes) fail
  # where they exceed this host's hard limits; runc is refused processes above pid_max too.
  local nofile nproc pid_max
  nofile="$(ulimit -Hn)"; nproc="$(ulimit -Hu)"; pid_max="$(cat /proc/sys/kernel/pid_max)"
  [[ "$nofile" == unlimited ]] && nofile=1048576
  [[ "$nproc" == unlimited || "$nproc" -gt "$pid_max" ]] && nproc="$pid_max"
  cat >"$work/containers.conf" <<EOF
[containers]
default_ulimits = ["nofile=$nofile:$nofile", "nproc=$nproc:$nproc"]
[engine]
cgroup_manager = "cgroupfs"
events_logger = "file"
runtime = "runc"
EOF
}
# Through sudo too, which would drop an exported CONTAINERS_CONF.
podman_cmd=("${root[@]}" env "CONTAINERS_CONF=$work/containers.conf" podman)
works() { timeout 30 "$@" info >/dev/null 2>&1; }

# engine_setup: sets `kind` (podman or docker), `engine` and `build` (command arrays).
engine_setup() {
  kind="${LKALERT_CHECK_ENGINE:-}"
  if [[ -z "$kind" ]]; then
    if command -v podman >/dev/null && command -v runc >/dev/null; then
      podman_conf; works "${podman_cmd[@]}" && kind=podman
    fi
    [[ -z "$kind" ]] && command -v docker >/dev/null && works docker && kind=docker
  fi
  if [[ -z "$kind" ]]; then
    t=$SECONDS
    say "engine: none answers; installing podman and runc (apt)"
    as_root apt-get update -qq
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      podman runc iptables >/dev/null
    say "engine: installed in $((SECONDS - t)) s"
    kind=podman
  fi
  if [[ "$kind" == podman ]]; then
    [[ -f "$work/containers.conf" ]] || podman_conf
    engine=("${podman_cmd[@]}")
    # The OCI image format has no HEALTHCHECK: podman would drop it.
    build=("${podman_cmd[@]}" build --format docker)
  else
    engine=("${root[@]}" docker)
    # The classic builder: BuildKit would want a frontend image for any `# syntax=` line.
    build=("${root[@]}" env DOCKER_BUILDKIT=0 docker build)
  fi
  works "${engine[@]}" || die "engine: $kind does not answer '$kind info'"
  pass "engine: $("${engine[@]}" --version)"
}

have() { "${engine[@]}" image inspect "$1" >/dev/null 2>&1; }
pull() { have "$1" || timeout "$pull_timeout" "${engine[@]}" pull -q "$1" >/dev/null 2>&1; }

# engine_base_image: sets `base`, the runtime stage's FROM, pulled or made by debootstrap.
engine_base_image() {
  runtime_from="$(instructions | sed -nE 's/^FROM +([^ ]+) +AS +runtime$/\1/p')"
  [[ -n "$runtime_from" ]] || die "no 'FROM … AS runtime' stage in $dockerfile"
  base="$(expand "$runtime_from")"
  # Podman names unqualified images by registry; say docker.io so no search list is needed.
  [[ "$base" == */* ]] || base="docker.io/library/$base"
  t=$SECONDS
  if pull "$base"; then
    pass "base image: $base ($("${engine[@]}" image inspect --format '{{index .Config.Labels "org.lkalert.check.base"}}' "$base" 2>/dev/null | sed 's/^debootstrap$/made earlier by debootstrap/;s/^$/from a registry/'))"
  else
    suite="${base##*:}"; suite="${suite%%-*}"
    mirror="${LKALERT_CHECK_MIRROR:-http://deb.debian.org/debian}"
    say "base image: $base not pulled within ${pull_timeout}s; debootstrap --variant=minbase $suite ($mirror)"
    command -v debootstrap >/dev/null \
      || as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends debootstrap >/dev/null \
      || { as_root apt-get update -qq && as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends debootstrap >/dev/null; }
    as_root debootstrap --variant=minbase "$suite" "$work/rootfs" "$mirror" >"$work/debootstrap.log" 2>&1 \
      || { tail -n 20 "$work/debootstrap.log"; die "base image: debootstrap failed"; }
    # What the slim image leaves out: apt lists and caches.
    as_root rm -rf "$work/rootfs/var/cache/apt/archives/"*.deb "$work/rootfs/var/lib/apt/lists/"*
    as_root tar -C "$work/rootfs" -c . \
      | "${engine[@]}" import --change 'CMD ["bash"]' --change 'LABEL org.lkalert.check.base=debootstrap' - "$base" >/dev/null \
      || die "base image: import failed"
    as_root rm -rf "$work/rootfs"
    pass "base image: $base made by debootstrap and imported in $((SECONDS - t)) s"
  fi
}

# engine_toolchain_image NAME: the build stage's FROM (the Rust toolchain image) made here,
# for where it cannot be pulled: FROM the base image (the same Debian release), with the C
# tools of the official image that the build uses (gcc and g++ for the C sources, make,
# pkg-config, libc headers), the host's Rust toolchain of the Dockerfile's RUST_VERSION at the
# official image's paths and environment (RUSTUP_HOME, CARGO_HOME, PATH), without its
# documentation, and the host's CA bundle (crates are fetched over TLS, here through a
# TLS-inspecting proxy that only the host's bundle trusts). Labelled with its recipe's hash
# and kept as a cache, as the base image is. Returns 1, saying why, when the host has no
# toolchain of that version.
engine_toolchain_image() {
  local name="$1" want version sysroot triple ctx recipe made t=$SECONDS
  want="$(arg RUST_VERSION)"
  if ! command -v rustc >/dev/null; then say "toolchain: no rustc on this host"; return 1; fi
  version="$(rustc --version | awk '{print $2}')"
  if [[ "$version" != "$want" && "$version" != "$want".* ]]; then
    say "toolchain: the host's rustc is $version, the image's RUST_VERSION $want"
    return 1
  fi
  sysroot="$(rustc --print sysroot)"
  triple="$(rustc -vV | sed -nE 's/^host: //p')"
  ctx="$work/toolchain"
  mkdir -p "$ctx"
  if [[ -f /etc/ssl/certs/ca-certificates.crt ]]; then
    cp /etc/ssl/certs/ca-certificates.crt "$ctx/host-ca-certificates.crt"
  else
    : >"$ctx/host-ca-certificates.crt"
  fi
  local home="/usr/local/rustup/toolchains/$version-$triple"
  cat >"$ctx/Dockerfile" <<EOF
FROM $base
RUN apt-get update \\
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \\
      ca-certificates gcc g++ libc6-dev make pkg-config \\
 && rm -rf /var/lib/apt/lists/*
COPY host-ca-certificates.crt /usr/local/share/lkalert-check/host-ca-certificates.crt
RUN if [ -s /usr/local/share/lkalert-check/host-ca-certificates.crt ]; then \\
      cp /usr/local/share/lkalert-check/host-ca-certificates.crt /etc/ssl/certs/ca-certificates.crt; fi
COPY rust $home
RUN mkdir -p /usr/local/cargo/bin \\
 && for b in cargo rustc rustdoc; do ln -s $home/bin/\$b /usr/local/cargo/bin/\$b; done \\
 && chmod -R a+w /usr/local/cargo
ENV RUSTUP_HOME=/usr/local/rustup CARGO_HOME=/usr/local/cargo \\
    PATH=/usr/local/cargo/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \\
    RUST_VERSION=$version
EOF
  recipe="$( (cat "$ctx/Dockerfile" "$ctx/host-ca-certificates.crt"; rustc -vV) | sha256sum | cut -c1-16)"
  printf 'LABEL org.lkalert.check.image=host-toolchain org.lkalert.check.recipe=%s\n' "$recipe" >>"$ctx/Dockerfile"
  made="$("${engine[@]}" image inspect --format '{{index .Config.Labels "org.lkalert.check.image"}} {{index .Config.Labels "org.lkalert.check.recipe"}}' "$name" 2>/dev/null || true)"
  if [[ "$made" == "host-toolchain $recipe" ]]; then
    pass "toolchain image: $name (made earlier from the host's rustc $version)"
    rm -rf "$ctx"
    return 0
  fi
  # One made from another recipe (another toolchain or CA bundle) would be left untagged.
  if [[ "$made" == host-toolchain* ]]; then "${engine[@]}" rmi -f "$name" >/dev/null 2>&1 || true; fi
  mkdir -p "$ctx/rust"
  local part
  for part in bin etc lib libexec; do
    [[ -e "$sysroot/$part" ]] && cp -a "$sysroot/$part" "$ctx/rust/"
  done
  if "${build[@]}" -q -t "$name" "$ctx" >"$work/toolchain.log" 2>&1; then
    pass "toolchain image: $name made from the host's rustc $version on $base in $((SECONDS - t)) s"
  else
    tail -n 20 "$work/toolchain.log"; rm -rf "$ctx"; die "toolchain image: $name could not be made"
  fi
  rm -rf "$ctx"
}

# engine_runtime_image IMAGE: the Dockerfile's global ARGs and its runtime stage verbatim,
# except that the binary the build stage would leave at /src/target/release/lkalert is copied
# in from a context holding only `binary`.
engine_runtime_image() {
  local image="$1"
  bin_name="$(sed -nE 's/.*--bin +([A-Za-z0-9_-]+).*/\1/p' <<<"$build_cmd")"
  copy_src="$(instructions | sed -nE 's/^COPY +--from=build +([^ ]+) +[^ ]+$/\1/p')"
  [[ "$copy_src" == "/src/target/release/$bin_name" ]] \
    || die "the runtime stage copies '$copy_src', not what '$build_cmd' builds"
  mkdir -p "$work/context"
  cp "$binary" "$work/context/$bin_name"
  {
    awk '/^FROM /{exit} {print}' "$dockerfile"
    awk '/^FROM .* AS runtime$/{on=1} on{print}' "$dockerfile" \
      | sed -E "s|^COPY +--from=build +$copy_src |COPY $bin_name |"
  } >"$work/context/Dockerfile"
  grep -q "^COPY $bin_name " "$work/context/Dockerfile" || die "image: no COPY of the binary"
  t=$SECONDS
  if "${build[@]}" -q -f "$work/context/Dockerfile" -t "$image" "$work/context" >"$work/build.log" 2>&1; then
    images+=("$image")
    pass "image: runtime stage around the binary built in $((SECONDS - t)) s"
  else
    cat "$work/build.log"; die "image: the runtime stage did not build"
  fi
  rm -rf "$work/context"
}

# healthy NAME: the container's HEALTHCHECK passes as the engine runs it.
healthy() {
  local status=""
  for _ in $(seq 1 60); do
    if [[ "$kind" == podman ]]; then
      # Without systemd podman's health timer never fires; run the check as the timer would.
      "${engine[@]}" healthcheck run "$1" >/dev/null 2>&1 && status=healthy
    else
      status="$("${engine[@]}" inspect --format '{{.State.Health.Status}}' "$1" 2>/dev/null || true)"
    fi
    [[ "$status" == healthy ]] && return 0
    [[ "$("${engine[@]}" inspect --format '{{.State.Running}}' "$1")" == true ]] || return 1
    sleep 1
  done
  return 1
}
logs() { "${engine[@]}" logs "$1" 2>&1 | tail -n 30; }

# engine_prepare [BINARY]: what both checks do first — the binary, the README's frame, the
# tools, the engine, the base image.
engine_prepare() {
  engine_binary "${1:-}"
  [[ -f "$clip/frame_0000.jpg" ]] || die "frame: no $clip/frame_0000.jpg (LKALERT_CHECK_CLIP names another clip)"
  engine_tools
  engine_setup
  engine_base_image
}
