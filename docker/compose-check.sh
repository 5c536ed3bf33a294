#!/usr/bin/env bash
# Runs docker/compose.yaml's stack on a real container engine and checks it:
#
#   docker/compose-check.sh [BINARY]
#
#   1. engine, base image and the lkalert image as docker/check.sh makes them (docker/engine-lib.sh):
#      the Dockerfile's runtime stage around BINARY, tagged with compose's `image:` name.
#      Prometheus and HAProxy: compose's images when the engine has them or pulls them within
#      LKALERT_CHECK_PULL_TIMEOUT_S; otherwise made FROM the base image with Debian's
#      `prometheus` and `haproxy` packages, started as the upstream images start them, tagged
#      with compose's names and kept as a cache (label org.lkalert.check.image=debian-package).
#   2. runs the services as compose.yaml describes them (see "The services" below for the
#      fields honoured; tests/deploy_files.rs fails when compose.yaml uses another one), Grafana
#      excepted: no Grafana server package can be had where no registry answers.
#   3. checks: every replica's compose healthcheck passes; a real frame through HAProxy with
#      X-Vehicle-Id is answered 200 with X-Lkalert-Replica; after some frames, every Prometheus
#      scrape target is up, every recording rule is loaded, healthy and gives a series, HAProxy
#      still sees every replica UP (its DNS resolver, see below), and every query of the
#      Grafana dashboard evaluates without error.
#
# Prints one `check: PASS …` or `check: FAIL …` line per check, exits non-zero on any failure,
# and removes the containers, network and tags it made (on exit and on INT/TERM), not the
# cached base, Prometheus and HAProxy images.
set -euo pipefail

repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
compose_dir="$repo/docker"
clip="${LKALERT_CHECK_CLIP:-$repo/../shared/data/openlka-failure-sample/CHEVROLET_SILVERADO/dc7716b32bf25574/0000006c--f420f7aa12/1--2}"
can='{"vEgo":17.07647,"aEgo":-0.04076,"op_lat_enable":false,"op_lane_left_prob":0.92225,"op_lane_right_prob":0.99054,"op_ll_left_prob":0.00471,"op_ll_right_prob":0.00219,"op_curvature_desired":0.01231,"steer_angle_torque_sensor":863.00029,"steer_torque":23990.58477}'
# How long to wait for every recording rule to give a series (rules are evaluated every 15 s
# on rate windows of 1 m over scrapes every 5 s, as the shipped files say).
rules_wait_s="${LKALERT_COMPOSE_RULES_WAIT_S:-90}"
started=$SECONDS

work="$(mktemp -d)"
containers=()
images=()
networks=()
# Compose's image names this script tagged, and what they named before (restored).
retag=()
cleanup() {
  local c i n
  # Killed at once (docker's `rm -f`; podman's would wait for the stop timeout first).
  for c in "${containers[@]}"; do
    "${engine[@]}" rm -f $([[ "${kind:-}" == podman ]] && echo -t 0) "$c" >/dev/null 2>&1 || true
  done
  for n in "${networks[@]}"; do "${engine[@]}" network rm "$n" >/dev/null 2>&1 || true; done
  for i in "${retag[@]}"; do
    "${engine[@]}" rmi "${i%%=*}" >/dev/null 2>&1 || true
    [[ -n "${i#*=}" ]] && "${engine[@]}" tag "${i#*=}" "${i%%=*}" >/dev/null 2>&1 || true
  done
  for i in "${images[@]}"; do "${engine[@]}" rmi -f "$i" >/dev/null 2>&1 || true; done
  rm -rf "$work"
}
engine=(true)
trap cleanup EXIT
trap 'exit 1' INT TERM

# shellcheck source=docker/engine-lib.sh
source "$repo/docker/engine-lib.sh"

engine_prepare "${1:-}"

# Compose's short image names as the engine spells them.
qualify() {
  case "$1" in
    */*/*) printf '%s' "$1" ;;
    */*) printf 'docker.io/%s' "$1" ;;
    *) printf 'docker.io/library/%s' "$1" ;;
  esac
}
# tag_as SOURCE NAME: NAME (compose's) now names SOURCE; the old NAME comes back at exit.
tag_as() {
  local before
  before="$("${engine[@]}" image inspect --format '{{.Id}}' "$2" 2>/dev/null || true)"
  retag+=("$2=$before")
  "${engine[@]}" tag "$1" "$2"
}

# --- the services ------------------------------------------------------------------------
# Translated by hand from compose.yaml; tests/deploy_files.rs checks that compose.yaml uses no
# field outside this list and that the values written here are compose.yaml's. Honoured:
#   top level: name, services, x-* (the `<<: *lkalert` template);
#   services.*: image, build (the lkalert image above, tagged `image`), hostname, env_file,
#     environment, volumes (bind mounts, `${VAR:-default}` expanded, relative to docker/, with
#     their mode), ports (the container side; the host side is a free port on 127.0.0.1 so the
#     check runs beside anything already on 8080/8404/9090), command, depends_on (start
#     order), healthcheck (as the replicas' --health-cmd; run by `podman healthcheck run`, as
#     check.sh does, since podman's timer needs systemd), stop_signal, stop_grace_period,
#     restart;
#   networks: none named, so compose's default network `<name>_default`, made here as
#     `<name>_default-check-PID`; every service is reached by its name.
# Name resolution: by the engine's network DNS, as under compose (HAProxy's `resolvers docker`
# asks it too, through the container's resolv.conf). Podman 4.3 with CNI has it only with the
# dnsname plugin, installed here (Debian's package) when a new network has no DNS.
project=lkalert
lkalert_image="$(qualify lkalert:0.1.0)"
haproxy_image="$(qualify haproxy:2.6)"
prometheus_image="$(qualify prom/prometheus:v3.1.0)"
replicas=(lkalert-1 lkalert-2 lkalert-3)
models_dir="${LKALERT_MODELS_DIR:-./models}"
[[ "$models_dir" == /* ]] || models_dir="$compose_dir/$models_dir"
models_dir="$(cd "$models_dir" && pwd)"
replica_args() { # SERVICE
  printf '%s\n' --hostname "$1" --env-file "$compose_dir/lkalert.env" -e "LKALERT_REPLICA_ID=$1" \
    -v "$models_dir:/models:ro" \
    --health-cmd '["lkalert", "healthcheck", "--url", "http://127.0.0.1:8080/healthz"]' \
    --health-interval 10s --health-timeout 3s --health-start-period 180s --health-retries 3 \
    --stop-signal SIGTERM --stop-timeout 40 --restart unless-stopped
}
haproxy_args() {
  printf '%s\n' -v "$compose_dir/haproxy/haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro" \
    --restart unless-stopped
}
haproxy_ports=(8080 8404)
prometheus_args() {
  printf '%s\n' -v "$compose_dir/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro" \
    -v "$compose_dir/prometheus/lkalert.rules.yml:/etc/prometheus/lkalert.rules.yml:ro"
}
prometheus_command=(--config.file=/etc/prometheus/prometheus.yml --storage.tsdb.retention.time=7d)
prometheus_ports=(9090)

# --- 1. the images -----------------------------------------------------------------------
engine_runtime_image "localhost/lkalert-compose-check:$$"
tag_as "localhost/lkalert-compose-check:$$" "$lkalert_image"
pass "image: $lkalert_image is the runtime stage around $(basename "$binary")"

# local_image NAME PACKAGE DOCKERFILE-TAIL VERSION-COMMAND…: NAME from the engine or a registry,
# else FROM the base image with Debian's PACKAGE and the lines that start it as the upstream
# image does (labelled with its recipe's hash: a cached one made from another recipe is made
# again).
local_image() {
  local name="$1" package="$2" tail="$3" t=$SECONDS recipe made
  mkdir -p "$work/$package"
  {
    printf 'FROM %s\n' "$base"
    printf 'RUN apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends %s && rm -rf /var/lib/apt/lists/*\n' "$package"
    printf '%s\n' "$tail"
  } >"$work/$package/Dockerfile"
  recipe="$(sha256sum "$work/$package/Dockerfile" | cut -c1-16)"
  printf 'LABEL org.lkalert.check.image=debian-package org.lkalert.check.recipe=%s\n' "$recipe" >>"$work/$package/Dockerfile"
  made="$("${engine[@]}" image inspect --format '{{index .Config.Labels "org.lkalert.check.image"}} {{index .Config.Labels "org.lkalert.check.recipe"}}' "$name" 2>/dev/null || true)"
  if [[ "$made" == "debian-package $recipe" ]]; then
    pass "image: $name (made earlier from Debian's $package)"
    return
  elif [[ -z "$made" ]] && pull "$name"; then
    pass "image: $name (from a registry)"
    return
  elif [[ -n "$made" && "$made" != debian-package* ]]; then
    pass "image: $name (the engine's own)"
    return
  fi
  if "${build[@]}" -q -t "$name" "$work/$package" >"$work/$package.log" 2>&1; then
    pass "image: $name made from Debian's $package ($("${engine[@]}" run --rm --entrypoint "$4" "$name" "${@:5}" 2>&1 | head -n 1)) in $((SECONDS - t)) s"
  else
    tail -n 20 "$work/$package.log"; die "image: $name could not be made from Debian's $package"
  fi
}
# As prom/prometheus: its binary as the entrypoint, user nobody, working folder /prometheus.
# Debian's build keeps its data under /var/lib/prometheus/metrics2 unless told otherwise.
local_image "$prometheus_image" prometheus '
RUN mkdir -p /prometheus /var/lib/prometheus/metrics2 \\
 && chown -R nobody:nogroup /prometheus /var/lib/prometheus
USER nobody
WORKDIR /prometheus
EXPOSE 9090
ENTRYPOINT ["/usr/bin/prometheus"]
CMD ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]' \
  /usr/bin/prometheus --version
# As haproxy:2.6: master-worker, in the foreground, the config at /usr/local/etc/haproxy/,
# user haproxy, stopped by SIGUSR1 (a graceful stop).
local_image "$haproxy_image" haproxy '
USER haproxy
STOPSIGNAL SIGUSR1
ENTRYPOINT []
CMD ["haproxy", "-W", "-db", "-f", "/usr/local/etc/haproxy/haproxy.cfg"]' \
  haproxy -v

# --- 2. run the stack --------------------------------------------------------------------
network="${project}_default-check-$$"
make_network() {
  "${engine[@]}" network create "$network" >/dev/null || die "network: $network not made"
  networks+=("$network")
}
make_network
if [[ "$kind" == podman && "$("${engine[@]}" network inspect --format '{{.DNSEnabled}}' "$network")" != true ]]; then
  say "network: no DNS on $network; installing the CNI dnsname plugin (apt)"
  "${engine[@]}" network rm "$network" >/dev/null
  as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends golang-github-containernetworking-plugin-dnsname >/dev/null \
    || { as_root apt-get update -qq && as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends golang-github-containernetworking-plugin-dnsname >/dev/null; }
  make_network
  [[ "$("${engine[@]}" network inspect --format '{{.DNSEnabled}}' "$network")" == true ]] || die "network: still no DNS on $network"
fi
pass "network: $network with the engine's DNS for service names"
free_port() { echo $((20000 + RANDOM % 30000)); }
declare -A published
run_service() { # SERVICE IMAGE PORTS-ARRAY-NAME ARGS-FUNCTION [COMMAND…]
  local service="$1" image="$2" args ip c p
  local -n ports="$3"
  mapfile -t args < <("$4" "$service")
  shift 4
  c="${project}-check-$$-$service"
  for p in "${ports[@]}"; do
    published["$service:$p"]="$(free_port)"
    args+=(-p "127.0.0.1:${published["$service:$p"]}:$p")
  done
  containers+=("$c")
  "${engine[@]}" run -d --name "$c" --network "$network" --network-alias "$service" \
    "${args[@]}" "$image" "$@" >/dev/null 2>>"$work/engine.log" \
    || { cat "$work/engine.log"; die "run: $service did not start"; }
  ip="$("${engine[@]}" inspect --format '{{range .NetworkSettings.Networks}}{{.IPAddress}}{{end}}' "$c")"
  [[ -n "$ip" ]] || die "run: $service has no address on $network"
  say "run: $service ($image) at $ip"
}
no_ports=()
# depends_on order: the replicas, HAProxy, Prometheus.
for r in "${replicas[@]}"; do run_service "$r" "$lkalert_image" no_ports replica_args; done
run_service haproxy "$haproxy_image" haproxy_ports haproxy_args
haproxy_started=$SECONDS
run_service prometheus "$prometheus_image" prometheus_ports prometheus_args "${prometheus_command[@]}"
say "skip: grafana (grafana/grafana:11.4.0 neither here nor a package to make it from); its dashboard's queries are run against Prometheus below"

# --- 3. checks ---------------------------------------------------------------------------
http() { curl -sS -o "$work/body" -D "$work/headers" -w '%{http_code}' --max-time 30 "$@" 2>"$work/curl.err" || echo 000; }
for r in "${replicas[@]}"; do
  c="${project}-check-$$-$r"
  healthy "$c" && pass "replica: $r healthy (compose's healthcheck)" || { logs "$c"; fail "replica: $r never healthy"; }
done

balancer="http://127.0.0.1:${published[haproxy:8080]}"
prometheus="http://127.0.0.1:${published[prometheus:9090]}"
for _ in $(seq 1 60); do [[ "$(http "$prometheus/-/ready")" == 200 ]] && break; sleep 0.5; done
if [[ "$(http "$prometheus/-/ready")" == 200 ]]; then
  pass "prometheus: ready"
else
  logs "${project}-check-$$-prometheus"; die "prometheus: never ready"
fi
frame() { # VEHICLE: a real frame through the balancer
  http "$balancer/v1/predict" -H "X-Vehicle-Id: $1" -F "frame=@$clip/frame_0000.jpg" -F "can=$can" \
    -F deadline_ms=30000 -F 'options={"degraded":"never"}'
}
replica_of() { tr -d '\r' <"$work/headers" | sed -nE 's/^[Xx]-[Ll]kalert-[Rr]eplica: *//p'; }
# HAProxy marks a server up after 3 passing checks 500 ms apart.
code=000
for _ in $(seq 1 40); do
  code="$(frame vehicle-check-0)"
  [[ "$code" == 200 ]] && break
  sleep 0.5
done
if [[ "$code" == 200 && -n "$(replica_of)" ]]; then
  pass "balancer: frame with X-Vehicle-Id answered 200 by replica $(replica_of) (probability $(jq .probability "$work/body"))"
else
  logs "${project}-check-$$-haproxy"; fail "balancer: frame answered $code, X-Lkalert-Replica '$(replica_of)'"
fi
# Traffic for the rate windows: a few vehicles, each on its replica.
declare -A seen
for i in $(seq 1 12); do
  code="$(frame "vehicle-check-$((i % 6))")"
  [[ "$code" == 200 ]] && seen["$(replica_of)"]=1
done
say "balancer: 12 more frames answered by ${!seen[*]}"

prom_get() { # PATH [curl args…]: JSON in $work/body, 0 when the API says success
  [[ "$(http "$prometheus$1" "${@:2}")" == 200 ]] && [[ "$(jq -r .status "$work/body")" == success ]]
}
up_targets=""
for _ in $(seq 1 30); do
  if prom_get /api/v1/targets; then
    up_targets="$(jq -r '[.data.activeTargets[] | select(.health == "up")] | length' "$work/body")"
    all="$(jq -r '.data.activeTargets | length' "$work/body")"
    ((all > 0 && up_targets == all)) && break
  fi
  sleep 1
done
expected="$(( ${#replicas[@]} + 1 ))"
if prom_get /api/v1/targets && [[ "$(jq -r '[.data.activeTargets[] | select(.health == "up")] | length' "$work/body")" == "$expected" ]]; then
  pass "prometheus: all $expected targets up ($(jq -r '[.data.activeTargets[] | .labels.job + "/" + .labels.instance] | join(", ")' "$work/body"))"
else
  jq -c '.data.activeTargets[]? | {scrapeUrl, health, lastError}' "$work/body" 2>/dev/null || cat "$work/body"
  fail "prometheus: not every one of $expected targets up"
fi

mapfile -t records < <(sed -nE 's/^ *- *record: *([^ ]+) *$/\1/p' "$compose_dir/prometheus/lkalert.rules.yml")
if prom_get /api/v1/rules; then
  loaded="$(jq -r '[.data.groups[].rules[] | select(.type == "recording") | .name] | sort | join(" ")' "$work/body")"
  if [[ "$loaded" == "$(printf '%s\n' "${records[@]}" | sort | paste -sd ' ')" ]]; then
    pass "rules: all ${#records[@]} recording rules of lkalert.rules.yml loaded"
  else
    fail "rules: loaded '$loaded'"
  fi
else
  fail "rules: /api/v1/rules did not answer"
fi
# Every recorded name gives a series once a rule evaluation has seen two scrapes of traffic.
missing=("${records[@]}")
deadline=$((SECONDS + rules_wait_s))
while ((${#missing[@]})) && ((SECONDS < deadline)); do
  frame "vehicle-check-$((RANDOM % 6))" >/dev/null
  left=()
  for r in "${missing[@]}"; do
    if prom_get /api/v1/query --data-urlencode "query=$r" && [[ "$(jq '.data.result | length' "$work/body")" -gt 0 ]]; then :; else left+=("$r"); fi
  done
  missing=("${left[@]}")
  ((${#missing[@]})) && sleep 2
done
if ((${#missing[@]} == 0)) && prom_get /api/v1/rules && [[ "$(jq -r '[.data.groups[].rules[] | select(.health != "ok")] | length' "$work/body")" == 0 ]]; then
  pass "rules: every recording rule evaluated healthy and gave a series ($((SECONDS - started)) s in)"
else
  jq -c '.data.groups[]?.rules[]? | select(.health != "ok") | {name, health, lastError}' "$work/body" 2>/dev/null || true
  fail "rules: no series within ${rules_wait_s}s for: ${missing[*]}"
fi

# HAProxy's view once its resolver's `hold timeout` (30 s) has passed: a resolver that does
# not answer would have taken every server into maintenance by then.
while ((SECONDS - haproxy_started < 45)); do sleep 1; done
if prom_get /api/v1/query --data-urlencode 'query=haproxy_server_status{proxy="lkalert",state="UP"} == 1' \
  && [[ "$(jq '.data.result | length' "$work/body")" == "${#replicas[@]}" ]] \
  && [[ "$(frame vehicle-check-0)" == 200 ]]; then
  pass "balancer: after $((SECONDS - haproxy_started)) s HAProxy still has all ${#replicas[@]} servers UP (its exporter, scraped) and answers a frame"
else
  prom_get /api/v1/query --data-urlencode 'query=haproxy_server_status{proxy="lkalert"} == 1' || true
  jq -c '.data.result[]?.metric | {server, state}' "$work/body" 2>/dev/null || true
  logs "${project}-check-$$-haproxy" | grep -v ' "\(GET\|POST\) ' || true
  fail "balancer: after $((SECONDS - haproxy_started)) s not every server UP, or a frame not answered"
fi

# Every Grafana panel's query (panels[].targets[].expr, as tests/deploy_files.rs reads them),
# with Grafana's interval variables replaced by fixed values: $__rate_interval and $__interval
# by 1m (the dashboard's rate window), $__range by 5m.
dashboard="$compose_dir/grafana/dashboards/lkalert.json"
mapfile -t queries < <(jq -r '.panels[] | .title as $t | .targets[] | "\($t)\t\(.expr)"' "$dashboard")
((${#queries[@]})) || fail "dashboard: no queries in $dashboard"
bad=0; with_series=0
for q in "${queries[@]}"; do
  title="${q%%$'\t'*}"; expr="${q#*$'\t'}"
  expr="${expr//\$__rate_interval/1m}"; expr="${expr//\$__interval/1m}"; expr="${expr//\$__range/5m}"
  if prom_get /api/v1/query --data-urlencode "query=$expr"; then
    [[ "$(jq '.data.result | length' "$work/body")" -gt 0 ]] && with_series=$((with_series + 1))
  else
    bad=$((bad + 1)); say "dashboard: '$title': $expr: $(jq -r '.error // empty' "$work/body" 2>/dev/null)"
  fi
done
if ((bad == 0)); then
  pass "dashboard: all ${#queries[@]} panel queries evaluate ($with_series with series now)"
else
  fail "dashboard: $bad of ${#queries[@]} panel queries fail"
fi

if ((failures)); then
  say "FAILED: $failures check(s) ($((SECONDS - started)) s)"
  exit 1
fi
say "ok: all compose checks passed on $kind in $((SECONDS - started)) s"
