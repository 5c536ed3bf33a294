//! The deployment files — docker/ (Dockerfile, compose, Prometheus, Grafana), deploy/k8s/ and
//! .dockerignore — parsed and checked against the service they deploy: the routes and metrics
//! of a real server (the embedded default pack, started in-process), the env vars of
//! `lkalert serve --help`, and each other (names, ports, mounts). `docker/host-check.sh` runs the
//! Dockerfile's start commands on the host (`tests/container_engine.rs` builds and runs the
//! image on a container engine).
//!
//! The Kubernetes manifests are checked by schema here (typed structs that refuse unknown
//! fields, plus cross-references), not by `kubectl apply --dry-run=client`: that needs an API
//! server for discovery, and none runs where these tests run. `kubectl kustomize` (offline) is
//! run when kubectl is installed.

mod server_support;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;

use regex::Regex;
use serde::de::DeserializeOwned;
use serde::Deserialize as _;
use serde_json::Value as Json;
use serde_norway::Value as Yaml;

use lkalert::pipeline::ModelFactory;
use lkalert::server::config::ServerConfig;
use lkalert::server::RunningServer;

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

fn read(path: &str) -> String {
    std::fs::read_to_string(repo(path)).unwrap_or_else(|e| panic!("reading {path}: {e}"))
}

fn parse_yaml<T: DeserializeOwned>(path: &str) -> T {
    serde_norway::from_str(&read(path)).unwrap_or_else(|e| panic!("parsing {path}: {e}"))
}

fn yaml(path: &str) -> Yaml {
    parse_yaml(path)
}

/// `v` at a dotted path (`services.lkalert.ports.0`); panics naming the path when absent.
fn at<'a>(v: &'a Yaml, path: &str) -> &'a Yaml {
    path.split('.').fold(v, |v, key| {
        let next = match key.parse::<usize>() {
            Ok(i) => v.get(i),
            Err(_) => v.get(key),
        };
        next.unwrap_or_else(|| panic!("no `{path}` (missing `{key}`)"))
    })
}

fn text<'a>(v: &'a Yaml, path: &str) -> &'a str {
    at(v, path)
        .as_str()
        .unwrap_or_else(|| panic!("`{path}` is not a string"))
}

fn strings(v: &Yaml, path: &str) -> Vec<String> {
    at(v, path)
        .as_sequence()
        .unwrap_or_else(|| panic!("`{path}` is not a list"))
        .iter()
        .map(|s| s.as_str().expect("a string item").to_string())
        .collect()
}

/// The port of a `host:port` address.
fn port_of(addr: &str) -> u16 {
    addr.rsplit_once(':')
        .and_then(|(_, p)| p.parse().ok())
        .unwrap_or_else(|| panic!("`{addr}` has no port"))
}

// --- what the service offers -------------------------------------------------------------

/// Env vars of `lkalert serve --help`.
fn serve_env_vars() -> BTreeSet<String> {
    let out = Command::new(env!("CARGO_BIN_EXE_lkalert"))
        .args(["serve", "--help"])
        .output()
        .expect("running lkalert serve --help");
    assert!(out.status.success());
    let help = String::from_utf8(out.stdout).unwrap();
    let vars: BTreeSet<String> = Regex::new(r"\[env: (LKALERT_[A-Z0-9_]+)")
        .unwrap()
        .captures_iter(&help)
        .map(|c| c[1].to_string())
        .collect();
    assert!(vars.len() > 15, "too few env vars in the help: {vars:?}");
    vars
}

/// docker/lkalert.env: `KEY=VALUE` lines, and the names of commented `# KEY=VALUE` lines.
struct EnvFile {
    set: BTreeMap<String, String>,
    commented: BTreeSet<String>,
}

fn env_file() -> EnvFile {
    let line = Regex::new(r"^(#\s*)?(LKALERT_[A-Z0-9_]+)=(.*)$").unwrap();
    let mut file = EnvFile {
        set: BTreeMap::new(),
        commented: BTreeSet::new(),
    };
    for l in read("docker/lkalert.env").lines() {
        if let Some(c) = line.captures(l) {
            if c.get(1).is_some() {
                file.commented.insert(c[2].to_string());
            } else {
                assert!(
                    file.set
                        .insert(c[2].to_string(), c[3].to_string())
                        .is_none(),
                    "{} set twice",
                    &c[2]
                );
            }
        } else {
            assert!(l.is_empty() || l.starts_with('#'), "stray line `{l}`");
        }
    }
    file
}

/// Dockerfile instructions, continuation lines joined: (INSTRUCTION, arguments).
fn dockerfile() -> Vec<(String, String)> {
    read("docker/Dockerfile")
        .replace("\\\n", " ")
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| {
            let (i, rest) = l.split_once(' ').unwrap_or((l, ""));
            (i.to_string(), rest.trim().to_string())
        })
        .collect()
}

fn dockerfile_last(instruction: &str) -> String {
    dockerfile()
        .into_iter()
        .rev()
        .find(|(i, _)| i == instruction)
        .map(|(_, a)| a)
        .unwrap_or_else(|| panic!("no {instruction} in docker/Dockerfile"))
}

fn exec_form(args: &str) -> Vec<String> {
    serde_json::from_str(args).unwrap_or_else(|e| panic!("`{args}` is not exec form: {e}"))
}

/// Seconds of a compose duration such as `75s`.
fn seconds(duration: &str) -> u64 {
    duration
        .strip_suffix('s')
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("`{duration}` is not a whole number of seconds"))
}

// --- Dockerfile, compose, Prometheus, Grafana --------------------------------------------

#[test]
fn the_image_runs_the_release_binary_as_a_non_root_user() {
    let instructions = dockerfile();
    let froms: Vec<&str> = instructions
        .iter()
        .filter(|(i, _)| i == "FROM")
        .map(|(_, a)| a.as_str())
        .collect();
    assert_eq!(froms.len(), 2, "{froms:?}");
    assert!(froms[0].starts_with("rust:") && froms[0].ends_with(" AS build"));
    assert!(froms[1].starts_with("debian:") && froms[1].contains("-slim"));

    let runs: Vec<&str> = instructions
        .iter()
        .filter(|(i, a)| i == "RUN" && a.starts_with("cargo build"))
        .map(|(_, a)| a.as_str())
        .collect();
    assert_eq!(runs, ["cargo build --release --locked --bin lkalert"]);
    let copy = instructions
        .iter()
        .find(|(i, a)| i == "COPY" && a.starts_with("--from=build"))
        .map(|(_, a)| a.clone())
        .unwrap();
    assert_eq!(
        copy,
        "--from=build /src/target/release/lkalert /usr/local/bin/lkalert"
    );

    let user = dockerfile_last("USER");
    assert_ne!(user.split(':').next(), Some("0"), "runs as root");
    assert!(read("docker/Dockerfile").contains("--uid 10001"));
    assert_eq!(user, "10001:10001");
    assert_eq!(dockerfile_last("STOPSIGNAL"), "SIGTERM");
    assert_eq!(exec_form(&dockerfile_last("ENTRYPOINT")), ["lkalert"]);
    assert_eq!(exec_form(&dockerfile_last("CMD")), ["serve"]);
    assert_eq!(exec_form(&dockerfile_last("VOLUME")), ["/models"]);
    let env = dockerfile_last("ENV");
    assert!(env.contains("LKALERT_BIND=0.0.0.0:8080"), "{env}");
    assert_eq!(dockerfile_last("EXPOSE"), "8080");
}

/// The Dockerfile's HEALTHCHECK: (options, command).
fn image_healthcheck() -> (String, Vec<String>) {
    let hc = dockerfile_last("HEALTHCHECK");
    let (options, cmd) = hc.split_once(" CMD ").expect("HEALTHCHECK … CMD […]");
    (options.to_string(), exec_form(cmd.trim()))
}

/// docker/compose.yaml with its `<<: *lkalert` merge keys applied (as compose applies them).
fn compose() -> Yaml {
    let mut compose = yaml("docker/compose.yaml");
    compose.apply_merge().expect("compose merge keys");
    compose
}

/// The compose services that run lkalert (built from the Dockerfile), by name.
fn replica_services(compose: &Yaml) -> Vec<String> {
    at(compose, "services")
        .as_mapping()
        .unwrap()
        .iter()
        .filter(|(_, svc)| svc.get("build").is_some())
        .map(|(name, _)| name.as_str().unwrap().to_string())
        .collect()
}

#[test]
fn compose_runs_replicas_behind_haproxy_with_prometheus_and_grafana_consistently() {
    let compose = compose();
    let services: BTreeSet<&str> = at(&compose, "services")
        .as_mapping()
        .unwrap()
        .keys()
        .map(|k| k.as_str().unwrap())
        .collect();
    let replicas = replica_services(&compose);
    assert_eq!(replicas, ["lkalert-1", "lkalert-2", "lkalert-3"]);
    let mut expected: BTreeSet<&str> = replicas.iter().map(String::as_str).collect();
    expected.extend(["haproxy", "prometheus", "grafana"]);
    assert_eq!(services, expected);

    let env = env_file();
    let bind_port = port_of(&env.set["LKALERT_BIND"]);
    let (options, command) = image_healthcheck();
    for name in &replicas {
        let svc = at(&compose, &format!("services.{name}"));
        assert_eq!(text(svc, "build.dockerfile"), "docker/Dockerfile");
        assert_eq!(text(svc, "build.context"), "..");
        assert!(repo(text(svc, "build.dockerfile")).is_file());
        assert_eq!(text(svc, "image"), "lkalert:0.1.0");
        // Reached through the balancer only.
        assert!(svc.get("ports").is_none(), "{name} publishes a port");
        // Its own name in every answer's X-Lkalert-Replica (and as its host name, the
        // default replica id).
        assert_eq!(text(svc, "hostname"), name);
        assert_eq!(text(svc, "environment.LKALERT_REPLICA_ID"), name);
        assert_eq!(strings(svc, "env_file"), ["lkalert.env"]);
        let volumes = strings(svc, "volumes");
        assert_eq!(volumes.len(), 1);
        assert!(volumes[0].ends_with(":/models:ro"), "{}", volumes[0]);

        // Same probe as the image's HEALTHCHECK, on the port the service listens on.
        let test = strings(svc, "healthcheck.test");
        assert_eq!(test[0], "CMD");
        assert_eq!(test[1..], command[..]);
        let url = command.last().unwrap();
        assert_eq!(url, &format!("http://127.0.0.1:{bind_port}/healthz"));
        for (key, option) in [
            ("interval", "--interval"),
            ("timeout", "--timeout"),
            ("start_period", "--start-period"),
        ] {
            let value = text(svc, &format!("healthcheck.{key}"));
            assert!(
                options.contains(&format!("{option}={value}")),
                "{key}: {value} vs {options}"
            );
        }

        // The stop timeout covers the whole shutdown, which the service bounds by its grace
        // period.
        assert_eq!(text(svc, "stop_signal"), dockerfile_last("STOPSIGNAL"));
        let grace: u64 = env.set["LKALERT_GRACE_PERIOD_S"].parse().unwrap();
        assert!(seconds(text(svc, "stop_grace_period")) > grace);
    }

    // HAProxy gets the shipped config where the image reads it, and publishes the service's
    // port and its stats port.
    let haproxy = at(&compose, "services.haproxy");
    assert!(text(haproxy, "image").starts_with("haproxy:2."));
    let mounts = bind_mounts(haproxy);
    assert_eq!(
        mounts["/usr/local/etc/haproxy/haproxy.cfg"],
        "haproxy/haproxy.cfg"
    );
    let cfg = haproxy_config();
    let stats_port = port_of(&cfg.section("frontend stats").value("bind"));
    assert_eq!(
        strings(haproxy, "ports"),
        [
            format!("{bind_port}:{bind_port}"),
            format!("{stats_port}:{stats_port}")
        ]
    );

    // Prometheus gets its config file where its command line says, and the rule files beside
    // it (their paths are relative to the config file).
    let prom = at(&compose, "services.prometheus");
    let config_flag = strings(prom, "command")
        .into_iter()
        .find_map(|c| c.strip_prefix("--config.file=").map(str::to_string))
        .expect("--config.file");
    let mounts = bind_mounts(prom);
    assert_eq!(mounts[&config_flag], "prometheus/prometheus.yml");
    let config_dir = Path::new(&config_flag).parent().unwrap();
    let prom_config = yaml("docker/prometheus/prometheus.yml");
    let rule_files = strings(&prom_config, "rule_files");
    assert!(!rule_files.is_empty());
    for file in rule_files {
        let inside = config_dir.join(&file).to_str().unwrap().to_string();
        assert_eq!(mounts[&inside], format!("prometheus/{file}"), "{file}");
    }

    // Grafana gets the provisioning folder and the dashboards folder its provider reads.
    let grafana = at(&compose, "services.grafana");
    let mounts = bind_mounts(grafana);
    assert_eq!(mounts["/etc/grafana/provisioning"], "grafana/provisioning");
    let provider = yaml("docker/grafana/provisioning/dashboards/lkalert.yaml");
    let dashboards_dir = text(&provider, "providers.0.options.path");
    assert_eq!(mounts[dashboards_dir], "grafana/dashboards");
    let home = text(
        grafana,
        "environment.GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH",
    );
    let home_file = home.strip_prefix(dashboards_dir).unwrap();
    assert!(repo(&format!("docker/grafana/dashboards{home_file}")).is_file());
}

/// YAML scalars as compose reads them (`40s`, `3`, `"true"`).
fn scalar(v: &Yaml) -> String {
    match v {
        Yaml::String(s) => s.clone(),
        Yaml::Number(n) => n.to_string(),
        Yaml::Bool(b) => b.to_string(),
        other => panic!("not a scalar: {other:?}"),
    }
}

/// `docker/compose-check.sh` runs compose.yaml's services translated by hand (no compose tool
/// works offline there): compose.yaml may use only the fields that script honours, and the
/// values the script passes must be compose.yaml's.
#[test]
fn compose_check_runs_the_services_as_compose_yaml_describes_them() {
    let compose = compose();
    let script = read("docker/compose-check.sh");
    let has = |needle: &str, what: &str| {
        assert!(
            script.contains(needle),
            "docker/compose-check.sh lacks `{needle}` ({what})"
        );
    };
    for key in compose.as_mapping().unwrap().keys() {
        let key = key.as_str().unwrap();
        assert!(
            ["name", "services"].contains(&key) || key.starts_with("x-"),
            "compose.yaml's top-level `{key}` is not honoured by docker/compose-check.sh"
        );
    }
    has(&format!("project={}", text(&compose, "name")), "name");
    let honoured = [
        "image",
        "build",
        "hostname",
        "env_file",
        "environment",
        "volumes",
        "ports",
        "command",
        "depends_on",
        "healthcheck",
        "stop_signal",
        "stop_grace_period",
        "restart",
    ];
    let replicas = replica_services(&compose);
    has(
        &format!("replicas=({})", replicas.join(" ")),
        "the replicas",
    );
    let started_at = |name: &str| -> usize {
        if replicas.iter().any(|r| r == name) {
            script
                .find("for r in \"${replicas[@]}\"; do run_service")
                .expect("the replicas' start")
        } else {
            script
                .find(&format!("\nrun_service {name} "))
                .unwrap_or_else(|| panic!("docker/compose-check.sh does not run `{name}`"))
        }
    };
    for (name, svc) in at(&compose, "services").as_mapping().unwrap() {
        let name = name.as_str().unwrap();
        if name == "grafana" {
            // No Grafana server can be had there: its dashboard's queries are run instead.
            has("skip: grafana", "grafana");
            has("grafana/dashboards/lkalert.json", "the dashboard");
            continue;
        }
        let replica = replicas.iter().any(|r| r == name);
        // Replicas get the arguments of replica_args "$1", the others of NAME_args.
        let me = if replica {
            "$1".to_string()
        } else {
            name.to_string()
        };
        for (field, value) in svc.as_mapping().unwrap() {
            let field = field.as_str().unwrap();
            assert!(
                honoured.contains(&field),
                "compose.yaml's `services.{name}.{field}` is not honoured by docker/compose-check.sh"
            );
            match field {
                "image" => has(&format!("qualify {}", scalar(value)), "image"),
                "build" => {
                    assert!(replica, "{name}: only the lkalert image is built");
                    let keys: Vec<_> = value.as_mapping().unwrap().keys().map(scalar).collect();
                    assert_eq!(keys, ["context", "dockerfile"], "{name}.build");
                    // engine_runtime_image builds docker/Dockerfile's runtime stage.
                    assert_eq!(text(value, "dockerfile"), "docker/Dockerfile");
                }
                "hostname" => {
                    assert_eq!(scalar(value), name);
                    has("--hostname \"$1\"", "hostname");
                }
                "env_file" => {
                    for f in value.as_sequence().unwrap() {
                        has(
                            &format!("--env-file \"$compose_dir/{}\"", scalar(f)),
                            "env_file",
                        );
                    }
                }
                "environment" => {
                    for (k, v) in value.as_mapping().unwrap() {
                        let (k, v) = (scalar(k), scalar(v));
                        let v = if v == name { me.clone() } else { v };
                        has(&format!("{k}={v}"), "environment");
                    }
                }
                "volumes" => {
                    for m in value.as_sequence().unwrap() {
                        let m = scalar(m);
                        if let Some(rest) = m.strip_prefix("./") {
                            has(&format!("\"$compose_dir/{rest}\""), "a bind mount");
                        } else {
                            let (host, rest) = m.split_once("}:").expect("a ${VAR:-default} mount");
                            has(&format!("{host}}}"), "a mount's host side");
                            has(
                                &format!("\"$models_dir:{rest}\""),
                                "a mount's container side",
                            );
                        }
                    }
                }
                "ports" => {
                    let ports: Vec<String> = value
                        .as_sequence()
                        .unwrap()
                        .iter()
                        .map(|p| scalar(p).rsplit(':').next().unwrap().to_string())
                        .collect();
                    has(&format!("{name}_ports=({})", ports.join(" ")), "ports");
                }
                "command" => {
                    let args: Vec<String> =
                        value.as_sequence().unwrap().iter().map(scalar).collect();
                    has(&format!("{name}_command=({})", args.join(" ")), "command");
                }
                "depends_on" => {
                    for dep in value.as_sequence().unwrap() {
                        assert!(
                            started_at(&scalar(dep)) < started_at(name),
                            "{name} starts before {}",
                            scalar(dep)
                        );
                    }
                }
                "healthcheck" => {
                    let test: Vec<String> = at(value, "test")
                        .as_sequence()
                        .unwrap()
                        .iter()
                        .map(scalar)
                        .collect();
                    assert_eq!(test[0], "CMD");
                    let cmd: Vec<String> = test[1..].iter().map(|a| format!("\"{a}\"")).collect();
                    has(
                        &format!("--health-cmd '[{}]'", cmd.join(", ")),
                        "healthcheck.test",
                    );
                    for (k, v) in value.as_mapping().unwrap() {
                        let k = scalar(k);
                        if k != "test" {
                            has(
                                &format!("--health-{} {}", k.replace('_', "-"), scalar(v)),
                                "healthcheck",
                            );
                        }
                    }
                }
                "stop_signal" => has(&format!("--stop-signal {}", scalar(value)), "stop_signal"),
                "stop_grace_period" => has(
                    &format!("--stop-timeout {}", seconds(&scalar(value))),
                    "stop_grace_period",
                ),
                "restart" => has(&format!("--restart {}", scalar(value)), "restart"),
                _ => unreachable!(),
            }
        }
        // Each service's arguments come from its own function in the script.
        if !replica {
            assert!(
                svc.get("volumes").is_none() || script.contains(&format!("{name}_args() {{")),
                "{name}_args"
            );
        }
    }
}

/// `container path → host path` (relative to docker/) of a compose service's bind mounts.
fn bind_mounts(service: &Yaml) -> BTreeMap<String, String> {
    strings(service, "volumes")
        .into_iter()
        .map(|v| {
            let parts: Vec<&str> = v.split(':').collect();
            let host = parts[0].strip_prefix("./").unwrap_or(parts[0]).to_string();
            assert!(
                repo(&format!("docker/{host}")).exists(),
                "compose mounts a missing {host}"
            );
            (parts[1].to_string(), host)
        })
        .collect()
}

/// `host:port` a compose service is reached at from another container: the port it publishes,
/// or for an lkalert replica (which publishes none) the port it binds.
fn compose_address(service: &str) -> String {
    let compose = compose();
    let svc = at(&compose, &format!("services.{service}"));
    let port = match svc.get("ports") {
        Some(_) => strings(svc, "ports")[0]
            .rsplit(':')
            .next()
            .unwrap()
            .to_string(),
        None => port_of(&env_file().set["LKALERT_BIND"]).to_string(),
    };
    format!("{service}:{port}")
}

#[test]
fn prometheus_scrapes_every_replica_and_grafana_reads_that_prometheus() {
    let prom = yaml("docker/prometheus/prometheus.yml");
    let job = at(&prom, "scrape_configs.0");
    assert_eq!(text(job, "job_name"), "lkalert");
    assert_eq!(text(job, "metrics_path"), "/metrics");
    // Each replica by its own address, never the balancer's (a scrape through it would reach
    // one replica picked by chance).
    let replicas: Vec<String> = replica_services(&compose())
        .iter()
        .map(|s| compose_address(s))
        .collect();
    assert_eq!(strings(job, "static_configs.0.targets"), replicas);
    let balancer = at(&prom, "scrape_configs.1");
    assert_eq!(text(balancer, "job_name"), "haproxy");
    assert_eq!(
        strings(balancer, "static_configs.0.targets"),
        [format!(
            "haproxy:{}",
            port_of(&haproxy_config().section("frontend stats").value("bind"))
        )]
    );

    let ds = yaml("docker/grafana/provisioning/datasources/prometheus.yaml");
    let source = at(&ds, "datasources.0");
    assert_eq!(text(source, "type"), "prometheus");
    assert_eq!(
        text(source, "url"),
        format!("http://{}", compose_address("prometheus"))
    );

    // Every panel and query uses the provisioned datasource.
    let uid = text(source, "uid");
    let dashboard = dashboard();
    let panels = dashboard["panels"].as_array().unwrap();
    assert!(panels.len() >= 7);
    for panel in panels {
        assert_eq!(panel["datasource"]["uid"], uid, "{}", panel["title"]);
        for target in panel["targets"].as_array().unwrap() {
            assert_eq!(target["datasource"]["uid"], uid, "{}", panel["title"]);
        }
    }
}

fn dashboard() -> Json {
    serde_json::from_str(&read("docker/grafana/dashboards/lkalert.json"))
        .expect("parsing docker/grafana/dashboards/lkalert.json")
}

/// (panel title, PromQL, legend) of every dashboard query.
fn dashboard_queries() -> Vec<(String, String, String)> {
    let dashboard = dashboard();
    let mut queries = Vec::new();
    for panel in dashboard["panels"].as_array().unwrap() {
        for target in panel["targets"].as_array().unwrap() {
            queries.push((
                panel["title"].as_str().unwrap().to_string(),
                target["expr"].as_str().expect("a PromQL expr").to_string(),
                target["legendFormat"].as_str().unwrap_or("").to_string(),
            ));
        }
    }
    queries
}

#[test]
fn every_env_var_named_in_the_files_is_a_real_serve_setting() {
    let known = serve_env_vars();
    let env = env_file();
    // The env file lists every knob (set, or commented to keep the default).
    let listed: BTreeSet<String> = env.set.keys().chain(&env.commented).cloned().collect();
    assert_eq!(
        listed, known,
        "docker/lkalert.env vs `lkalert serve --help`"
    );

    let name = Regex::new(r"LKALERT_[A-Z0-9_]+").unwrap();
    for file in [
        "docker/Dockerfile",
        "docker/compose.yaml",
        "deploy/k8s/configmap.yaml",
        "deploy/k8s/deployment.yaml",
    ] {
        for m in name.find_iter(&read(file)) {
            // LKALERT_MODELS_DIR is compose's own host-side variable, not the service's.
            if m.as_str() != "LKALERT_MODELS_DIR" {
                assert!(known.contains(m.as_str()), "{file}: unknown {}", m.as_str());
            }
        }
    }

    // The ConfigMap holds the env file's values (the pack path is the cluster's choice).
    let cm: k8s::ConfigMap = parse_yaml("deploy/k8s/configmap.yaml");
    for (key, value) in &cm.data {
        assert!(known.contains(key), "configmap: unknown {key}");
        if let Some(docker_value) = env.set.get(key) {
            assert_eq!(value, docker_value, "{key}: configmap vs lkalert.env");
        }
    }
    let missing: Vec<&String> = env
        .set
        .keys()
        .filter(|k| !cm.data.contains_key(*k))
        .collect();
    assert!(missing.is_empty(), "not in the configmap: {missing:?}");
}

// --- HAProxy and the recording rules -----------------------------------------------------

/// docker/haproxy/haproxy.cfg: sections (`backend lkalert`) with their lines, comments and
/// blank lines dropped, whitespace collapsed.
struct HaproxyConfig {
    sections: Vec<(String, Vec<String>)>,
}

struct HaproxySection<'a> {
    name: &'a str,
    lines: &'a [String],
}

fn haproxy_config() -> HaproxyConfig {
    let mut sections: Vec<(String, Vec<String>)> = Vec::new();
    for raw in read("docker/haproxy/haproxy.cfg").lines() {
        let line = raw.split('#').next().unwrap();
        let words: Vec<&str> = line.split_whitespace().collect();
        if words.is_empty() {
            continue;
        }
        if line.starts_with(char::is_whitespace) {
            let (_, lines) = sections.last_mut().expect("a line before any section");
            lines.push(words.join(" "));
        } else {
            sections.push((words.join(" "), Vec::new()));
        }
    }
    HaproxyConfig { sections }
}

impl HaproxyConfig {
    fn section(&self, name: &str) -> HaproxySection<'_> {
        let (name, lines) = self
            .sections
            .iter()
            .find(|(n, _)| n == name)
            .unwrap_or_else(|| panic!("haproxy.cfg has no `{name}` section"));
        HaproxySection { name, lines }
    }
}

impl HaproxySection<'_> {
    /// The rest of every line starting with `key` (a whole word or words).
    fn values(&self, key: &str) -> Vec<String> {
        self.lines
            .iter()
            .filter_map(|l| l.strip_prefix(key))
            .filter(|rest| rest.is_empty() || rest.starts_with(' '))
            .map(|rest| rest.trim().to_string())
            .collect()
    }

    /// The rest of the one line starting with `key`.
    fn value(&self, key: &str) -> String {
        match self.values(key).as_slice() {
            [one] => one.clone(),
            other => panic!("`{}`: `{key}` {} times", self.name, other.len()),
        }
    }

    fn has(&self, line: &str) -> bool {
        self.lines.iter().any(|l| l == line)
    }
}

/// An HAProxy time (`500ms`, `5s`, `1m`; bare numbers are milliseconds) in milliseconds.
fn haproxy_ms(time: &str) -> u64 {
    let (n, scale) = if let Some(n) = time.strip_suffix("ms") {
        (n, 1)
    } else if let Some(n) = time.strip_suffix('s') {
        (n, 1000)
    } else if let Some(n) = time.strip_suffix('m') {
        (n, 60_000)
    } else {
        (time, 1)
    };
    n.parse::<u64>()
        .unwrap_or_else(|_| panic!("`{time}` is not an HAProxy time"))
        * scale
}

/// `keyword value` pairs of a `server`/`default-server` line's options.
fn server_option(options: &str, keyword: &str) -> Option<String> {
    let words: Vec<&str> = options.split_whitespace().collect();
    words
        .iter()
        .position(|w| *w == keyword)
        .and_then(|i| words.get(i + 1))
        .map(|v| v.to_string())
}

#[test]
fn haproxy_places_requests_by_vehicle_and_drops_a_dead_replica_fast() {
    let cfg = haproxy_config();
    let env = env_file();
    let bind_port = port_of(&env.set["LKALERT_BIND"]);

    let front = cfg.section("frontend lkalert");
    assert_eq!(port_of(&front.value("bind")), bind_port);
    assert_eq!(front.value("default_backend"), "lkalert");

    let back = cfg.section("backend lkalert");
    // The vehicle's header picks the replica, on a consistent-hash ring.
    assert_eq!(back.value("balance"), "hdr(X-Vehicle-Id)");
    assert_eq!(back.value("hash-type"), "consistent");
    // Health: GET /readyz (a replica that drains or is at its queue high-water mark leaves).
    assert!(back.has("option httpchk"));
    let send = back.value("http-check send");
    assert!(
        send.contains("meth GET") && send.contains("uri /readyz"),
        "{send}"
    );
    assert_eq!(back.value("http-check expect"), "status 200");
    // Retries only where the request never reached a replica, and to another replica.
    assert_eq!(back.value("retry-on"), "conn-failure");
    assert!(back.value("retries").parse::<u32>().unwrap() >= 1);
    assert!(back
        .lines
        .iter()
        .any(|l| l.starts_with("option redispatch")));

    // A dead replica leaves within about a second: `fall` failed checks, the first within
    // `inter`, the next `fastinter` apart, each bounded by `timeout check`.
    let defaults = cfg.section("defaults");
    let default_server = back.value("default-server");
    assert!(default_server.split_whitespace().any(|w| w == "check"));
    let opt = |k: &str| haproxy_ms(&server_option(&default_server, k).unwrap());
    let fall: u64 = server_option(&default_server, "fall")
        .unwrap()
        .parse()
        .unwrap();
    let check_timeout = haproxy_ms(&defaults.value("timeout check"));
    let detect = opt("inter") + (fall - 1) * opt("fastinter") + check_timeout;
    assert!(detect <= 1500, "a dead replica stays {detect} ms");

    // The servers are the compose replicas, on the port they bind.
    let replicas = replica_services(&compose());
    let servers: Vec<String> = back.values("server");
    let expected: Vec<String> = replicas
        .iter()
        .map(|r| format!("{r} {r}:{bind_port}"))
        .collect();
    assert_eq!(servers, expected);

    // Timeouts: a request is answered by the service by its deadline; HAProxy's own bounds
    // lie above that and within the alert horizon's order of magnitude.
    let deadline: u64 = env.set["LKALERT_DEFAULT_DEADLINE_MS"].parse().unwrap();
    let server_timeout = haproxy_ms(&defaults.value("timeout server"));
    assert!(server_timeout > deadline && server_timeout <= 10_000);
    assert!(haproxy_ms(&defaults.value("timeout connect")) <= 1000);
    assert!(haproxy_ms(&defaults.value("timeout queue")) <= deadline);
}

/// Runs a checker on a config file; `None` when the program is not installed (a failure
/// instead when `require` names a set environment variable).
fn run_checker(program: &str, args: &[&str], require: &str) -> Option<std::process::Output> {
    match Command::new(program).args(args).output() {
        Ok(out) => Some(out),
        Err(e) => {
            assert!(
                std::env::var(require).as_deref() != Ok("1"),
                "{require}=1 but `{program}` cannot run: {e}"
            );
            eprintln!("{program} not installed: not run (tools/setup-system.sh --with-balancer)");
            None
        }
    }
}

#[test]
fn haproxy_accepts_the_shipped_config() {
    let shipped = repo("docker/haproxy/haproxy.cfg");
    let Some(out) = run_checker(
        "haproxy",
        &["-c", "-f", shipped.to_str().unwrap()],
        "LKALERT_REQUIRE_HAPROXY",
    ) else {
        return;
    };
    let log =
        String::from_utf8_lossy(&out.stderr).into_owned() + &String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "haproxy -c:\n{log}");
    // The only warnings: the compose names do not resolve here (init-addr lets it start).
    for line in log.lines().filter(|l| l.contains("[WARNING]")) {
        assert!(line.contains("could not resolve address"), "{line}");
    }
    // With the replicas at addresses that exist, not one warning.
    let dir = std::env::temp_dir().join(format!("lkalert-haproxy-check-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let local = dir.join("haproxy.cfg");
    let text = Regex::new(r"lkalert-(\d+):8080")
        .unwrap()
        .replace_all(&read("docker/haproxy/haproxy.cfg"), "127.0.0.1:1808$1")
        .into_owned();
    std::fs::write(&local, text).unwrap();
    let out = Command::new("haproxy")
        .args(["-c", "-f", local.to_str().unwrap()])
        .output()
        .unwrap();
    let log =
        String::from_utf8_lossy(&out.stderr).into_owned() + &String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && !log.contains("[WARNING]"), "{log}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The recording rules of docker/prometheus/lkalert.rules.yml: recorded name → expression.
fn recording_rules(path: &str) -> BTreeMap<String, String> {
    let rules = yaml(path);
    let mut out = BTreeMap::new();
    for group in at(&rules, "groups").as_sequence().unwrap() {
        for rule in at(group, "rules").as_sequence().unwrap() {
            let record = text(rule, "record").to_string();
            // level:metric:operations
            assert_eq!(record.split(':').count(), 3, "{record}");
            assert!(
                out.insert(record.clone(), text(rule, "expr").to_string())
                    .is_none(),
                "{record} recorded twice"
            );
        }
    }
    out
}

const RULES: &str = "docker/prometheus/lkalert.rules.yml";

#[test]
fn the_recording_rules_give_fleet_and_per_replica_figures() {
    let rules = recording_rules(RULES);
    // Fleet samples/s, and fleet latency quantiles from buckets summed over the replicas.
    assert_eq!(
        rules["job:lkalert_samples_processed:rate1m"],
        "sum by (job) (rate(lkalert_samples_processed_total[1m]))"
    );
    let quantile = Regex::new(
        r"^histogram_quantile\((0\.\d+), sum by \(([a-z, ]+)\) \(rate\(lkalert_[a-z_]+_bucket(\{[^}]*\})?\[1m\]\)\)\)$",
    )
    .unwrap();
    let mut quantiles = 0;
    for (record, expr) in &rules {
        if let Some(c) = quantile.captures(expr) {
            quantiles += 1;
            let by: BTreeSet<&str> = c[2].split(',').map(str::trim).collect();
            assert!(by.contains("le"), "{record}: {expr}");
            // A per-replica figure keeps `instance`; a fleet one sums over it.
            assert_eq!(
                by.contains("instance"),
                record.starts_with("instance:"),
                "{record}: {expr}"
            );
            let percent = (c[1].parse::<f64>().unwrap() * 100.0).round();
            assert!(
                record.ends_with(&format!(":p{percent}_1m")),
                "{record} vs {}",
                &c[1]
            );
        } else {
            assert!(!expr.contains("histogram_quantile"), "{record}: {expr}");
        }
    }
    assert!(quantiles >= 5);
    for record in [
        "job:lkalert_predict_latency_seconds:p50_1m",
        "job:lkalert_predict_latency_seconds:p99_1m",
        "instance:lkalert_samples_processed:rate1m",
        "instance:lkalert_predict_latency_seconds:p99_1m",
    ] {
        assert!(rules.contains_key(record), "no {record}");
    }
}

#[test]
fn promtool_accepts_the_config_and_the_rules_compute_fleet_figures() {
    let config = repo("docker/prometheus/prometheus.yml");
    let Some(out) = run_checker(
        "promtool",
        &["check", "config", config.to_str().unwrap()],
        "LKALERT_REQUIRE_PROMTOOL",
    ) else {
        return;
    };
    assert!(
        out.status.success(),
        "promtool check config:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );

    // Two replicas: one answers 1 request/s, all within 0.1 s; the other 1/s, all between 0.5
    // and 1 s, and processes 2 samples/s. The fleet: 3 samples/s; p50 0.1 s and p99 0.99 s
    // from the summed buckets (a mean of the replicas' p99s would say 0.547 s).
    let rules = repo(RULES);
    let series = |instance: &str, le: &str, values: &str| {
        format!(
            "      - series: 'lkalert_http_request_duration_seconds_bucket{{job=\"lkalert\",instance=\"{instance}\",route=\"/v1/predict\",status=\"200\",le=\"{le}\"}}'\n        values: '{values}'\n"
        )
    };
    let mut input = String::new();
    for (le, a, b) in [
        ("0.1", "0+15x12", "0x12"),
        ("0.5", "0+15x12", "0x12"),
        ("1", "0+15x12", "0+15x12"),
        ("+Inf", "0+15x12", "0+15x12"),
    ] {
        input += &series("a:8080", le, a);
        input += &series("b:8080", le, b);
    }
    for instance in ["a:8080", "b:8080"] {
        input += &format!(
            "      - series: 'lkalert_http_request_duration_seconds_count{{job=\"lkalert\",instance=\"{instance}\",route=\"/v1/predict\",status=\"200\"}}'\n        values: '0+15x12'\n"
        );
    }
    for (instance, values) in [("a:8080", "0+15x12"), ("b:8080", "0+30x12")] {
        input += &format!(
            "      - series: 'lkalert_samples_processed_total{{job=\"lkalert\",instance=\"{instance}\"}}'\n        values: '{values}'\n"
        );
    }
    let expect = |expr: &str, samples: &[(&str, f64)]| {
        let mut t = format!("      - expr: {expr}\n        eval_time: 2m\n        exp_samples:\n");
        for (labels, value) in samples {
            t += &format!("          - labels: '{expr}{labels}'\n            value: {value}\n");
        }
        t
    };
    let mut tests = String::new();
    tests += &expect(
        "job:lkalert_samples_processed:rate1m",
        &[("{job=\"lkalert\"}", 3.0)],
    );
    tests += &expect(
        "instance:lkalert_samples_processed:rate1m",
        &[
            ("{job=\"lkalert\",instance=\"a:8080\"}", 1.0),
            ("{job=\"lkalert\",instance=\"b:8080\"}", 2.0),
        ],
    );
    tests += &expect(
        "job:lkalert_predict_latency_seconds:p50_1m",
        &[("{job=\"lkalert\"}", 0.1)],
    );
    tests += &expect(
        "job:lkalert_predict_latency_seconds:p99_1m",
        &[("{job=\"lkalert\"}", 0.99)],
    );
    tests += &expect(
        "job_status:lkalert_predict_requests:rate1m",
        &[("{job=\"lkalert\",status=\"200\"}", 2.0)],
    );
    let unit = format!(
        "rule_files:\n  - {}\nevaluation_interval: 15s\ntests:\n  - interval: 15s\n    input_series:\n{input}    promql_expr_test:\n{tests}",
        rules.display()
    );
    let dir = std::env::temp_dir().join(format!("lkalert-promtool-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("rules_test.yml");
    std::fs::write(&file, &unit).unwrap();
    let out = Command::new("promtool")
        .args(["test", "rules", file.to_str().unwrap()])
        .output()
        .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        out.status.success(),
        "promtool test rules:\n{}{}\n{unit}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

// --- the real server ---------------------------------------------------------------------

/// What a real server's `/metrics` holds: series name → label names, and label values.
struct Exported {
    labels: BTreeMap<String, BTreeSet<String>>,
    values: BTreeMap<(String, String), BTreeSet<String>>,
}

fn parse_exposition(text: &str) -> Exported {
    let label = Regex::new(r#"([a-zA-Z_][a-zA-Z0-9_]*)="([^"]*)""#).unwrap();
    let mut out = Exported {
        labels: BTreeMap::new(),
        values: BTreeMap::new(),
    };
    for line in text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
    {
        let end = line.find(['{', ' ']).unwrap();
        let name = line[..end].to_string();
        let names = out.labels.entry(name.clone()).or_default();
        if line[end..].starts_with('{') {
            let close = line.rfind('}').unwrap();
            for c in label.captures_iter(&line[end..close]) {
                names.insert(c[1].to_string());
                out.values
                    .entry((name.clone(), c[1].to_string()))
                    .or_default()
                    .insert(c[2].to_string());
            }
        }
    }
    out
}

/// Starts the embedded default pack, answers one real frame, refuses one bad request, probes
/// every route the deployment files name, and scrapes `/metrics`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_files_name_real_routes_and_the_dashboard_real_metrics() {
    let pack = lkalert::pack::default_pack().unwrap();
    let factory = ModelFactory::load(&pack, &candle_core::Device::Cpu, 1).unwrap();
    // A real model: deadlines far above any machine's time (the answer's timing is not
    // what this test checks).
    let config = server_support::real_model_config(ServerConfig {
        bind: "127.0.0.1:0".parse().unwrap(),
        threads_per_worker: 1,
        ..ServerConfig::default()
    });
    let server = RunningServer::start(config, Arc::new(factory), pack.prompt)
        .await
        .unwrap();
    let base = format!("http://{}", server.addr);
    let client = reqwest::Client::new();

    let sample = &server_support::samples(server_support::CLIP, 1)[0];
    let mut body = server_support::json_body(sample, "deploy-check");
    body["options"] = serde_json::json!({"max_new_tokens": 4});
    let answer = client
        .post(format!("{base}/v1/predict"))
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(answer.status(), 200, "{}", answer.text().await.unwrap());
    let refused = client
        .post(format!("{base}/v1/predict"))
        .json(&serde_json::json!({"frame": "not base64 !", "can": {}}))
        .send()
        .await
        .unwrap();
    assert!(refused.status().is_client_error());

    for path in probe_paths() {
        let r = client.get(format!("{base}{path}")).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
    }
    let metrics = client
        .get(format!("{base}/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    server.shutdown();
    server.wait().await.unwrap();

    let exported = parse_exposition(&metrics);
    check_dashboard(&exported);
    check_adapter_rule(&exported);
}

/// Every HTTP path the deployment files probe or scrape.
fn probe_paths() -> BTreeSet<String> {
    let mut paths = BTreeSet::new();
    let (_, hc) = image_healthcheck();
    paths.insert(url_path(hc.last().unwrap()));
    let prom = yaml("docker/prometheus/prometheus.yml");
    paths.insert(text(&prom, "scrape_configs.0.metrics_path").to_string());
    let deployment: k8s::Deployment = parse_yaml("deploy/k8s/deployment.yaml");
    let c = &deployment.spec.template.spec.containers[0];
    for probe in [&c.startup_probe, &c.liveness_probe, &c.readiness_probe] {
        paths.insert(probe.http_get.path.clone());
    }
    let annotations = &deployment.spec.template.metadata.annotations;
    paths.insert(annotations["prometheus.io/path"].clone());
    // HAProxy's health check.
    let send = haproxy_config()
        .section("backend lkalert")
        .value("http-check send");
    paths.insert(server_option(&send, "uri").expect("http-check send … uri PATH"));
    assert!(paths.contains("/readyz") && paths.contains("/healthz"));
    paths
}

fn url_path(url: &str) -> String {
    let rest = url.strip_prefix("http://").unwrap();
    rest[rest.find('/').unwrap()..].to_string()
}

/// Labels every scraped series carries besides its own: the scrape target's.
const TARGET_LABELS: [&str; 2] = ["job", "instance"];

/// Checks one PromQL query against what the server exports: every `lkalert_*` metric is
/// exported (a recorded series `level:metric:ops` stands for its rule's expression, whose
/// labels are those it keeps), grouping and matchers use real labels, a regex matcher matches
/// a real value, the legend names grouped labels. Returns the metrics used.
fn check_query(
    title: &str,
    expr: &str,
    legend_format: &str,
    exported: &Exported,
    rules: &BTreeMap<String, String>,
) -> BTreeSet<String> {
    let recorded = Regex::new(r"\b[a-z_]+:[a-z0-9_]+:[a-z0-9_]+\b").unwrap();
    let metric = Regex::new(r"\blkalert_[a-z0-9_]+\b").unwrap();
    let by = Regex::new(r"\bby \(([^)]*)\)").unwrap();
    let matcher = Regex::new(r#"([a-z_]+)\s*(=~|!~|!=|=)\s*"([^"]*)""#).unwrap();
    let legend = Regex::new(r"\{\{(\w+)\}\}").unwrap();
    let grouped_in = |expr: &str| -> BTreeSet<String> {
        by.captures_iter(expr)
            .flat_map(|c| {
                c[1].split(',')
                    .map(|l| l.trim().to_string())
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    let mut used = BTreeSet::new();
    let mut labels: BTreeSet<String> = TARGET_LABELS.iter().map(|l| l.to_string()).collect();
    for r in recorded.find_iter(expr) {
        let rule = rules
            .get(r.as_str())
            .unwrap_or_else(|| panic!("{title}: `{}` is not a recording rule", r.as_str()));
        used.extend(check_query(r.as_str(), rule, "", exported, rules));
        // A recorded series keeps the labels its rule groups by (`le` is gone).
        labels.extend(grouped_in(rule).into_iter().filter(|l| l != "le"));
    }
    let plain = recorded.replace_all(expr, "");
    let names: Vec<&str> = metric.find_iter(&plain).map(|m| m.as_str()).collect();
    assert!(
        !names.is_empty() || !used.is_empty(),
        "{title}: `{expr}` names no lkalert metric"
    );
    for name in &names {
        let known = exported.labels.get(*name).unwrap_or_else(|| {
            panic!(
                "{title}: `{name}` is not exported; /metrics has {:?}",
                exported.labels.keys()
            )
        });
        labels.extend(known.iter().cloned());
        used.insert(
            name.trim_end_matches("_bucket")
                .trim_end_matches("_sum")
                .trim_end_matches("_count")
                .to_string(),
        );
    }
    let grouped = grouped_in(expr);
    for l in &grouped {
        assert!(
            labels.contains(l),
            "{title}: `{expr}` groups by `{l}`, not a label of {names:?}"
        );
    }
    for l in legend.captures_iter(legend_format) {
        assert!(
            grouped.contains(&l[1]),
            "{title}: legend {{{{{}}}}} is not grouped by",
            &l[1]
        );
    }
    // Label matchers name real labels, and a regex matcher matches a real value.
    for c in matcher.captures_iter(&plain) {
        let (label, op, value) = (&c[1], &c[2], &c[3]);
        assert!(
            labels.contains(label),
            "{title}: `{expr}` matches on `{label}`"
        );
        if op == "=~" {
            let re = Regex::new(&format!("^(?:{value})$")).unwrap();
            let seen = names
                .iter()
                .filter_map(|n| exported.values.get(&(n.to_string(), label.to_string())))
                .flatten()
                .any(|v| re.is_match(v));
            assert!(
                seen,
                "{title}: `{label}=~\"{value}\"` matches no exported value"
            );
        }
    }
    used
}

fn check_dashboard(exported: &Exported) {
    let rules = recording_rules(RULES);
    // Every rule reads real metrics and labels.
    for (record, expr) in &rules {
        check_query(record, expr, "", exported, &rules);
    }
    let mut used = BTreeSet::new();
    for (title, expr, legend_format) in dashboard_queries() {
        used.extend(check_query(&title, &expr, &legend_format, exported, &rules));
    }
    // The panels the dashboard promises: SPS, latency (HTTP and by stage), queue depth,
    // batch size, refusals, in-flight.
    for name in [
        "lkalert_samples_processed_total",
        "lkalert_samples_per_second",
        "lkalert_http_request_duration_seconds",
        "lkalert_stage_duration_seconds",
        "lkalert_queue_depth",
        "lkalert_batch_size",
        "lkalert_refusals_total",
        "lkalert_in_flight_requests",
    ] {
        assert!(used.contains(name), "the dashboard never shows {name}");
    }
}

fn check_adapter_rule(exported: &Exported) {
    let rules_cm: k8s::ConfigMap = parse_yaml("deploy/k8s/prometheus-adapter-rules.yaml");
    let rules: Yaml = serde_norway::from_str(&rules_cm.data["config.yaml"]).unwrap();
    let rule = at(&rules, "rules.0");
    let series = text(rule, "seriesQuery");
    let metric = series.split('{').next().unwrap();
    assert!(
        exported.labels.contains_key(metric),
        "adapter rule reads unexported {metric}"
    );
    let served_as = text(rule, "name.as");
    assert!(Regex::new(text(rule, "name.matches"))
        .unwrap()
        .is_match(metric));

    let hpa: k8s::Hpa = parse_yaml("deploy/k8s/hpa.yaml");
    let m = &hpa.spec.metrics[0];
    assert_eq!(m.kind, "Pods");
    assert_eq!(
        m.pods.metric.name, served_as,
        "the HPA's metric is not the adapter's"
    );
}

// --- Kubernetes ----------------------------------------------------------------------------

/// The fields of the Kubernetes API these manifests use. `deny_unknown_fields` makes a
/// misspelt or misplaced field (a probe at pod level, `readinesProbe`) fail the parse.
/// Some fields are only parsed (their presence and type is the check), never read.
#[allow(dead_code)]
mod k8s {
    use std::collections::BTreeMap;

    use serde::Deserialize;
    use serde_norway::Value;

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Meta {
        pub name: String,
        #[serde(default)]
        pub labels: BTreeMap<String, String>,
        #[serde(default)]
        pub annotations: BTreeMap<String, String>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct ConfigMap {
        pub api_version: String,
        pub kind: String,
        pub metadata: Meta,
        pub data: BTreeMap<String, String>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct Pvc {
        pub api_version: String,
        pub kind: String,
        pub metadata: Meta,
        pub spec: PvcSpec,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct PvcSpec {
        pub access_modes: Vec<String>,
        pub resources: StorageRequest,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct StorageRequest {
        pub requests: BTreeMap<String, String>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct Deployment {
        pub api_version: String,
        pub kind: String,
        pub metadata: Meta,
        pub spec: DeploymentSpec,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct DeploymentSpec {
        pub replicas: u32,
        pub selector: Selector,
        pub strategy: Value,
        pub template: PodTemplate,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct Selector {
        pub match_labels: BTreeMap<String, String>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct TemplateMeta {
        pub labels: BTreeMap<String, String>,
        #[serde(default)]
        pub annotations: BTreeMap<String, String>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct PodTemplate {
        pub metadata: TemplateMeta,
        pub spec: PodSpec,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct PodSpec {
        pub termination_grace_period_seconds: u64,
        pub security_context: PodSecurity,
        pub containers: Vec<Container>,
        pub volumes: Vec<Volume>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct PodSecurity {
        pub run_as_non_root: bool,
        pub run_as_user: u32,
        pub run_as_group: u32,
        pub fs_group: u32,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct Container {
        pub name: String,
        pub image: String,
        pub args: Vec<String>,
        pub ports: Vec<ContainerPort>,
        pub env_from: Vec<EnvFrom>,
        pub env: Vec<EnvVar>,
        pub resources: Resources,
        pub volume_mounts: Vec<VolumeMount>,
        pub startup_probe: Probe,
        pub liveness_probe: Probe,
        pub readiness_probe: Probe,
        pub lifecycle: Lifecycle,
        pub security_context: ContainerSecurity,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct ContainerPort {
        pub name: String,
        pub container_port: u16,
        pub protocol: String,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct EnvFrom {
        pub config_map_ref: NameRef,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct NameRef {
        pub name: String,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct EnvVar {
        pub name: String,
        pub value_from: EnvSource,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct EnvSource {
        pub secret_key_ref: SecretKeyRef,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct SecretKeyRef {
        pub name: String,
        pub key: String,
        pub optional: bool,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Resources {
        pub requests: Quantities,
        pub limits: Quantities,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Quantities {
        pub cpu: String,
        pub memory: String,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct VolumeMount {
        pub name: String,
        pub mount_path: String,
        #[serde(default)]
        pub read_only: bool,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct Probe {
        pub http_get: HttpGet,
        pub period_seconds: u32,
        #[serde(default = "one_second")]
        pub timeout_seconds: u32,
        pub failure_threshold: u32,
        pub success_threshold: Option<u32>,
    }

    fn one_second() -> u32 {
        1
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct HttpGet {
        pub path: String,
        /// A port name or number.
        pub port: Value,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct Lifecycle {
        pub pre_stop: ExecHandler,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct ExecHandler {
        pub exec: Exec,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Exec {
        pub command: Vec<String>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct ContainerSecurity {
        pub allow_privilege_escalation: bool,
        pub read_only_root_filesystem: bool,
        pub capabilities: Capabilities,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Capabilities {
        pub drop: Vec<String>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct Volume {
        pub name: String,
        pub persistent_volume_claim: Option<PvcSource>,
        pub empty_dir: Option<Value>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct PvcSource {
        pub claim_name: String,
        pub read_only: bool,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct Service {
        pub api_version: String,
        pub kind: String,
        pub metadata: Meta,
        pub spec: ServiceSpec,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct ServiceSpec {
        #[serde(rename = "type")]
        pub kind: String,
        pub selector: BTreeMap<String, String>,
        pub ports: Vec<ServicePort>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct ServicePort {
        pub name: String,
        pub port: u16,
        pub target_port: Value,
        pub protocol: String,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct Hpa {
        pub api_version: String,
        pub kind: String,
        pub metadata: Meta,
        pub spec: HpaSpec,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct HpaSpec {
        pub scale_target_ref: TargetRef,
        pub min_replicas: u32,
        pub max_replicas: u32,
        pub metrics: Vec<MetricSpec>,
        pub behavior: Value,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct TargetRef {
        pub api_version: String,
        pub kind: String,
        pub name: String,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct MetricSpec {
        #[serde(rename = "type")]
        pub kind: String,
        pub pods: PodsMetric,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct PodsMetric {
        pub metric: MetricId,
        pub target: MetricTarget,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct MetricId {
        pub name: String,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct MetricTarget {
        #[serde(rename = "type")]
        pub kind: String,
        pub average_value: String,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct Gateway {
        pub api_version: String,
        pub kind: String,
        pub metadata: Meta,
        pub spec: GatewaySpec,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct GatewaySpec {
        pub gateway_class_name: String,
        pub listeners: Vec<Listener>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Listener {
        pub name: String,
        pub protocol: String,
        pub port: u16,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct HttpRoute {
        pub api_version: String,
        pub kind: String,
        pub metadata: Meta,
        pub spec: HttpRouteSpec,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct HttpRouteSpec {
        pub parent_refs: Vec<ParentRef>,
        pub rules: Vec<RouteRule>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct ParentRef {
        pub name: String,
        pub section_name: String,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct RouteRule {
        pub matches: Vec<RouteMatch>,
        pub backend_refs: Vec<BackendRef>,
        pub timeouts: RouteTimeouts,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct RouteMatch {
        pub path: PathMatch,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct PathMatch {
        #[serde(rename = "type")]
        pub kind: String,
        pub value: String,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct BackendRef {
        pub name: String,
        pub port: u16,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct RouteTimeouts {
        pub request: String,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct BackendTrafficPolicy {
        pub api_version: String,
        pub kind: String,
        pub metadata: Meta,
        pub spec: BackendTrafficPolicySpec,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct BackendTrafficPolicySpec {
        pub target_refs: Vec<PolicyTargetRef>,
        pub load_balancer: LoadBalancer,
        pub health_check: HealthCheck,
        pub retry: Retry,
        pub timeout: PolicyTimeout,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct PolicyTargetRef {
        pub group: String,
        pub kind: String,
        pub name: String,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct LoadBalancer {
        #[serde(rename = "type")]
        pub kind: String,
        pub consistent_hash: ConsistentHash,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct ConsistentHash {
        #[serde(rename = "type")]
        pub kind: String,
        pub header: NameRef,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct HealthCheck {
        pub active: ActiveHealthCheck,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct ActiveHealthCheck {
        #[serde(rename = "type")]
        pub kind: String,
        pub http: HttpHealthCheck,
        pub interval: String,
        pub timeout: String,
        pub unhealthy_threshold: u32,
        pub healthy_threshold: u32,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct HttpHealthCheck {
        pub path: String,
        pub method: String,
        pub expected_statuses: Vec<u16>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct Retry {
        pub num_retries: u32,
        pub retry_on: RetryOn,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct RetryOn {
        pub triggers: Vec<String>,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct PolicyTimeout {
        pub tcp: TcpTimeout,
    }

    #[derive(Deserialize)]
    #[serde(deny_unknown_fields, rename_all = "camelCase")]
    pub struct TcpTimeout {
        pub connect_timeout: String,
    }
}

/// A Kubernetes quantity (`4`, `500m`, `16Gi`) as a number.
fn quantity(q: &str) -> f64 {
    let units = [
        ("m", 1e-3),
        ("Ki", 1024.0),
        ("Mi", 1048576.0),
        ("Gi", 1073741824.0),
    ];
    for (suffix, scale) in units {
        if let Some(n) = q.strip_suffix(suffix) {
            return n.parse::<f64>().unwrap() * scale;
        }
    }
    q.parse()
        .unwrap_or_else(|_| panic!("`{q}` is not a quantity"))
}

fn assert_type(api_version: &str, kind: &str, expected: (&str, &str), file: &str) {
    assert_eq!((api_version, kind), expected, "{file}");
}

fn dns_label(name: &str) -> bool {
    Regex::new(r"^[a-z0-9]([-a-z0-9]*[a-z0-9])?$")
        .unwrap()
        .is_match(name)
        && name.len() <= 63
}

#[test]
fn the_deployment_probes_drains_and_mounts_as_the_service_needs() {
    let file = "deploy/k8s/deployment.yaml";
    let d: k8s::Deployment = parse_yaml(file);
    assert_type(&d.api_version, &d.kind, ("apps/v1", "Deployment"), file);
    assert!(dns_label(&d.metadata.name));
    let pod = &d.spec.template;
    for (k, v) in &d.spec.selector.match_labels {
        assert_eq!(
            pod.metadata.labels.get(k),
            Some(v),
            "selector {k} not on the pods"
        );
    }
    let spec = &pod.spec;
    assert_eq!(spec.containers.len(), 1);
    let c = &spec.containers[0];
    assert_eq!(c.args, exec_form(&dockerfile_last("CMD")));

    // Probes: the real routes, on the port the service binds.
    let cm: k8s::ConfigMap = parse_yaml("deploy/k8s/configmap.yaml");
    let bind_port = port_of(&cm.data["LKALERT_BIND"]);
    let http = c
        .ports
        .iter()
        .find(|p| p.container_port == bind_port)
        .unwrap();
    assert_eq!(http.protocol, "TCP");
    assert_eq!(c.readiness_probe.http_get.path, "/readyz");
    assert_eq!(c.liveness_probe.http_get.path, "/healthz");
    assert_eq!(c.startup_probe.http_get.path, "/healthz");
    for probe in [&c.startup_probe, &c.liveness_probe, &c.readiness_probe] {
        assert_eq!(probe.http_get.port.as_str(), Some(http.name.as_str()));
        assert!(probe.timeout_seconds <= probe.period_seconds);
    }
    assert_eq!(
        pod.metadata.annotations["prometheus.io/port"],
        bind_port.to_string()
    );

    // Termination: the preStop pause and the service's whole shutdown fit in the pod's grace.
    let grace: u64 = cm.data["LKALERT_GRACE_PERIOD_S"].parse().unwrap();
    let pause: u64 = match c.lifecycle.pre_stop.exec.command.as_slice() {
        [sleep, s] if sleep == "sleep" => s.parse().unwrap(),
        other => panic!("preStop is not a sleep: {other:?}"),
    };
    assert!(spec.termination_grace_period_seconds > pause + grace);

    // Settings from the ConfigMap; keys from an optional Secret.
    assert_eq!(c.env_from[0].config_map_ref.name, cm.metadata.name);
    assert_eq!(c.env[0].name, "LKALERT_API_KEYS");
    assert!(c.env[0].value_from.secret_key_ref.optional);

    // Resources: requests within limits; compute threads match the CPU request.
    let r = &c.resources;
    assert!(quantity(&r.requests.cpu) <= quantity(&r.limits.cpu));
    assert!(quantity(&r.requests.memory) <= quantity(&r.limits.memory));
    let threads: f64 = cm.data["LKALERT_THREADS_PER_WORKER"].parse().unwrap();
    let workers: f64 = cm.data["LKALERT_WORKERS"].parse().unwrap();
    assert_eq!(threads * workers, quantity(&r.requests.cpu));

    // The pack volume, read-only at the image's /models, from the claim in pvc.yaml.
    let pvc: k8s::Pvc = parse_yaml("deploy/k8s/pvc.yaml");
    assert_type(
        &pvc.api_version,
        &pvc.kind,
        ("v1", "PersistentVolumeClaim"),
        "pvc.yaml",
    );
    assert!(pvc.spec.access_modes.contains(&"ReadOnlyMany".to_string()));
    assert!(quantity(&pvc.spec.resources.requests["storage"]) > 0.0);
    let mount = c
        .volume_mounts
        .iter()
        .find(|m| m.mount_path == "/models")
        .unwrap();
    assert!(mount.read_only);
    let volume = spec.volumes.iter().find(|v| v.name == mount.name).unwrap();
    let claim = volume.persistent_volume_claim.as_ref().unwrap();
    assert_eq!(claim.claim_name, pvc.metadata.name);
    assert!(cm.data["LKALERT_MODEL_PACK"].starts_with("/models/"));
    for m in &c.volume_mounts {
        assert!(
            spec.volumes.iter().any(|v| v.name == m.name),
            "no volume {}",
            m.name
        );
    }
    // A read-only root needs a writable /tmp.
    assert!(c.security_context.read_only_root_filesystem);
    let tmp = c
        .volume_mounts
        .iter()
        .find(|m| m.mount_path == "/tmp")
        .unwrap();
    assert!(spec
        .volumes
        .iter()
        .any(|v| v.name == tmp.name && v.empty_dir.is_some()));

    // The image's non-root user.
    let uid: u32 = dockerfile_last("USER")
        .split(':')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!(spec.security_context.run_as_non_root);
    assert_eq!(spec.security_context.run_as_user, uid);
    assert!(!c.security_context.allow_privilege_escalation);
    assert_eq!(c.security_context.capabilities.drop, ["ALL"]);
}

#[test]
fn the_service_and_autoscaler_point_at_the_deployment() {
    let d: k8s::Deployment = parse_yaml("deploy/k8s/deployment.yaml");
    let c = &d.spec.template.spec.containers[0];

    let file = "deploy/k8s/service.yaml";
    let s: k8s::Service = parse_yaml(file);
    assert_type(&s.api_version, &s.kind, ("v1", "Service"), file);
    assert_eq!(s.spec.kind, "ClusterIP");
    for (k, v) in &s.spec.selector {
        assert_eq!(
            d.spec.template.metadata.labels.get(k),
            Some(v),
            "service selector {k}"
        );
    }
    let target = s.spec.ports[0].target_port.as_str().unwrap();
    assert!(
        c.ports.iter().any(|p| p.name == target),
        "targetPort {target}"
    );
    assert!(s.spec.ports[0].port > 0);
    assert_eq!(s.spec.ports[0].protocol, "TCP");
    assert!(!s.spec.ports[0].name.is_empty());

    let file = "deploy/k8s/hpa.yaml";
    let h: k8s::Hpa = parse_yaml(file);
    assert_type(
        &h.api_version,
        &h.kind,
        ("autoscaling/v2", "HorizontalPodAutoscaler"),
        file,
    );
    let t = &h.spec.scale_target_ref;
    assert_eq!(
        (t.api_version.as_str(), t.kind.as_str()),
        ("apps/v1", "Deployment")
    );
    assert_eq!(t.name, d.metadata.name);
    assert!(h.spec.min_replicas >= 1 && h.spec.min_replicas <= h.spec.max_replicas);
    assert!(h.spec.min_replicas <= d.spec.replicas.max(h.spec.min_replicas));
    let m = &h.spec.metrics[0].pods;
    assert_eq!(m.target.kind, "AverageValue");
    // Scale before /readyz drops a pod at its queue high-water mark.
    let cm: k8s::ConfigMap = parse_yaml("deploy/k8s/configmap.yaml");
    let high_water: f64 = cm.data["LKALERT_QUEUE_HIGH_WATER"].parse().unwrap();
    assert!(quantity(&m.target.average_value) < high_water);
    assert!(h.spec.behavior.get("scaleDown").is_some());

    let cm_file = "deploy/k8s/configmap.yaml";
    assert_type(&cm.api_version, &cm.kind, ("v1", "ConfigMap"), cm_file);
    let rules: k8s::ConfigMap = parse_yaml("deploy/k8s/prometheus-adapter-rules.yaml");
    assert_type(
        &rules.api_version,
        &rules.kind,
        ("v1", "ConfigMap"),
        "adapter rules",
    );
    for name in [
        &cm.metadata.name,
        &rules.metadata.name,
        &s.metadata.name,
        &h.metadata.name,
    ] {
        assert!(dns_label(name), "{name}");
    }
}

/// The Gateway API route and Envoy Gateway's policy: each request placed on a pod by the
/// hash of the same header HAProxy hashes, dead pods dropped by /readyz, retries only where
/// no connection was made; the recording rules are docker's.
#[test]
fn the_gateway_places_requests_by_vehicle_on_the_service_pods() {
    let d: k8s::Deployment = parse_yaml("deploy/k8s/deployment.yaml");
    let s: k8s::Service = parse_yaml("deploy/k8s/service.yaml");

    let file = "deploy/k8s/gateway.yaml";
    let g: k8s::Gateway = parse_yaml(file);
    assert_type(
        &g.api_version,
        &g.kind,
        ("gateway.networking.k8s.io/v1", "Gateway"),
        file,
    );
    let listener = &g.spec.listeners[0];
    assert_eq!(listener.protocol, "HTTP");

    let file = "deploy/k8s/httproute.yaml";
    let r: k8s::HttpRoute = parse_yaml(file);
    assert_type(
        &r.api_version,
        &r.kind,
        ("gateway.networking.k8s.io/v1", "HTTPRoute"),
        file,
    );
    let parent = &r.spec.parent_refs[0];
    assert_eq!(parent.name, g.metadata.name);
    assert_eq!(parent.section_name, listener.name);
    let rule = &r.spec.rules[0];
    assert_eq!(rule.matches[0].path.kind, "PathPrefix");
    assert_eq!(rule.matches[0].path.value, "/");
    // To the Service (kept: its endpoints are the ready pods), on its port.
    assert_eq!(rule.backend_refs[0].name, s.metadata.name);
    assert_eq!(rule.backend_refs[0].port, s.spec.ports[0].port);
    let cm: k8s::ConfigMap = parse_yaml("deploy/k8s/configmap.yaml");
    let deadline: u64 = cm.data["LKALERT_DEFAULT_DEADLINE_MS"].parse().unwrap();
    let request = haproxy_ms(&rule.timeouts.request);
    assert!(request > deadline && request <= 10_000);

    let file = "deploy/k8s/backend-traffic-policy.yaml";
    let p: k8s::BackendTrafficPolicy = parse_yaml(file);
    assert_type(
        &p.api_version,
        &p.kind,
        ("gateway.envoyproxy.io/v1alpha1", "BackendTrafficPolicy"),
        file,
    );
    let target = &p.spec.target_refs[0];
    assert_eq!(
        (
            target.group.as_str(),
            target.kind.as_str(),
            target.name.as_str()
        ),
        (
            "gateway.networking.k8s.io",
            "HTTPRoute",
            r.metadata.name.as_str()
        )
    );
    let lb = &p.spec.load_balancer;
    assert_eq!(lb.kind, "ConsistentHash");
    assert_eq!(lb.consistent_hash.kind, "Header");
    // The same header HAProxy hashes (header names are case-insensitive).
    let haproxy = haproxy_config().section("backend lkalert").value("balance");
    assert_eq!(
        format!("hdr({})", lb.consistent_hash.header.name).to_lowercase(),
        haproxy.to_lowercase()
    );
    assert_eq!(lb.consistent_hash.header.name, "X-Vehicle-Id");

    // The readiness route, fast: a dead pod leaves within about a second.
    let hc = &p.spec.health_check.active;
    assert_eq!(hc.kind, "HTTP");
    let readiness = &d.spec.template.spec.containers[0].readiness_probe;
    assert_eq!(hc.http.path, readiness.http_get.path);
    assert_eq!(hc.http.path, "/readyz");
    assert_eq!(hc.http.method, "GET");
    assert_eq!(hc.http.expected_statuses, [200]);
    let detect =
        haproxy_ms(&hc.interval) * u64::from(hc.unhealthy_threshold) + haproxy_ms(&hc.timeout);
    assert!(detect <= 1500, "a dead pod stays {detect} ms");

    // Retries only where the request never reached a pod.
    for trigger in &p.spec.retry.retry_on.triggers {
        assert!(
            ["connect-failure", "refused-stream"].contains(&trigger.as_str()),
            "retries on {trigger}"
        );
    }
    assert!(p.spec.retry.num_retries >= 1);
    assert!(haproxy_ms(&p.spec.timeout.tcp.connect_timeout) <= 1000);

    // Prometheus: every pod by annotation, and the same recording rules as compose's.
    let annotations = &d.spec.template.metadata.annotations;
    assert_eq!(annotations["prometheus.io/scrape"], "true");
    let rules: k8s::ConfigMap = parse_yaml("deploy/k8s/prometheus-rules.yaml");
    assert_type(
        &rules.api_version,
        &rules.kind,
        ("v1", "ConfigMap"),
        "prometheus-rules.yaml",
    );
    assert_eq!(rules.data.len(), 1);
    assert_eq!(rules.data["lkalert.rules.yml"], read(RULES));
    for name in [
        &g.metadata.name,
        &r.metadata.name,
        &p.metadata.name,
        &rules.metadata.name,
    ] {
        assert!(dns_label(name), "{name}");
    }
}

#[test]
fn kustomize_lists_every_manifest_and_builds_them() {
    let k = yaml("deploy/k8s/kustomization.yaml");
    let listed: BTreeSet<String> = strings(&k, "resources").into_iter().collect();
    let on_disk: BTreeSet<String> = std::fs::read_dir(repo("deploy/k8s"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.ends_with(".yaml"))
        // The adapter's rule belongs in the adapter's own release, not this namespace.
        .filter(|n| n != "kustomization.yaml" && n != "prometheus-adapter-rules.yaml")
        .collect();
    assert_eq!(listed, on_disk);

    match Command::new("kubectl")
        .arg("kustomize")
        .arg(repo("deploy/k8s"))
        .output()
    {
        Ok(out) => {
            assert!(
                out.status.success(),
                "{}",
                String::from_utf8_lossy(&out.stderr)
            );
            let built = String::from_utf8(out.stdout).unwrap();
            let kinds: BTreeSet<String> = serde_norway::Deserializer::from_str(&built)
                .map(|doc| {
                    let v = Yaml::deserialize(doc).unwrap();
                    text(&v, "kind").to_string()
                })
                .collect();
            let expected = [
                "BackendTrafficPolicy",
                "ConfigMap",
                "Deployment",
                "Gateway",
                "HTTPRoute",
                "HorizontalPodAutoscaler",
                "PersistentVolumeClaim",
                "Service",
            ];
            assert_eq!(kinds, expected.iter().map(|s| s.to_string()).collect());
        }
        Err(_) => eprintln!("kubectl not installed: `kubectl kustomize` not run"),
    }
}

// --- .dockerignore and host-check.sh ----------------------------------------------------------

/// Whether the build context keeps `path`, by .dockerignore's rules (last match wins). The file
/// uses only plain paths and `**/name`; anything else fails here rather than be misread.
fn in_build_context(rules: &[(bool, String)], path: &str) -> bool {
    let mut kept = true;
    for (exclude, pattern) in rules {
        let hit = match pattern.strip_prefix("**/") {
            Some(name) => path.split('/').any(|c| c == name),
            None => path == pattern || path.starts_with(&format!("{pattern}/")),
        };
        if hit {
            kept = !exclude;
        }
    }
    kept
}

fn dockerignore() -> Vec<(bool, String)> {
    read(".dockerignore")
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| {
            let (exclude, p) = match l.strip_prefix('!') {
                Some(p) => (false, p),
                None => (true, l),
            };
            let plain = p.strip_prefix("**/").unwrap_or(p);
            assert!(
                !plain.contains(['*', '?', '[']) && !p.ends_with('/'),
                ".dockerignore: `{l}` is beyond the rules this test reads"
            );
            (exclude, p.to_string())
        })
        .collect()
}

fn files_under(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            files_under(&p, out);
        } else {
            out.push(p);
        }
    }
}

#[test]
fn the_build_context_holds_what_cargo_build_reads_and_nothing_heavy() {
    let rules = dockerignore();
    let root = repo("");
    let mut needed = vec![repo("Cargo.toml"), repo("Cargo.lock")];
    // Sources, bench targets named in Cargo.toml, and the default pack's embedded fixtures.
    for dir in ["src", "benches", "examples", "tests/fixtures/vlm"] {
        files_under(&repo(dir), &mut needed);
    }
    for file in needed {
        let rel = file
            .strip_prefix(&root)
            .unwrap()
            .to_str()
            .unwrap()
            .to_string();
        assert!(
            in_build_context(&rules, &rel),
            "the build context lacks {rel}"
        );
    }
    for excluded in [
        "target/debug/lkalert",
        ".git/HEAD",
        "tools/lanenet/x.py",
        "tests/server_api.rs",
        "tests/fixtures/lanenet/x.safetensors",
        "src/x/__pycache__/y.pyc",
    ] {
        assert!(
            !in_build_context(&rules, excluded),
            "{excluded} is sent to the engine"
        );
    }
    // Whatever the sources embed from outside src/ (`concat!(env!("CARGO_MANIFEST_DIR"), "/…")`)
    // is in the context too.
    let embed = Regex::new(r#"env!\("CARGO_MANIFEST_DIR"\),\s*"/([^"]+)""#).unwrap();
    let mut sources = Vec::new();
    files_under(&repo("src"), &mut sources);
    let mut embedded = 0;
    for source in sources
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "rs"))
    {
        let code = std::fs::read_to_string(source).unwrap();
        for c in embed.captures_iter(&code) {
            let prefix = c[1].trim_end_matches('/');
            assert!(
                repo(prefix).exists(),
                "{} embeds a missing {prefix}",
                source.display()
            );
            // A folder of fixtures, or one file.
            let mut files = Vec::new();
            if repo(prefix).is_dir() {
                files_under(&repo(prefix), &mut files);
            } else {
                files.push(repo(prefix));
            }
            for f in files {
                let rel = f.strip_prefix(&root).unwrap().to_str().unwrap().to_string();
                assert!(
                    in_build_context(&rules, &rel),
                    "the build context lacks embedded {rel}"
                );
            }
            embedded += 1;
        }
    }
    assert!(
        embedded > 0,
        "found no embedded files (the default pack embeds its fixtures)"
    );
}

#[test]
fn check_script_runs_the_image_start_commands_on_the_host() {
    // The binary cargo built for this test run: same `--bin lkalert`, dev profile.
    let out = Command::new("bash")
        .arg(repo("docker/host-check.sh"))
        .env("LKALERT_CHECK_BINARY", env!("CARGO_BIN_EXE_lkalert"))
        .output()
        .expect("running docker/host-check.sh with bash");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "host-check.sh failed:\n{stdout}\n{stderr}"
    );
    for step in [
        "start: lkalert serve",
        "healthcheck: lkalert healthcheck --url http://127.0.0.1:",
        "probe: /readyz -> 200",
        "exit: status 0 after SIGTERM",
        "check: ok",
    ] {
        assert!(stdout.contains(step), "no `{step}` in:\n{stdout}");
    }
}
