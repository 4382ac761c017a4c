//! The load test: N simulated cells (tokio tasks, each its own connection)
//! against one loopback server, recording pose events and locating on
//! frames rendered once beforehand — so it measures the server, not the
//! renderer. Bounded by a request count and a duration.
//!
//! Each cell mixes RecordEvent with Locate, reports an outcome for what a
//! Locate found (ReportOutcome, success and failure in turn) and holds a
//! WatchConstraints stream open for the whole run.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::net::IpAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use hdrhistogram::Histogram;
use locus_client::{Event, LocusClient, code_name, pb, pose_from_isometry};
use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use crate::camera::{POINT_STEP, RenderOptions, render};
use crate::cell::{CellLayout, paper_cell_scene, upright};
use crate::sim::register_rotorcap;

/// Why the load test could not run.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The URL is not a loopback address.
    #[error("--server {url}: the load test targets loopback only (127.0.0.0/8 or ::1): {reason}")]
    NotLoopback {
        /// The URL.
        url: String,
        /// Why it was refused.
        reason: String,
    },
    /// A client could not connect.
    #[error("connect: {0}")]
    Connect(locus_client::ClientError),
    /// A cell's task died.
    #[error("cell task failed: {0}")]
    Task(String),
    /// A histogram could not be built.
    #[error("histogram: {0}")]
    Histogram(String),
}

/// Settings of a load test.
#[derive(Clone, Debug)]
pub struct LoadConfig {
    /// Concurrent cells.
    pub cells: usize,
    /// Requests in all, at most.
    pub requests: u64,
    /// Duration, at most (s).
    pub seconds: f64,
    /// RecordEvent calls per Locate in each cell (0: events only).
    pub events_per_locate: u32,
    /// Pre-rendered frame width (pixels).
    pub width: u32,
    /// Pre-rendered frame height (pixels).
    pub height: u32,
    /// The object type to load; `None`: a fresh `rotorcap-load-<ms>`.
    pub object_type: Option<String>,
    /// Keep the type's events at the end (no ForgetObject), e.g. to check
    /// them after a restart.
    pub keep: bool,
}

/// Checks that `url` (`http://host:port`) names only loopback addresses,
/// resolving names (`localhost`).
///
/// # Errors
/// When the URL has no host or port, or any address it resolves to is not
/// loopback.
pub async fn ensure_loopback(url: &str) -> Result<(), LoadError> {
    let refuse = |reason: String| LoadError::NotLoopback {
        url: url.to_owned(),
        reason,
    };
    let rest = url
        .strip_prefix("http://")
        .or_else(|| url.strip_prefix("https://"))
        .ok_or_else(|| refuse("expected http://host:port".into()))?;
    let authority = rest.split('/').next().unwrap_or_default();
    let (host, port) = if let Some(v6) = authority.strip_prefix('[') {
        let (host, tail) = v6
            .split_once(']')
            .ok_or_else(|| refuse("unclosed [".into()))?;
        (host, tail.strip_prefix(':').unwrap_or("80"))
    } else {
        authority.rsplit_once(':').unwrap_or((authority, "80"))
    };
    let port: u16 = port
        .parse()
        .map_err(|e| refuse(format!("port {port:?}: {e}")))?;
    let addrs: Vec<IpAddr> = match host.parse::<IpAddr>() {
        Ok(ip) => vec![ip],
        Err(_) => tokio::net::lookup_host((host, port))
            .await
            .map_err(|e| refuse(format!("cannot resolve {host}: {e}")))?
            .map(|a| a.ip())
            .collect(),
    };
    if addrs.is_empty() {
        return Err(refuse(format!("{host} resolves to nothing")));
    }
    match addrs.iter().find(|ip| !ip.is_loopback()) {
        Some(ip) => Err(refuse(format!("{host} is {ip}"))),
        None => Ok(()),
    }
}

/// Latencies and errors of one RPC.
#[derive(Clone, Debug)]
pub struct RpcStats {
    /// Successful calls' latency (µs).
    pub latency_us: Histogram<u64>,
    /// Failed calls by status code.
    pub errors: BTreeMap<String, u64>,
}

impl RpcStats {
    fn new() -> Result<Self, LoadError> {
        Ok(Self {
            latency_us: Histogram::new_with_bounds(1, 600_000_000, 3)
                .map_err(|e| LoadError::Histogram(e.to_string()))?,
            errors: BTreeMap::new(),
        })
    }

    fn record(&mut self, elapsed: Duration, result: Result<(), &locus_client::ClientError>) {
        match result {
            Ok(()) => {
                let us = u64::try_from(elapsed.as_micros())
                    .unwrap_or(u64::MAX)
                    .max(1);
                let _ = self.latency_us.record(us.min(600_000_000));
            }
            Err(e) => {
                let code = match e {
                    locus_client::ClientError::Status(s) => code_name(s.code()).to_owned(),
                    other => other.to_string(),
                };
                *self.errors.entry(code).or_insert(0) += 1;
            }
        }
    }

    fn merge(&mut self, other: &Self) {
        let _ = self.latency_us.add(&other.latency_us);
        for (k, v) in &other.errors {
            *self.errors.entry(k.clone()).or_insert(0) += v;
        }
    }
}

/// What a load test measured.
#[derive(Clone, Debug)]
pub struct LoadReport {
    /// The settings.
    pub config: LoadConfig,
    /// Wall time of the run.
    pub elapsed: Duration,
    /// Per RPC name.
    pub rpcs: BTreeMap<&'static str, RpcStats>,
    /// Why Locate was left out, when it was.
    pub locate_skipped: Option<String>,
    /// The constraints the server learned from the cells' events (or why
    /// they could not be listed).
    pub learned: Result<Vec<String>, String>,
    /// The object type loaded.
    pub object_type: String,
    /// Ids of the events the server acknowledged (RecordEvent, and
    /// ReportOutcome successes), unordered.
    pub acknowledged: Vec<u64>,
    /// Constraint changes the cells' WatchConstraints streams received.
    pub watch_updates: u64,
}

impl LoadReport {
    /// The table: calls, errors, throughput and latency percentiles per RPC.
    #[must_use]
    pub fn report(&self) -> String {
        let c = &self.config;
        let secs = self.elapsed.as_secs_f64().max(1e-9);
        let mut out = String::new();
        let _ = writeln!(
            out,
            "load: {} cells, {:.1} s, bounds {} requests / {:.0} s, {} events per locate, frames {}x{}",
            c.cells, secs, c.requests, c.seconds, c.events_per_locate, c.width, c.height
        );
        if let Some(why) = &self.locate_skipped {
            let _ = writeln!(out, "Locate left out: {why}");
        }
        let _ = writeln!(
            out,
            "{:<12} {:>8} {:>7} {:>10} {:>9} {:>9} {:>9} {:>9}",
            "rpc", "ok", "errors", "ok/s", "p50 ms", "p95 ms", "p99 ms", "max ms"
        );
        for (name, s) in &self.rpcs {
            let h = &s.latency_us;
            let ms = |q: f64| h.value_at_quantile(q) as f64 / 1e3;
            let errors: u64 = s.errors.values().sum();
            let _ = writeln!(
                out,
                "{:<12} {:>8} {:>7} {:>10.0} {:>9.2} {:>9.2} {:>9.2} {:>9.2}",
                name,
                h.len(),
                errors,
                h.len() as f64 / secs,
                ms(0.5),
                ms(0.95),
                ms(0.99),
                h.max() as f64 / 1e3
            );
            for (code, n) in &s.errors {
                let _ = writeln!(out, "  {code}: {n}");
            }
        }
        let _ = writeln!(
            out,
            "acknowledged events: {}; WatchConstraints updates received: {}",
            self.acknowledged.len(),
            self.watch_updates
        );
        match &self.learned {
            Ok(list) => {
                let _ = writeln!(out, "learned from the events: {}", list.join(", "));
            }
            Err(e) => {
                let _ = writeln!(out, "ListConstraints failed: {e}");
            }
        }
        out
    }
}

/// Runs the load test against `url` (loopback only).
///
/// # Errors
/// When the URL is not loopback, a connection fails, or a task dies.
pub async fn run_load(url: &str, config: &LoadConfig) -> Result<LoadReport, LoadError> {
    ensure_loopback(url).await?;
    let stamp = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis());
    let object_type = config
        .object_type
        .clone()
        .unwrap_or_else(|| format!("rotorcap-load-{stamp}"));
    let mut setup = LocusClient::connect(url)
        .await
        .map_err(LoadError::Connect)?;
    let locate_skipped = if config.events_per_locate == 0 {
        Some("--events-per-locate 0".to_owned())
    } else {
        register_rotorcap(&mut setup, &object_type)
            .await
            .err()
            .map(|e| match e {
                crate::sim::SimError::Rpc { source, .. } => format!("RegisterModel: {source}"),
                other => other.to_string(),
            })
    };
    // A few frames, rendered once and shared.
    let layout = CellLayout::paper();
    let camera = layout.camera_sized(config.width, config.height);
    let frames: Arc<Vec<pb::LocateRequest>> = Arc::new(
        (1..=3)
            .map(|seed| {
                let frame = render(
                    &paper_cell_scene(seed).0,
                    &camera,
                    &RenderOptions {
                        seed,
                        ..RenderOptions::default()
                    },
                );
                pb::LocateRequest {
                    object_type: object_type.clone(),
                    cloud: Some(pb::PointCloud {
                        data: frame.to_pointcloud2_bytes(),
                        point_step: POINT_STEP as u32,
                        width: frame.width,
                        height: frame.height,
                        frame_id: "camera".into(),
                    }),
                    sensor_pose: Some(pose_from_isometry(&frame.world_from_sensor)),
                    mode: pb::LocateMode::Auto.into(),
                    max_instances: 0,
                    purpose: pb::LocatePurpose::Unspecified.into(),
                    depth: None,
                    resting: false,
                }
            })
            .collect(),
    );
    let budget = Arc::new(AtomicU64::new(0));
    let deadline = Instant::now() + Duration::from_secs_f64(config.seconds.max(0.0));
    let start = Instant::now();
    let mut tasks = Vec::new();
    for cell in 0..config.cells {
        let client = LocusClient::connect(url)
            .await
            .map_err(LoadError::Connect)?;
        let frames = Arc::clone(&frames);
        let budget = Arc::clone(&budget);
        let object_type = object_type.clone();
        let limit = config.requests;
        let every = config.events_per_locate;
        let locate = locate_skipped.is_none();
        let watch = tokio::spawn(watch_until(url.to_owned(), object_type.clone(), deadline));
        tasks.push(tokio::spawn(async move {
            simulated_cell(
                client,
                watch,
                cell,
                object_type,
                frames,
                CellBounds {
                    budget,
                    limit,
                    deadline,
                    every,
                    locate,
                },
            )
            .await
        }));
    }
    let mut rpcs: BTreeMap<&'static str, RpcStats> = BTreeMap::new();
    let mut acknowledged = Vec::new();
    let mut watch_updates = 0;
    for task in tasks {
        let cell = task.await.map_err(|e| LoadError::Task(e.to_string()))??;
        acknowledged.extend(cell.acknowledged);
        watch_updates += cell.watch_updates;
        for (name, s) in cell.stats {
            match rpcs.get_mut(name) {
                Some(total) => total.merge(&s),
                None => {
                    rpcs.insert(name, s);
                }
            }
        }
    }
    let elapsed = start.elapsed();
    let learned = setup
        .list_constraints(Some(&object_type), pb::ConstraintKind::Unspecified, false)
        .await
        .map(|cs| {
            cs.iter()
                .map(|c| {
                    format!(
                        "{} ({}, support {})",
                        c.id,
                        crate::experiment::kind_name(c.kind()),
                        c.support
                    )
                })
                .collect()
        })
        .map_err(|e| e.to_string());
    if !config.keep {
        let _ = setup.forget_object(&object_type).await;
    }
    Ok(LoadReport {
        config: config.clone(),
        elapsed,
        rpcs,
        locate_skipped,
        learned,
        object_type,
        acknowledged,
        watch_updates,
    })
}

/// What one cell did.
struct CellResult {
    stats: Vec<(&'static str, RpcStats)>,
    acknowledged: Vec<u64>,
    watch_updates: u64,
}

/// Holds a WatchConstraints stream on `object_type` open until `deadline`;
/// returns the stream's stats (the open call's latency, and any error
/// before the deadline) and how many changes it received.
async fn watch_until(
    url: String,
    object_type: String,
    deadline: Instant,
) -> Result<(RpcStats, u64), LoadError> {
    let mut stats = RpcStats::new()?;
    let mut updates = 0;
    let mut client = match LocusClient::connect(url).await {
        Ok(c) => c,
        Err(e) => {
            stats.record(Duration::ZERO, Err(&e));
            return Ok((stats, updates));
        }
    };
    let t = Instant::now();
    let mut stream = match client.watch_constraints(Some(&object_type), true).await {
        Ok(s) => {
            stats.record(t.elapsed(), Ok(()));
            s
        }
        Err(e) => {
            stats.record(t.elapsed(), Err(&e));
            return Ok((stats, updates));
        }
    };
    let end = tokio::time::Instant::from_std(deadline);
    loop {
        tokio::select! {
            () = tokio::time::sleep_until(end) => break,
            message = stream.message() => match message {
                Ok(Some(_)) => updates += 1,
                Ok(None) => break,
                Err(status) => {
                    let e = locus_client::ClientError::Status(status);
                    stats.record(Duration::ZERO, Err(&e));
                    break;
                }
            },
        }
    }
    Ok((stats, updates))
}

struct CellBounds {
    budget: Arc<AtomicU64>,
    limit: u64,
    deadline: Instant,
    every: u32,
    locate: bool,
}

/// One cell: pick events along the belt and place events into the
/// fixture's slots (2 mm noise), with a locate every `every` events.
async fn simulated_cell(
    mut client: LocusClient,
    watch: tokio::task::JoinHandle<Result<(RpcStats, u64), LoadError>>,
    cell: usize,
    object_type: String,
    frames: Arc<Vec<pb::LocateRequest>>,
    bounds: CellBounds,
) -> Result<CellResult, LoadError> {
    let layout = CellLayout::paper();
    let mut rng = Pcg64::seed_from_u64(cell as u64);
    let mut events = RpcStats::new()?;
    let mut locates = RpcStats::new()?;
    let mut outcomes = RpcStats::new()?;
    let mut acknowledged = Vec::new();
    let mut n: u64 = 0;
    while Instant::now() < bounds.deadline
        && bounds.budget.fetch_add(1, Ordering::Relaxed) < bounds.limit
    {
        n += 1;
        let is_locate =
            bounds.locate && bounds.every > 0 && n.is_multiple_of(u64::from(bounds.every) + 1);
        if is_locate {
            let request = frames[(n as usize) % frames.len()].clone();
            let t = Instant::now();
            let r = client.locate(request).await;
            locates.record(t.elapsed(), r.as_ref().map(|_| ()));
            // What the cell tried at the first detection: success and
            // failure in turn (a failure blacklists the pose for 5 s).
            if let Some(pose) = r.ok().and_then(|d| d.detections.into_iter().next()?.pose) {
                let success = n.is_multiple_of(2 * (u64::from(bounds.every) + 1));
                let request = pb::ReportOutcomeRequest {
                    object_type: object_type.clone(),
                    pose: Some(pose),
                    outcome: if success {
                        pb::Outcome::Success
                    } else {
                        pb::Outcome::Failure
                    }
                    .into(),
                    source: format!("load-cell-{cell}"),
                    blacklist_ttl: Some(prost_types::Duration {
                        seconds: 5,
                        nanos: 0,
                    }),
                    ..Default::default()
                };
                let t = Instant::now();
                let r = client.report_outcome(request).await;
                outcomes.record(t.elapsed(), r.as_ref().map(|_| ()));
                if let Ok(response) = r
                    && success
                {
                    acknowledged.push(response.event_id);
                }
            }
            continue;
        }
        let noise = |rng: &mut Pcg64| {
            Vector3::new(
                rng.random_range(-0.002..0.002),
                rng.random_range(-0.002..0.002),
                rng.random_range(-0.002..0.002),
            )
        };
        let yaw = rng.random_range(0.0..std::f64::consts::TAU);
        let (pose, action) = if n.is_multiple_of(2) {
            let b = layout.belt;
            let x = b.top_centre.x + rng.random_range(-0.45..0.45);
            let p = Point3::new(x, b.top_centre.y, b.top_centre.z) + noise(&mut rng);
            (upright(p, yaw), pb::Action::Pick)
        } else {
            let f = layout.fixture;
            let (row, col) = (rng.random_range(0..f.rows), rng.random_range(0..f.cols));
            (
                upright(f.slot_centre(row, col) + noise(&mut rng), yaw),
                pb::Action::Place,
            )
        };
        let mut event = Event::new(object_type.clone(), pose, action);
        event.source = format!("load-cell-{cell}");
        let t = Instant::now();
        let r = client.record_event(&event).await;
        events.record(t.elapsed(), r.as_ref().map(|_| ()));
        if let Ok(id) = r {
            acknowledged.push(id);
        }
    }
    let (watched, watch_updates) = watch.await.map_err(|e| LoadError::Task(e.to_string()))??;
    let mut stats = vec![("RecordEvent", events), ("WatchConstraints", watched)];
    if bounds.locate {
        stats.push(("Locate", locates));
        stats.push(("ReportOutcome", outcomes));
    }
    Ok(CellResult {
        stats,
        acknowledged,
        watch_updates,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn only_loopback_targets_pass() {
        for ok in [
            "http://127.0.0.1:50051",
            "http://127.3.4.5:1",
            "http://[::1]:50051",
            "http://localhost:50051",
            "http://127.0.0.1:50051/",
        ] {
            assert!(ensure_loopback(ok).await.is_ok(), "{ok}");
        }
        for bad in [
            "http://10.0.0.1:50051",
            "http://[2001:db8::1]:50051",
            "http://0.0.0.0:50051",
            "127.0.0.1:50051",
            "http://127.0.0.1:port",
        ] {
            assert!(ensure_loopback(bad).await.is_err(), "{bad}");
        }
    }
}
