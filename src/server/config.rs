//! Service configuration: CLI flags, each with an environment-variable fallback, over an
//! optional TOML file, over built-in defaults (flag > env > file > default).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Deserialize;

/// Every setting of the service, with defaults sized for the 1–3 s alert horizon.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    pub bind: SocketAddr,
    /// Model worker threads.
    pub workers: usize,
    /// Compute threads each worker's model may use (given to the pipeline when it is built).
    pub threads_per_worker: usize,
    pub max_batch_size: usize,
    /// How long a worker waits for a batch to fill after its first item, ms.
    pub max_wait_ms: u64,
    pub queue_capacity: usize,
    /// `/readyz` reports not ready at or above this many queued requests.
    pub queue_high_water: usize,
    /// Deadline of a request that gives none: the middle of the 1–3 s alert horizon.
    pub default_deadline_ms: u64,
    pub max_deadline_ms: u64,
    pub max_body_bytes: usize,
    /// Bytes all request bodies being read or handled may hold at once; a request that would
    /// exceed it is refused with 503 before its body is read.
    pub max_inflight_body_bytes: usize,
    pub max_image_bytes: usize,
    pub max_image_width: u32,
    pub max_image_height: u32,
    pub max_image_pixels: u64,
    /// Items in one `/v1/predict/batch` call.
    pub max_batch_items: usize,
    /// `max_new_tokens` of a request that gives none.
    pub default_max_new_tokens: usize,
    /// Bearer API keys; empty means no authentication.
    pub api_keys: Vec<String>,
    /// `/healthz`, `/readyz` and `/metrics` need no key even when keys are set.
    pub auth_exempt_probes: bool,
    /// Everything after SIGTERM fits in this, s: the unready phase, finishing accepted work,
    /// answering what cannot finish with 503, and the workers' exit.
    pub grace_period_s: u64,
    /// After SIGTERM, `/readyz` answers 503 for this long while requests are still accepted,
    /// so load balancers stop routing here before the listener closes, ms (at most a quarter
    /// of the grace period).
    pub unready_before_close_ms: u64,
    /// `Retry-After` sent with 503 answers, s.
    pub retry_after_s: u64,
    /// Admit a request to the model only when it is expected to be answered within this
    /// multiple of what it would take on an idle service; 0 turns it off (the deadline alone
    /// decides). Keeps latency short under overload, at the price of refusing (or answering
    /// degraded) some requests in bursts below capacity. On by default (2): an alert is worth
    /// something only inside the 1–3 s before the failure, so the CAN rule's answer now beats
    /// the model's a second later.
    pub max_latency_factor: f64,
    /// When a request that does not say may be answered by the CAN rule instead of the model.
    pub degraded: crate::server::degraded::DegradedMode,
    /// Threads of the guidance tier: LaneNet alone, answering a degraded guided request from
    /// its masks and the CAN signals when the masks can be had in time (`guidance_tier`).
    pub guidance_tier_threads: TierThreads,
    /// A vehicle's answers are averaged over this many ms of its frames (unless the pack says).
    pub smoothing_window_ms: u64,
    /// A vehicle's alert turns off this far below where it turns on (unless the pack says).
    pub alert_off_margin: f32,
    /// Vehicles whose stream state is kept; at the cap the least recently seen are forgotten.
    pub max_vehicles: usize,
    /// A vehicle not heard from for this long is forgotten, s.
    pub vehicle_idle_s: u64,
    /// A frame stamped further ahead of the server's clock than this is refused 422, ms.
    pub max_clock_ahead_ms: u64,
    /// Names this replica in every answer's `X-Lkalert-Replica` header (default: the host
    /// name), so a client behind a balancer can tell which replica answered.
    pub replica_id: Option<String>,
    pub log_json: bool,
}

/// Threads of the guidance tier (`--guidance-tier-threads`): `auto` or a number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TierThreads {
    /// One thread, or none when the pack's LaneNet is random (its masks would only mislead).
    #[default]
    Auto,
    /// This many (0: off).
    Count(usize),
}

impl TierThreads {
    /// The threads to start for a pack whose LaneNet is (or is not) random.
    pub fn resolve(self, random_lanenet: bool) -> usize {
        match self {
            TierThreads::Auto => usize::from(!random_lanenet),
            TierThreads::Count(n) => n,
        }
    }
}

impl std::str::FromStr for TierThreads {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "auto" => Ok(TierThreads::Auto),
            n => n
                .parse()
                .map(TierThreads::Count)
                .map_err(|_| format!("{s:?}: expected `auto` or a number of threads (0: off)")),
        }
    }
}

impl<'de> Deserialize<'de> for TierThreads {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Count(usize),
            Word(String),
        }
        match Raw::deserialize(d)? {
            Raw::Count(n) => Ok(TierThreads::Count(n)),
            Raw::Word(w) => w.parse().map_err(serde::de::Error::custom),
        }
    }
}

/// The default latency factor: accepted answers within about twice an idle service's time
/// under any load (BENCHMARKS.md, "Overload").
pub const DEFAULT_MAX_LATENCY_FACTOR: f64 = 2.0;

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            bind: SocketAddr::from(([127, 0, 0, 1], 8080)),
            workers: 1,
            threads_per_worker: std::thread::available_parallelism().map_or(1, |n| n.get()),
            max_batch_size: 8,
            max_wait_ms: 5,
            queue_capacity: 64,
            queue_high_water: 48,
            default_deadline_ms: 2000,
            max_deadline_ms: 30_000,
            max_body_bytes: 16 << 20,
            max_inflight_body_bytes: 256 << 20,
            max_image_bytes: 8 << 20,
            max_image_width: 4096,
            max_image_height: 4096,
            max_image_pixels: 4096 * 2160,
            max_batch_items: 32,
            default_max_new_tokens: 48,
            api_keys: Vec::new(),
            auth_exempt_probes: true,
            grace_period_s: 30,
            unready_before_close_ms: 2000,
            retry_after_s: 1,
            max_latency_factor: DEFAULT_MAX_LATENCY_FACTOR,
            degraded: Default::default(),
            guidance_tier_threads: TierThreads::Auto,
            smoothing_window_ms: (crate::model::smoothing::DEFAULT_WINDOW_S * 1000.0) as u64,
            alert_off_margin: crate::model::smoothing::DEFAULT_OFF_MARGIN,
            max_vehicles: 100_000,
            vehicle_idle_s: 300,
            max_clock_ahead_ms: 30_000,
            replica_id: None,
            log_json: false,
        }
    }
}

impl ServerConfig {
    /// The smoothing of vehicle streams: the pack's values, the rest from these settings.
    pub fn smoothing(&self, model: &crate::model::ModelInfo) -> crate::server::streams::Smoothing {
        crate::server::streams::Smoothing::resolve(
            model.smoothing,
            model.alert_threshold,
            self.smoothing_window_ms as f64 / 1000.0,
            self.alert_off_margin,
        )
    }

    pub fn from_toml_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config file {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("parsing config file {}", path.display()))
    }

    /// Rejects settings the service cannot run with, naming the setting.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("workers", self.workers),
            ("threads_per_worker", self.threads_per_worker),
            ("max_batch_size", self.max_batch_size),
            ("queue_capacity", self.queue_capacity),
            ("queue_high_water", self.queue_high_water),
            ("max_batch_items", self.max_batch_items),
            ("default_max_new_tokens", self.default_max_new_tokens),
            ("max_body_bytes", self.max_body_bytes),
            ("max_inflight_body_bytes", self.max_inflight_body_bytes),
            ("max_image_bytes", self.max_image_bytes),
            ("max_vehicles", self.max_vehicles),
        ];
        for (name, value) in positive {
            if value == 0 {
                bail!("config `{name}` must be at least 1");
            }
        }
        if self.default_deadline_ms == 0 || self.default_deadline_ms > self.max_deadline_ms {
            bail!(
                "config `default_deadline_ms` = {} must be between 1 and `max_deadline_ms` = {}",
                self.default_deadline_ms,
                self.max_deadline_ms
            );
        }
        if self.smoothing_window_ms == 0 || self.smoothing_window_ms > 60_000 {
            bail!(
                "config `smoothing_window_ms` = {} must be between 1 and 60000",
                self.smoothing_window_ms
            );
        }
        if !(0.0..=1.0).contains(&self.alert_off_margin) {
            bail!(
                "config `alert_off_margin` = {} must be between 0 and 1",
                self.alert_off_margin
            );
        }
        if let TierThreads::Count(n) = self.guidance_tier_threads {
            if n > 64 {
                bail!("config `guidance_tier_threads` = {n} must be `auto` or 0 to 64");
            }
        }
        if self.grace_period_s == 0 {
            bail!("config `grace_period_s` must be at least 1");
        }
        if self.vehicle_idle_s == 0 {
            bail!("config `vehicle_idle_s` must be at least 1");
        }
        if let Some(id) = &self.replica_id {
            if id.is_empty() || axum::http::HeaderValue::from_str(id).is_err() {
                bail!("config `replica_id` = {id:?} must be non-empty visible ASCII (it is sent in a header)");
            }
        }
        let f = self.max_latency_factor;
        if !f.is_finite() || !(f == 0.0 || (1.0..=1000.0).contains(&f)) {
            bail!(
                "config `max_latency_factor` = {f} must be 0 (off) or from 1 to 1000: no request is answered faster than on an idle service"
            );
        }
        if self.unready_before_close_ms.saturating_mul(4) > self.grace_period_s.saturating_mul(1000)
        {
            bail!(
                "config `unready_before_close_ms` = {} is above a quarter of `grace_period_s` = {}: too little of the grace period would be left to finish accepted work",
                self.unready_before_close_ms,
                self.grace_period_s
            );
        }
        if self.max_inflight_body_bytes < self.max_body_bytes {
            bail!(
                "config `max_inflight_body_bytes` = {} is below `max_body_bytes` = {}: a full-size body could never be read",
                self.max_inflight_body_bytes,
                self.max_body_bytes
            );
        }
        if self.max_batch_items > self.queue_capacity {
            bail!(
                "config `max_batch_items` = {} exceeds `queue_capacity` = {}: such a batch could never be queued",
                self.max_batch_items,
                self.queue_capacity
            );
        }
        if self.api_keys.iter().any(|k| k.trim().len() < 16) {
            bail!("config `api_keys`: every key must be at least 16 characters");
        }
        Ok(())
    }
}

/// The command-line flags; every one falls back to an environment variable.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConfigArgs {
    /// TOML file with any of the settings below (flags and env vars override it).
    #[arg(long, env = "LKALERT_CONFIG")]
    pub config: Option<PathBuf>,
    /// Address to listen on.
    #[arg(long, env = "LKALERT_BIND")]
    pub bind: Option<SocketAddr>,
    /// Model worker threads.
    #[arg(long, env = "LKALERT_WORKERS")]
    pub workers: Option<usize>,
    /// Compute threads per worker.
    #[arg(long, env = "LKALERT_THREADS_PER_WORKER")]
    pub threads_per_worker: Option<usize>,
    /// Largest batch a worker runs.
    #[arg(long, env = "LKALERT_MAX_BATCH_SIZE")]
    pub max_batch_size: Option<usize>,
    /// Milliseconds a worker waits for a batch to fill.
    #[arg(long, env = "LKALERT_MAX_WAIT_MS")]
    pub max_wait_ms: Option<u64>,
    /// Requests that may wait for a worker; more are refused with 503.
    #[arg(long, env = "LKALERT_QUEUE_CAPACITY")]
    pub queue_capacity: Option<usize>,
    /// Queued requests at which /readyz turns not ready.
    #[arg(long, env = "LKALERT_QUEUE_HIGH_WATER")]
    pub queue_high_water: Option<usize>,
    /// Deadline of a request that gives none, ms.
    #[arg(long, env = "LKALERT_DEFAULT_DEADLINE_MS")]
    pub default_deadline_ms: Option<u64>,
    /// Largest deadline a request may ask for, ms.
    #[arg(long, env = "LKALERT_MAX_DEADLINE_MS")]
    pub max_deadline_ms: Option<u64>,
    /// Largest request body, bytes.
    #[arg(long, env = "LKALERT_MAX_BODY_BYTES")]
    pub max_body_bytes: Option<usize>,
    /// Bytes all request bodies in flight may hold at once.
    #[arg(long, env = "LKALERT_MAX_INFLIGHT_BODY_BYTES")]
    pub max_inflight_body_bytes: Option<usize>,
    /// Largest encoded frame, bytes.
    #[arg(long, env = "LKALERT_MAX_IMAGE_BYTES")]
    pub max_image_bytes: Option<usize>,
    /// Largest frame width, pixels.
    #[arg(long, env = "LKALERT_MAX_IMAGE_WIDTH")]
    pub max_image_width: Option<u32>,
    /// Largest frame height, pixels.
    #[arg(long, env = "LKALERT_MAX_IMAGE_HEIGHT")]
    pub max_image_height: Option<u32>,
    /// Largest frame area, pixels.
    #[arg(long, env = "LKALERT_MAX_IMAGE_PIXELS")]
    pub max_image_pixels: Option<u64>,
    /// Items in one batch call.
    #[arg(long, env = "LKALERT_MAX_BATCH_ITEMS")]
    pub max_batch_items: Option<usize>,
    /// Generated tokens of a request that gives no max_new_tokens.
    #[arg(long, env = "LKALERT_DEFAULT_MAX_NEW_TOKENS")]
    pub default_max_new_tokens: Option<usize>,
    /// Bearer API keys, comma-separated (none: no authentication).
    #[arg(
        long,
        env = "LKALERT_API_KEYS",
        value_delimiter = ',',
        hide_env_values = true
    )]
    pub api_keys: Option<Vec<String>>,
    /// Whether /healthz, /readyz and /metrics are open without a key.
    #[arg(long, env = "LKALERT_AUTH_EXEMPT_PROBES")]
    pub auth_exempt_probes: Option<bool>,
    /// Seconds from SIGTERM to exit: unready phase, accepted work finished, the rest refused.
    #[arg(long, env = "LKALERT_GRACE_PERIOD_S")]
    pub grace_period_s: Option<u64>,
    /// Milliseconds after SIGTERM during which /readyz is 503 but requests are still served.
    #[arg(long, env = "LKALERT_UNREADY_BEFORE_CLOSE_MS")]
    pub unready_before_close_ms: Option<u64>,
    /// Retry-After of 503 answers, s.
    #[arg(long, env = "LKALERT_RETRY_AFTER_S")]
    pub retry_after_s: Option<u64>,
    /// Admit to the model only requests expected within this multiple of an idle service's
    /// latency; the rest get the CAN rule's answer or 503 (0: off, the deadline alone decides;
    /// default 2).
    #[arg(long, env = "LKALERT_MAX_LATENCY_FACTOR")]
    pub max_latency_factor: Option<f64>,
    /// When requests that do not say may get a degraded answer from the CAN rule.
    #[arg(long, env = "LKALERT_DEGRADED", value_enum)]
    pub degraded: Option<crate::server::degraded::DegradedMode>,
    /// Threads of the guidance tier, which answers degraded guided requests from LaneNet's
    /// masks and the CAN signals when the masks can be had in time: a number (0: off), or
    /// `auto` (the default: 1, or off when the pack's LaneNet is random, whose masks mean
    /// nothing).
    #[arg(long, env = "LKALERT_GUIDANCE_TIER_THREADS")]
    pub guidance_tier_threads: Option<TierThreads>,
    /// Milliseconds of a vehicle's frames its smoothed probability averages (unless the pack says).
    #[arg(long, env = "LKALERT_SMOOTHING_WINDOW_MS")]
    pub smoothing_window_ms: Option<u64>,
    /// How far below the on threshold a vehicle's alert turns off (unless the pack says).
    #[arg(long, env = "LKALERT_ALERT_OFF_MARGIN")]
    pub alert_off_margin: Option<f32>,
    /// Vehicles whose stream state is kept.
    #[arg(long, env = "LKALERT_MAX_VEHICLES")]
    pub max_vehicles: Option<usize>,
    /// Seconds after which a silent vehicle's stream state is forgotten.
    #[arg(long, env = "LKALERT_VEHICLE_IDLE_S")]
    pub vehicle_idle_s: Option<u64>,
    /// Milliseconds a frame's timestamp may be ahead of the server's clock (more: 422).
    #[arg(long, env = "LKALERT_MAX_CLOCK_AHEAD_MS")]
    pub max_clock_ahead_ms: Option<u64>,
    /// This replica's name in the X-Lkalert-Replica answer header (default: the host name).
    #[arg(long, env = "LKALERT_REPLICA_ID")]
    pub replica_id: Option<String>,
    /// Log as JSON lines.
    #[arg(long, env = "LKALERT_LOG_JSON")]
    pub log_json: Option<bool>,
}

impl ConfigArgs {
    /// Defaults, then the TOML file if given, then flags/env; validated.
    pub fn resolve(&self) -> Result<ServerConfig> {
        let mut cfg = match &self.config {
            Some(path) => ServerConfig::from_toml_file(path)?,
            None => ServerConfig::default(),
        };
        macro_rules! apply {
            ($($field:ident),*) => {
                $(if let Some(v) = &self.$field { cfg.$field = v.clone(); })*
            };
        }
        apply!(
            bind,
            workers,
            threads_per_worker,
            max_batch_size,
            max_wait_ms,
            queue_capacity,
            queue_high_water,
            default_deadline_ms,
            max_deadline_ms,
            max_body_bytes,
            max_inflight_body_bytes,
            max_image_bytes,
            max_image_width,
            max_image_height,
            max_image_pixels,
            max_batch_items,
            default_max_new_tokens,
            api_keys,
            auth_exempt_probes,
            grace_period_s,
            unready_before_close_ms,
            retry_after_s,
            max_latency_factor,
            degraded,
            guidance_tier_threads,
            smoothing_window_ms,
            alert_off_margin,
            max_vehicles,
            vehicle_idle_s,
            max_clock_ahead_ms,
            log_json
        );
        if let Some(id) = &self.replica_id {
            cfg.replica_id = Some(id.clone());
        }
        cfg.validate()?;
        Ok(cfg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: ConfigArgs,
    }

    #[test]
    fn flags_override_the_file_which_overrides_defaults() {
        let dir = std::env::temp_dir().join(format!("lkalert-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("serve.toml");
        std::fs::write(&file, "workers = 3\nmax_batch_size = 4\n").unwrap();
        let cli = Cli::parse_from([
            "x",
            "--config",
            file.to_str().unwrap(),
            "--max-batch-size",
            "2",
        ]);
        let cfg = cli.args.resolve().unwrap();
        assert_eq!((cfg.workers, cfg.max_batch_size), (3, 2));
        assert_eq!(cfg.queue_capacity, ServerConfig::default().queue_capacity);

        std::fs::write(&file, "wrokers = 3\n").unwrap();
        let err = format!("{:#}", cli.args.resolve().unwrap_err());
        assert!(err.contains("wrokers"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_guidance_tier_threads_are_auto_or_a_number() {
        let cli = Cli::parse_from(["x", "--guidance-tier-threads", "auto"]);
        let auto = cli.args.resolve().unwrap().guidance_tier_threads;
        assert_eq!((auto.resolve(false), auto.resolve(true)), (1, 0));
        let cli = Cli::parse_from(["x", "--guidance-tier-threads", "2"]);
        let two = cli.args.resolve().unwrap().guidance_tier_threads;
        assert_eq!((two.resolve(false), two.resolve(true)), (2, 2));
        assert!(Cli::try_parse_from(["x", "--guidance-tier-threads", "many"]).is_err());
        let cli = Cli::parse_from(["x", "--guidance-tier-threads", "1000"]);
        let err = cli.args.resolve().unwrap_err().to_string();
        assert!(err.contains("guidance_tier_threads"), "{err}");
        let file: ServerConfig = toml::from_str("guidance_tier_threads = 0").unwrap();
        assert_eq!(file.guidance_tier_threads, TierThreads::Count(0));
        let file: ServerConfig = toml::from_str("guidance_tier_threads = \"auto\"").unwrap();
        assert_eq!(file.guidance_tier_threads, TierThreads::Auto);
    }

    #[test]
    fn invalid_settings_name_the_setting() {
        let cfg = ServerConfig {
            max_batch_size: 0,
            ..ServerConfig::default()
        };
        assert!(cfg
            .validate()
            .unwrap_err()
            .to_string()
            .contains("max_batch_size"));
        let cfg = ServerConfig {
            api_keys: vec!["short".into()],
            ..ServerConfig::default()
        };
        assert!(cfg.validate().unwrap_err().to_string().contains("api_keys"));
        for (factor, ok) in [
            (0.0, true),
            (1.0, true),
            (2.5, true),
            (0.5, false),
            (f64::NAN, false),
            (1e20, false),
        ] {
            let cfg = ServerConfig {
                max_latency_factor: factor,
                ..ServerConfig::default()
            };
            match cfg.validate() {
                Ok(()) => assert!(ok, "{factor} accepted"),
                Err(e) => {
                    assert!(!ok, "{factor} refused: {e}");
                    assert!(e.to_string().contains("max_latency_factor"));
                }
            }
        }
    }
}
