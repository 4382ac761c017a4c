//! Service configuration: command-line flags with `LOCUS_*` environment
//! fallbacks, validated once at start.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Parser, ValueEnum};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

/// `--drain-timeout`'s default.
pub const DEFAULT_DRAIN_TIMEOUT: Duration = Duration::from_secs(10);

/// The longest `--drain-timeout`: an orchestrator kills long before.
const MAX_DRAIN_TIMEOUT: Duration = Duration::from_secs(3600);

/// `10`, `2.5`, `10s` (seconds) or `500ms`, from 0 to an hour.
fn parse_duration(text: &str) -> Result<Duration, String> {
    let text = text.trim();
    let (number, scale) = if let Some(ms) = text.strip_suffix("ms") {
        (ms, 1e-3)
    } else if let Some(s) = text.strip_suffix('s') {
        (s, 1.0)
    } else {
        (text, 1.0)
    };
    let value: f64 = number
        .trim()
        .parse()
        .map_err(|_| format!("{text:?} is not a duration like 10, 2.5s or 500ms"))?;
    let seconds = value * scale;
    if !seconds.is_finite() || seconds < 0.0 || seconds > MAX_DRAIN_TIMEOUT.as_secs_f64() {
        return Err(format!(
            "{text:?} is not between 0 and {} s",
            MAX_DRAIN_TIMEOUT.as_secs()
        ));
    }
    Ok(Duration::from_secs_f64(seconds))
}

/// The Locus context service: learns where parts occur in a robot cell and
/// locates them in point clouds cropped to those places.
#[derive(Clone, Debug, Parser)]
#[command(name = "locus-server", version, about, long_about = None)]
pub struct Config {
    /// Address to serve gRPC on. Use 0.0.0.0:50051 inside a container.
    #[arg(long, env = "LOCUS_LISTEN", default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,

    /// Directory of the sled store (created when missing).
    #[arg(long, env = "LOCUS_DATA_DIR", default_value = "./locus-data")]
    pub data_dir: PathBuf,

    /// Log format on stderr.
    #[arg(long, env = "LOCUS_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,

    /// Largest gRPC message accepted, bytes (a 640x480 cloud at 16 bytes a
    /// point is 4.9 MB; a 5 MP one, 2448x2048 with colour, is 80 MB).
    #[arg(long, env = "LOCUS_MAX_MESSAGE_BYTES", default_value_t = DEFAULT_MAX_MESSAGE_BYTES)]
    pub max_message_bytes: usize,

    /// Most points accepted in one cloud (a 5 MP camera gives 5.0 M).
    #[arg(long, env = "LOCUS_MAX_POINTS", default_value_t = DEFAULT_MAX_POINTS)]
    pub max_points: usize,

    /// Locate and Segment calls run at once (CPU-heavy); 0 means one per core.
    #[arg(long, env = "LOCUS_MAX_CONCURRENT_LOCATES", default_value_t = 0)]
    pub max_concurrent_locates: usize,

    /// Locate and Segment calls queued behind those; more are refused at once
    /// with RESOURCE_EXHAUSTED.
    #[arg(long, env = "LOCUS_LOCATE_QUEUE", default_value_t = 16)]
    pub locate_queue: usize,

    /// Most bytes of clouds and depth images held by the queued Locate,
    /// Segment and SuggestPlace calls together (each waits holding its whole request); a call
    /// that would pass it is refused at once with RESOURCE_EXHAUSTED. A call
    /// that finds a free slot runs whatever its size. At least 1: use
    /// --locate-queue 0 for no queue. The default, 256 MiB, is twice
    /// --max-message-bytes' default.
    #[arg(long, env = "LOCUS_LOCATE_QUEUE_BYTES", default_value_t = DEFAULT_LOCATE_QUEUE_BYTES)]
    pub locate_queue_bytes: usize,

    /// Most CAD models in the store.
    #[arg(long, env = "LOCUS_MAX_MODELS", default_value_t = 64)]
    pub max_models: usize,

    /// Most object types in the store (with events, settings or a model).
    #[arg(long, env = "LOCUS_MAX_OBJECT_TYPES", default_value_t = 1024)]
    pub max_object_types: usize,

    /// Most triangles in a registered mesh (at most 1 000 000).
    #[arg(long, env = "LOCUS_MAX_MESH_TRIANGLES", default_value_t = crate::mesh::MAX_TRIANGLES)]
    pub max_mesh_triangles: usize,

    /// Most blacklist entries kept per object type (failure reports); past
    /// it the oldest entry goes first.
    #[arg(long, env = "LOCUS_MAX_BLACKLIST_ENTRIES", default_value_t = crate::blacklist::DEFAULT_MAX_PER_TYPE)]
    pub max_blacklist_entries: usize,

    /// Write a snapshot of the learned state every this many events, so a
    /// restart replays only the tail.
    #[arg(long, env = "LOCUS_SNAPSHOT_EVERY", default_value_t = 10_000)]
    pub snapshot_every: u64,

    /// sled's page cache, in MiB: the largest part of the server's memory
    /// as the store grows. Reads beyond it go to the page cache / disk.
    #[arg(long, env = "LOCUS_SLED_CACHE_MB", default_value_t = crate::store::DEFAULT_CACHE_MB)]
    pub sled_cache_mb: u64,

    /// How often the heap's free memory is given back to the kernel
    /// (glibc's `malloc_trim`, from a thread of its own), so the clouds of
    /// finished Locate calls do not stay in RSS: seconds (`10`, `2.5s`) or
    /// milliseconds (`500ms`); 0 never. Nothing off glibc.
    #[arg(long, env = "LOCUS_MALLOC_TRIM_EVERY", default_value = "10s", value_parser = parse_duration)]
    pub malloc_trim_every: Duration,

    /// Serve Prometheus metrics (`GET /metrics`, plain HTTP) on this address,
    /// e.g. 0.0.0.0:9090. Off when unset.
    #[arg(long, env = "LOCUS_METRICS_LISTEN")]
    pub metrics_listen: Option<SocketAddr>,

    /// Serve the live web view (`GET /`, with its JSON at `/api/state` and
    /// `/api/picture`; plain HTTP) on this address, e.g. 127.0.0.1:8080.
    /// Its own port, not the metrics one: the page shows the store, so with
    /// --auth-reads it needs a token, while metrics stay open. Off when unset.
    #[arg(long, env = "LOCUS_HTTP_LISTEN")]
    pub http_listen: Option<SocketAddr>,

    /// After SIGTERM/SIGINT, how long in-flight calls may take to finish
    /// before the server closes every connection left and exits: seconds
    /// (`10`, `2.5`, `10s`) or milliseconds (`500ms`). Long-lived streams
    /// (health Watch, WatchConstraints, reflection) end at once; a second
    /// signal exits at once. Either way the store is flushed.
    #[arg(long, env = "LOCUS_DRAIN_TIMEOUT", default_value = "10s", value_parser = parse_duration)]
    pub drain_timeout: Duration,

    /// TLS, bearer tokens and reflection (see [`AccessConfig`]).
    #[command(flatten)]
    pub access: AccessConfig,
}

impl Config {
    /// Locate/Segment slots: the flag, or one per core.
    #[must_use]
    pub fn locate_slots(&self) -> usize {
        match self.max_concurrent_locates {
            0 => std::thread::available_parallelism().map_or(1, std::num::NonZero::get),
            n => n,
        }
    }

    /// The store bounds the engine enforces.
    #[must_use]
    pub fn store_limits(&self) -> crate::engine::StoreLimits {
        crate::engine::StoreLimits {
            max_models: self.max_models,
            max_object_types: self.max_object_types,
            max_mesh_triangles: self.max_mesh_triangles,
            max_blacklist_entries: self.max_blacklist_entries,
        }
    }

    /// A configuration for tests and embedding: a data dir, loopback port 0,
    /// defaults otherwise.
    #[must_use]
    pub fn for_data_dir(data_dir: impl Into<PathBuf>) -> Self {
        Self {
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            data_dir: data_dir.into(),
            log_format: LogFormat::Text,
            max_message_bytes: DEFAULT_MAX_MESSAGE_BYTES,
            max_points: DEFAULT_MAX_POINTS,
            max_concurrent_locates: 0,
            locate_queue: 16,
            locate_queue_bytes: DEFAULT_LOCATE_QUEUE_BYTES,
            max_models: 64,
            max_object_types: 1024,
            max_mesh_triangles: crate::mesh::MAX_TRIANGLES,
            max_blacklist_entries: crate::blacklist::DEFAULT_MAX_PER_TYPE,
            snapshot_every: 10_000,
            sled_cache_mb: crate::store::DEFAULT_CACHE_MB,
            malloc_trim_every: crate::malloc::DEFAULT_TRIM_EVERY,
            metrics_listen: None,
            http_listen: None,
            drain_timeout: DEFAULT_DRAIN_TIMEOUT,
            access: AccessConfig::default(),
        }
    }

    /// Checks values that clap's types cannot.
    pub fn validate(&self) -> Result<(), String> {
        if self.max_message_bytes < 1024 {
            return Err(format!(
                "--max-message-bytes is {}, below 1024",
                self.max_message_bytes
            ));
        }
        if self.max_points == 0 {
            return Err("--max-points must be at least 1".into());
        }
        if self.locate_queue_bytes == 0 {
            return Err(
                "--locate-queue-bytes must be at least 1 (for no queue, use --locate-queue 0)"
                    .into(),
            );
        }
        if self.snapshot_every == 0 {
            return Err("--snapshot-every must be at least 1".into());
        }
        if !(1..=crate::store::MAX_CACHE_MB).contains(&self.sled_cache_mb) {
            return Err(format!(
                "--sled-cache-mb is {}, not in 1..={}",
                self.sled_cache_mb,
                crate::store::MAX_CACHE_MB
            ));
        }
        if self.max_models == 0 || self.max_object_types == 0 || self.max_blacklist_entries == 0 {
            return Err(
                "--max-models, --max-object-types and --max-blacklist-entries must be at least 1"
                    .into(),
            );
        }
        if !(1..=crate::mesh::MAX_TRIANGLES).contains(&self.max_mesh_triangles) {
            return Err(format!(
                "--max-mesh-triangles is {}, not in 1..={}",
                self.max_mesh_triangles,
                crate::mesh::MAX_TRIANGLES
            ));
        }
        self.access.validate()?;
        Ok(())
    }
}

// --- access: TLS, bearer tokens, reflection (issue 7) ---------------------

/// Who may talk to the server, and over what. Files are read at start by
/// [`crate::service::access`]; this only holds and cross-checks the flags.
#[derive(Clone, Default, clap::Args)]
pub struct AccessConfig {
    /// Serve gRPC over TLS with this certificate chain (PEM). Needs
    /// --tls-key.
    #[arg(long, env = "LOCUS_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,

    /// The private key of --tls-cert (PEM).
    #[arg(long, env = "LOCUS_TLS_KEY")]
    pub tls_key: Option<PathBuf>,

    /// Mutual TLS: require a client certificate signed by this CA (PEM).
    /// Needs --tls-cert.
    #[arg(long, env = "LOCUS_TLS_CLIENT_CA")]
    pub tls_client_ca: Option<PathBuf>,

    /// Bearer tokens, one a line (`#` comments and blank lines ignored).
    /// When any token is configured, writes need one.
    #[arg(long, env = "LOCUS_AUTH_TOKENS_FILE")]
    pub auth_tokens_file: Option<PathBuf>,

    /// Bearer tokens, comma-separated. Prefer the environment or
    /// --auth-tokens-file: a command line is visible to `ps`.
    #[arg(
        long,
        env = "LOCUS_AUTH_TOKENS",
        value_delimiter = ',',
        hide_env_values = true
    )]
    pub auth_tokens: Vec<String>,

    /// Require a token for reads (and reflection) too; health stays open.
    #[arg(long, env = "LOCUS_AUTH_READS")]
    pub auth_reads: bool,

    /// Do not serve gRPC reflection.
    #[arg(long, env = "LOCUS_NO_REFLECTION")]
    pub no_reflection: bool,
}

/// Shows how many tokens there are, never the tokens.
impl std::fmt::Debug for AccessConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AccessConfig")
            .field("tls_cert", &self.tls_cert)
            .field("tls_key", &self.tls_key)
            .field("tls_client_ca", &self.tls_client_ca)
            .field("auth_tokens_file", &self.auth_tokens_file)
            .field(
                "auth_tokens",
                &format_args!("[{} redacted]", self.auth_tokens.len()),
            )
            .field("auth_reads", &self.auth_reads)
            .field("no_reflection", &self.no_reflection)
            .finish()
    }
}

impl AccessConfig {
    /// Checks the flags that only make sense together.
    pub fn validate(&self) -> Result<(), String> {
        match (&self.tls_cert, &self.tls_key) {
            (Some(_), None) => return Err("--tls-cert needs --tls-key".into()),
            (None, Some(_)) => return Err("--tls-key needs --tls-cert".into()),
            _ => {}
        }
        if self.tls_client_ca.is_some() && self.tls_cert.is_none() {
            return Err("--tls-client-ca needs --tls-cert and --tls-key".into());
        }
        Ok(())
    }
}

/// The default `--max-message-bytes`: 128 MiB, a 5 MP cloud of 16-byte
/// points (x y z + rgb, 80 MB) with room to spare.
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 128 * 1024 * 1024;

/// The default `--max-points`: 6 M, above a 5 MP camera's 2448 x 2048.
pub const DEFAULT_MAX_POINTS: usize = 6_000_000;

/// The default `--locate-queue-bytes`: 256 MiB. The queued requests are the
/// server's memory under load (a soak: each waiting Locate holds its cloud),
/// and 16 queued clouds of the largest size `--max-points` allows (6 M
/// points × 16 B, 96 MB) would be about 1.5 GB. 256 MiB still queues all 16
/// of a 640×480 camera's clouds (4.9 MB each, 79 MB) and three 5 MP colour
/// clouds (80 MB each), and it is twice the default `--max-message-bytes`,
/// so by default any request the server accepts can wait behind one other
/// that large.
pub const DEFAULT_LOCATE_QUEUE_BYTES: usize = 256 * 1024 * 1024;

#[cfg(test)]
mod tests {
    use super::*;

    /// The server's flags parsed from `args` after the program name.
    fn parse(args: &[&str]) -> Config {
        Config::try_parse_from(std::iter::once("locus-server").chain(args.iter().copied()))
            .expect("valid flags")
    }

    /// Both ways of getting the defaults, the flags and
    /// [`Config::for_data_dir`], give `field` the value `want`.
    fn assert_default<T: PartialEq + std::fmt::Debug>(field: impl Fn(&Config) -> T, want: T) {
        assert_eq!(field(&parse(&[])), want, "flags' default");
        assert_eq!(field(&Config::for_data_dir("d")), want, "for_data_dir");
    }

    /// `config` is valid, and `change` makes it invalid with an error that
    /// says `says`.
    fn assert_refused(mut config: Config, change: impl FnOnce(&mut Config), says: &str) {
        assert!(config.validate().is_ok());
        change(&mut config);
        let err = config.validate().unwrap_err();
        assert!(err.contains(says), "{err}");
    }

    #[test]
    fn the_defaults_accept_a_5_mp_camera_with_colour() {
        let config = parse(&[]);
        let (width, height, point_step) = (2448, 2048, 16);
        assert!(config.max_points >= width * height);
        // The cloud's bytes plus the request's other fields.
        assert!(config.max_message_bytes >= width * height * point_step + 4096);
        assert_default(|c| c.max_points, config.max_points);
        assert_default(|c| c.max_message_bytes, config.max_message_bytes);
    }

    #[test]
    fn drain_timeout_reads_seconds_and_milliseconds() {
        assert_eq!(parse_duration("10"), Ok(Duration::from_secs(10)));
        assert_eq!(parse_duration("2.5s"), Ok(Duration::from_millis(2500)));
        assert_eq!(parse_duration("500ms"), Ok(Duration::from_millis(500)));
        assert_eq!(parse_duration("0"), Ok(Duration::ZERO));
        for bad in ["", "ten", "-1", "NaN", "inf", "3601", "5m"] {
            assert!(parse_duration(bad).is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn drain_timeout_defaults_to_ten_seconds() {
        let config = parse(&[]);
        assert_eq!(config.drain_timeout, DEFAULT_DRAIN_TIMEOUT);
        let config = parse(&["--drain-timeout", "250ms"]);
        assert_eq!(config.drain_timeout, Duration::from_millis(250));
    }

    #[test]
    fn the_locate_queue_bytes_hold_the_largest_clouds_and_refuse_0() {
        assert_default(|c| c.locate_queue_bytes, DEFAULT_LOCATE_QUEUE_BYTES);
        let config = parse(&[]);
        // Two of the largest messages accepted can wait, and a 640×480
        // camera's whole default queue.
        assert!(config.locate_queue_bytes >= 2 * config.max_message_bytes);
        assert!(config.locate_queue_bytes >= config.locate_queue * 640 * 480 * 16);
        let config = parse(&["--locate-queue-bytes", "1048576"]);
        assert_eq!(config.locate_queue_bytes, 1 << 20);
        assert_refused(
            config,
            |c| c.locate_queue_bytes = 0,
            "--locate-queue-bytes must be at least 1",
        );
    }

    #[test]
    fn sled_cache_is_a_bounded_flag() {
        assert_default(|c| c.sled_cache_mb, crate::store::DEFAULT_CACHE_MB);
        let config = parse(&["--sled-cache-mb", "16"]);
        assert_eq!(config.sled_cache_mb, 16);
        assert_refused(config, |c| c.sled_cache_mb = 0, "--sled-cache-mb is 0");
    }

    #[test]
    fn the_malloc_trim_interval_defaults_to_ten_seconds_and_0_is_never() {
        assert_default(|c| c.malloc_trim_every, crate::malloc::DEFAULT_TRIM_EVERY);
        let config = parse(&["--malloc-trim-every", "0"]);
        assert!(config.malloc_trim_every.is_zero());
        assert!(Config::try_parse_from(["locus-server", "--malloc-trim-every", "-1"]).is_err());
    }
}
