//! Prometheus metrics: the registry, the per-RPC tower layer ([`layer`]), the
//! locate timings the Perception service records, the store and admission
//! gauges refreshed at every scrape, and the plain-HTTP `GET /metrics`
//! endpoint ([`http`]).
//!
//! The domain modules know nothing of this module: the gRPC layer records
//! what it sees, and the store gauges are read from the [`Engine`] when
//! Prometheus scrapes. Metric names and labels are listed in the README
//! ("Metrics").

pub mod http;
pub mod layer;

use std::collections::HashSet;
use std::sync::{Arc, OnceLock};

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

use crate::constraints::{ConstraintKind, Provenance, Role};
use crate::engine::Engine;
use crate::segment_and_locate::LocatePath;
use crate::service::admission::Admission;

pub use layer::RpcMetricsLayer;

/// `method` label of an RPC outside the served services (a bad path).
const OTHER_METHOD: &str = "other";

/// Every label set is a short list of (name, value) pairs.
type Labels = Vec<(&'static str, String)>;
type HistogramFamily = Family<Labels, Histogram, fn() -> Histogram>;

fn rpc_seconds() -> Histogram {
    // 0.25 ms … 8 s, doubling.
    Histogram::new(exponential_buckets(0.000_25, 2.0, 16))
}

fn locate_seconds() -> Histogram {
    // 1 ms … 16 s, doubling.
    Histogram::new(exponential_buckets(0.001, 2.0, 15))
}

fn crop_ratio() -> Histogram {
    Histogram::new([0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 0.9, 1.0])
}

/// Every metric of one server, with its registry.
pub struct Metrics {
    registry: Registry,
    /// gRPC methods served, as `/package.Service/Method`: the only values of
    /// the `method` label, so a client cannot grow the label set.
    methods: HashSet<String>,
    rpc_requests: Family<Labels, Counter>,
    rpc_seconds: HistogramFamily,
    locate_segment_seconds: HistogramFamily,
    locate_estimate_seconds: HistogramFamily,
    locate_refine_seconds: HistogramFamily,
    locate_total_seconds: HistogramFamily,
    locate_crop_ratio: HistogramFamily,
    events_stored: Gauge,
    store_bytes: Gauge,
    constraints: Family<Labels, Gauge>,
    constraints_by_role: Family<Labels, Gauge>,
    admission_gauges: AdmissionGauges,
    /// The Perception service's admission, read at every scrape; set once
    /// the service is open ([`Metrics::watch_admission`]).
    admission: OnceLock<Arc<Admission>>,
}

/// The admission gauges of the heavy calls (Locate, Segment, SuggestPlace
/// with a frame): what runs and waits now, and the limits they run under.
#[derive(Default)]
struct AdmissionGauges {
    running: Gauge,
    waiting: Gauge,
    queued_bytes: Gauge,
    slots: Gauge,
    queue_limit: Gauge,
    queue_bytes_limit: Gauge,
}

impl AdmissionGauges {
    fn register(registry: &mut Registry) -> Self {
        let g = Self::default();
        let table: [(&str, &str, &Gauge); 6] = [
            (
                "locus_admission_running_calls",
                "Locate, Segment and SuggestPlace calls holding a slot now",
                &g.running,
            ),
            (
                "locus_admission_waiting_calls",
                "Locate, Segment and SuggestPlace calls waiting in the queue for a slot now",
                &g.waiting,
            ),
            (
                "locus_admission_queued_bytes",
                "Bytes of clouds and depth images held by the waiting calls now",
                &g.queued_bytes,
            ),
            (
                "locus_admission_slots",
                "Slots for the heavy calls (--max-concurrent-locates)",
                &g.slots,
            ),
            (
                "locus_admission_queue_limit_calls",
                "Calls that may wait for a slot (--locate-queue)",
                &g.queue_limit,
            ),
            (
                "locus_admission_queue_limit_bytes",
                "Bytes of clouds and depth images the waiting calls may hold (--locate-queue-bytes)",
                &g.queue_bytes_limit,
            ),
        ];
        for (name, help, gauge) in table {
            registry.register(name, help, gauge.clone());
        }
        g
    }

    fn set(&self, admission: &Admission) {
        let n = |v: usize| i64::try_from(v).unwrap_or(i64::MAX);
        self.running.set(n(admission.running()));
        self.waiting.set(n(admission.waiting()));
        self.queued_bytes.set(n(admission.queued_bytes()));
        self.slots.set(n(admission.slots()));
        self.queue_limit.set(n(admission.queue_limit()));
        self.queue_bytes_limit.set(n(admission.queue_bytes_limit()));
    }
}

impl std::fmt::Debug for Metrics {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Metrics")
            .field("methods", &self.methods.len())
            .finish_non_exhaustive()
    }
}

/// `/package.Service/Method` of every method in encoded file descriptor sets.
fn methods_of(descriptor_sets: &[&[u8]]) -> HashSet<String> {
    use prost::Message as _;
    let mut methods = HashSet::new();
    for bytes in descriptor_sets {
        let Ok(set) = prost_types::FileDescriptorSet::decode(*bytes) else {
            continue;
        };
        for file in set.file {
            let package = file.package.unwrap_or_default();
            for service in file.service {
                let service_name = service.name.unwrap_or_default();
                for method in service.method {
                    methods.insert(format!(
                        "/{package}.{service_name}/{}",
                        method.name.unwrap_or_default()
                    ));
                }
            }
        }
    }
    methods
}

impl Metrics {
    /// The metrics of a server serving the methods described in
    /// `descriptor_sets` (encoded `FileDescriptorSet`s).
    ///
    /// Longer than 80 lines on purpose: a flat table of registrations, one
    /// metric, its name and its help a step, read top to bottom like the
    /// `/metrics` page.
    #[must_use]
    pub fn new(descriptor_sets: &[&[u8]]) -> Self {
        let mut registry = Registry::default();
        let rpc_requests = Family::<Labels, Counter>::default();
        registry.register(
            "locus_rpc_requests",
            "gRPC requests finished, by method and gRPC status code",
            rpc_requests.clone(),
        );
        let rpc_seconds_family = HistogramFamily::new_with_constructor(rpc_seconds);
        registry.register(
            "locus_rpc_duration_seconds",
            "gRPC latency from request to response headers, by method",
            rpc_seconds_family.clone(),
        );
        let locate = |registry: &mut Registry, name: &str, help: &str, make: fn() -> Histogram| {
            let family = HistogramFamily::new_with_constructor(make);
            registry.register(name, help, family.clone());
            family
        };
        let locate_segment_seconds = locate(
            &mut registry,
            "locus_locate_segment_seconds",
            "Locate: time cropping the cloud to the constraints, by path",
            locate_seconds,
        );
        let locate_estimate_seconds = locate(
            &mut registry,
            "locus_locate_estimate_seconds",
            "Locate: scene preparation, voting and clustering, by path",
            locate_seconds,
        );
        let locate_refine_seconds = locate(
            &mut registry,
            "locus_locate_refine_seconds",
            "Locate: ICP, yaw search and verification, by path",
            locate_seconds,
        );
        let locate_total_seconds = locate(
            &mut registry,
            "locus_locate_total_seconds",
            "Locate: whole segment-and-locate, by path",
            locate_seconds,
        );
        let locate_crop_ratio = locate(
            &mut registry,
            "locus_locate_crop_ratio",
            "Locate: points searched / points in the cloud, by path",
            crop_ratio,
        );
        let events_stored = Gauge::default();
        registry.register(
            "locus_events_stored",
            "Pose events in the store",
            events_stored.clone(),
        );
        let store_bytes = Gauge::default();
        registry.register(
            "locus_store_size_bytes",
            "Size of the sled store on disk",
            store_bytes.clone(),
        );
        let constraints = Family::<Labels, Gauge>::default();
        registry.register(
            "locus_constraints",
            "Active (not retired) constraints, by kind and origin",
            constraints.clone(),
        );
        let constraints_by_role = Family::<Labels, Gauge>::default();
        registry.register(
            "locus_constraints_by_role",
            "Active (not retired) constraints, by role (source, target, observed, unspecified)",
            constraints_by_role.clone(),
        );
        let admission_gauges = AdmissionGauges::register(&mut registry);
        Self {
            registry,
            methods: methods_of(descriptor_sets),
            rpc_requests,
            rpc_seconds: rpc_seconds_family,
            locate_segment_seconds,
            locate_estimate_seconds,
            locate_refine_seconds,
            locate_total_seconds,
            locate_crop_ratio,
            events_stored,
            store_bytes,
            constraints,
            constraints_by_role,
            admission_gauges,
            admission: OnceLock::new(),
        }
    }

    /// Reads the admission gauges from `admission` at every scrape from now
    /// on (the first call wins: a server has one Perception service).
    pub fn watch_admission(&self, admission: Arc<Admission>) {
        let _ = self.admission.set(admission);
    }

    /// Sets the admission gauges from the watched admission, if any.
    fn refresh_admission(&self) {
        if let Some(admission) = self.admission.get() {
            self.admission_gauges.set(admission);
        }
    }

    /// The `method` label of a request path: the path itself when it names a
    /// served method, [`OTHER_METHOD`] otherwise.
    #[must_use]
    pub fn method_label(&self, path: &str) -> String {
        if self.methods.contains(path) {
            path.to_owned()
        } else {
            OTHER_METHOD.to_owned()
        }
    }

    fn rpc_finished(&self, method: &str, code: &'static str) {
        self.rpc_requests
            .get_or_create(&vec![
                ("method", method.to_owned()),
                ("code", code.to_owned()),
            ])
            .inc();
    }

    fn rpc_headers(&self, method: &str, seconds: f64) {
        self.rpc_seconds
            .get_or_create(&vec![("method", method.to_owned())])
            .observe(seconds);
    }

    /// Records one Locate's timings (milliseconds, as the engine reports
    /// them) and its crop ratio.
    pub fn locate(&self, path: LocatePath, timings: LocateTimings) {
        let labels = vec![("path", path_label(path).to_owned())];
        let LocateTimings {
            segment_ms,
            estimate_ms,
            refine_ms,
            total_ms,
            points_in,
            points_searched,
        } = timings;
        self.locate_segment_seconds
            .get_or_create(&labels)
            .observe(segment_ms * 1e-3);
        self.locate_estimate_seconds
            .get_or_create(&labels)
            .observe(estimate_ms * 1e-3);
        self.locate_refine_seconds
            .get_or_create(&labels)
            .observe(refine_ms * 1e-3);
        self.locate_total_seconds
            .get_or_create(&labels)
            .observe(total_ms * 1e-3);
        if points_in > 0 {
            self.locate_crop_ratio
                .get_or_create(&labels)
                .observe(points_searched as f64 / points_in as f64);
        }
    }

    /// Reads the store gauges from the engine and the admission gauges
    /// from the admission (at scrape time).
    pub fn refresh(&self, engine: &Engine) {
        self.refresh_admission();
        self.events_stored
            .set(i64::try_from(engine.event_count()).unwrap_or(i64::MAX));
        self.store_bytes
            .set(i64::try_from(engine.store_size()).unwrap_or(i64::MAX));
        const KINDS: [ConstraintKind; 4] = [
            ConstraintKind::Point,
            ConstraintKind::Belt,
            ConstraintKind::Table,
            ConstraintKind::Fixture,
        ];
        const ROLES: [Role; 4] = [
            Role::Source,
            Role::Target,
            Role::Observed,
            Role::Unspecified,
        ];
        let mut counts = [[0i64; 2]; 4];
        let mut by_role = [0i64; 4];
        if let Ok(learner) = engine.learner() {
            for c in learner.constraints().filter(|c| !c.retired) {
                let k = KINDS.iter().position(|k| *k == c.kind()).unwrap_or(0);
                let o = usize::from(c.origin == Provenance::Declared);
                counts[k][o] += 1;
                by_role[ROLES.iter().position(|r| *r == c.role).unwrap_or(3)] += 1;
            }
        }
        for (role, n) in ROLES.iter().zip(by_role) {
            self.constraints_by_role
                .get_or_create(&vec![("role", role.as_str().to_owned())])
                .set(n);
        }
        for (kind, row) in KINDS.iter().zip(counts) {
            for (origin, n) in ["learned", "declared"].into_iter().zip(row) {
                self.constraints
                    .get_or_create(&vec![
                        ("kind", kind.as_str().to_owned()),
                        ("origin", origin.to_owned()),
                    ])
                    .set(n);
            }
        }
    }

    /// The exposition text (OpenMetrics 1.0, which Prometheus scrapes).
    pub fn encode(&self) -> Result<String, std::fmt::Error> {
        let mut text = String::new();
        encode(&mut text, &self.registry)?;
        Ok(text)
    }
}

/// What one Locate took, as the engine reports it.
#[derive(Clone, Copy, Debug)]
pub struct LocateTimings {
    pub segment_ms: f64,
    pub estimate_ms: f64,
    pub refine_ms: f64,
    pub total_ms: f64,
    pub points_in: usize,
    pub points_searched: usize,
}

fn path_label(path: LocatePath) -> &'static str {
    match path {
        LocatePath::Constraint => "constraint",
        LocatePath::Fallback => "fallback",
        LocatePath::FullScene => "full_scene",
    }
}

/// The canonical name of a gRPC status code number, e.g. `INVALID_ARGUMENT`.
#[must_use]
pub fn code_name(code: i32) -> &'static str {
    match code {
        0 => "OK",
        1 => "CANCELLED",
        3 => "INVALID_ARGUMENT",
        4 => "DEADLINE_EXCEEDED",
        5 => "NOT_FOUND",
        6 => "ALREADY_EXISTS",
        7 => "PERMISSION_DENIED",
        8 => "RESOURCE_EXHAUSTED",
        9 => "FAILED_PRECONDITION",
        10 => "ABORTED",
        11 => "OUT_OF_RANGE",
        12 => "UNIMPLEMENTED",
        13 => "INTERNAL",
        14 => "UNAVAILABLE",
        15 => "DATA_LOSS",
        16 => "UNAUTHENTICATED",
        _ => "UNKNOWN",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_come_from_the_descriptor_sets_and_others_are_folded() {
        let m = Metrics::new(&[locus_proto::FILE_DESCRIPTOR_SET]);
        assert_eq!(
            m.method_label("/locus.v1.Context/RecordEvent"),
            "/locus.v1.Context/RecordEvent"
        );
        assert_eq!(
            m.method_label("/locus.v1.Perception/Locate"),
            "/locus.v1.Perception/Locate"
        );
        assert_eq!(m.method_label("/locus.v1.Context/Nope"), "other");
        assert_eq!(m.method_label("/"), "other");
    }

    #[test]
    fn locate_timings_are_seconds_by_path_and_the_ratio_is_a_fraction() {
        let m = Metrics::new(&[]);
        m.locate(
            LocatePath::Constraint,
            LocateTimings {
                segment_ms: 2.0,
                estimate_ms: 30.0,
                refine_ms: 10.0,
                total_ms: 42.0,
                points_in: 1000,
                points_searched: 250,
            },
        );
        let text = m.encode().unwrap();
        assert!(
            text.contains(r#"locus_locate_total_seconds_sum{path="constraint"} 0.042"#),
            "{text}"
        );
        assert!(
            text.contains(r#"locus_locate_crop_ratio_sum{path="constraint"} 0.25"#),
            "{text}"
        );
        assert!(
            text.contains(r#"locus_locate_crop_ratio_bucket{le="0.3",path="constraint"} 1"#)
                || text.contains(r#"locus_locate_crop_ratio_bucket{path="constraint",le="0.3"} 1"#),
            "{text}"
        );
    }

    /// The value of one sample line, `None` when the series is absent.
    fn sample(text: &str, series: &str) -> Option<i64> {
        text.lines()
            .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
    }

    /// One slot held, one call waiting with its 600 bytes: the gauges read
    /// so at the next scrape, and read 0 again once both are gone; the
    /// limits read as configured.
    #[tokio::test]
    async fn the_admission_gauges_read_what_runs_and_waits_at_each_scrape() {
        use std::pin::pin;

        let m = Metrics::new(&[]);
        let text = m.encode().unwrap();
        assert_eq!(sample(&text, "locus_admission_running_calls"), Some(0));

        let admission = Arc::new(Admission::new(1, 4, 1000));
        m.watch_admission(admission.clone());
        let running = admission.enter("Locate", 5000).await.expect("a free slot");
        let mut waiting = pin!(admission.enter("Locate", 600));
        assert!(futures::poll!(waiting.as_mut()).is_pending(), "it waits");
        m.refresh_admission();
        let text = m.encode().unwrap();
        for (series, value) in [
            ("locus_admission_running_calls", 1),
            ("locus_admission_waiting_calls", 1),
            ("locus_admission_queued_bytes", 600),
            ("locus_admission_slots", 1),
            ("locus_admission_queue_limit_calls", 4),
            ("locus_admission_queue_limit_bytes", 1000),
        ] {
            assert_eq!(sample(&text, series), Some(value), "{series}\n{text}");
        }

        // The waiter gets the slot: one runs, none waits.
        drop(running);
        let futures::task::Poll::Ready(Ok(second)) = futures::poll!(waiting.as_mut()) else {
            panic!("the waiter gets the freed slot");
        };
        m.refresh_admission();
        let text = m.encode().unwrap();
        assert_eq!(sample(&text, "locus_admission_running_calls"), Some(1));
        assert_eq!(sample(&text, "locus_admission_waiting_calls"), Some(0));
        assert_eq!(sample(&text, "locus_admission_queued_bytes"), Some(0));
        drop(second);
        m.refresh_admission();
        let text = m.encode().unwrap();
        assert_eq!(sample(&text, "locus_admission_running_calls"), Some(0));
    }

    #[test]
    fn code_names_are_canonical() {
        assert_eq!(code_name(0), "OK");
        assert_eq!(code_name(3), "INVALID_ARGUMENT");
        assert_eq!(code_name(2), "UNKNOWN");
        assert_eq!(code_name(99), "UNKNOWN");
    }
}
