//! Service configuration: command-line flags with `LOCUS_*` environment
//! fallbacks, validated once at start.

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::{Parser, ValueEnum};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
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
    /// point is 4.9 MB).
    #[arg(long, env = "LOCUS_MAX_MESSAGE_BYTES", default_value_t = 64 * 1024 * 1024)]
    pub max_message_bytes: usize,

    /// Most points accepted in one cloud.
    #[arg(long, env = "LOCUS_MAX_POINTS", default_value_t = 2_000_000)]
    pub max_points: usize,

    /// Write a snapshot of the learned state every this many events, so a
    /// restart replays only the tail.
    #[arg(long, env = "LOCUS_SNAPSHOT_EVERY", default_value_t = 10_000)]
    pub snapshot_every: u64,

    /// Serve Prometheus metrics (`GET /metrics`, plain HTTP) on this address,
    /// e.g. 0.0.0.0:9090. Off when unset.
    #[arg(long, env = "LOCUS_METRICS_LISTEN")]
    pub metrics_listen: Option<SocketAddr>,
}

impl Config {
    /// A configuration for tests and embedding: a data dir, loopback port 0,
    /// defaults otherwise.
    #[must_use]
    pub fn for_data_dir(data_dir: impl Into<PathBuf>) -> Self {
        Self {
            listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            data_dir: data_dir.into(),
            log_format: LogFormat::Text,
            max_message_bytes: 64 * 1024 * 1024,
            max_points: 2_000_000,
            snapshot_every: 10_000,
            metrics_listen: None,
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
        if self.snapshot_every == 0 {
            return Err("--snapshot-every must be at least 1".into());
        }
        Ok(())
    }
}
