//! A typed Rust client for the Locus service: every RPC of `locus.v1.Context`
//! and `locus.v1.Perception`, health, and conversions between nalgebra and the
//! wire types.

pub mod backup;
pub mod cloud_file;

use std::time::{Duration, SystemTime};

use locus_proto::v1::context_client::ContextClient;
use locus_proto::v1::perception_client::PerceptionClient;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

pub use locus_proto::v1 as pb;

/// Why a client call failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("invalid client options: {0}")]
    Options(String),
    #[error("invalid server address {url}: {reason}")]
    Address { url: String, reason: String },
    #[error("cannot connect to {url}: {source}")]
    Connect {
        url: String,
        source: tonic::transport::Error,
    },
    /// The server answered with an error status.
    #[error("{}: {}", code_name(.0.code()), .0.message())]
    Status(tonic::Status),
    #[error("the server sent an invalid {what}")]
    InvalidResponse { what: &'static str },
}

impl From<tonic::Status> for ClientError {
    fn from(status: tonic::Status) -> Self {
        ClientError::Status(status)
    }
}

/// The canonical gRPC name of a status code, e.g. `INVALID_ARGUMENT`.
#[must_use]
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code;
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

pub type Result<T, E = ClientError> = std::result::Result<T, E>;

/// The largest message the client sends or accepts (a VGA cloud is ~5 MB, a
/// 5 MP one with colour 80 MB): the server's default limit.
pub const MAX_MESSAGE_BYTES: usize = 128 * 1024 * 1024;

pub use locus_proto::pose_from_isometry;

/// The wire pose → an isometry; `None` when a part is missing or the
/// quaternion is zero.
#[must_use]
pub fn isometry_from_pose(pose: &pb::Pose) -> Option<Isometry3<f64>> {
    let p = pose.position.as_ref()?;
    let q = pose.orientation.as_ref()?;
    let q = Quaternion::new(q.w, q.x, q.y, q.z);
    if q.norm().is_nan() || q.norm() <= 0.0 {
        return None;
    }
    Some(Isometry3::from_parts(
        Translation3::new(p.x, p.y, p.z),
        UnitQuaternion::new_normalize(q),
    ))
}

/// A `SystemTime` as a protobuf timestamp.
#[must_use]
pub fn timestamp(t: SystemTime) -> prost_types::Timestamp {
    let d = t.duration_since(SystemTime::UNIX_EPOCH).unwrap_or_default();
    prost_types::Timestamp {
        seconds: i64::try_from(d.as_secs()).unwrap_or(i64::MAX),
        nanos: i32::try_from(d.subsec_nanos()).unwrap_or(0),
    }
}

/// A protobuf timestamp as a `SystemTime` (clamped at the epoch).
#[must_use]
pub fn system_time(t: &prost_types::Timestamp) -> SystemTime {
    let secs = u64::try_from(t.seconds).unwrap_or(0);
    let nanos = u32::try_from(t.nanos).unwrap_or(0);
    SystemTime::UNIX_EPOCH + Duration::new(secs, nanos)
}

/// A pose event to record.
#[derive(Clone, Debug)]
pub struct Event {
    pub object_type: String,
    pub world_from_object: Isometry3<f64>,
    pub action: pb::Action,
    /// `None`: the server stamps the time it receives the event.
    pub time: Option<SystemTime>,
    pub source: String,
}

impl Event {
    #[must_use]
    pub fn new(
        object_type: impl Into<String>,
        world_from_object: Isometry3<f64>,
        action: pb::Action,
    ) -> Self {
        Self {
            object_type: object_type.into(),
            world_from_object,
            action,
            time: None,
            source: String::new(),
        }
    }

    #[must_use]
    pub fn to_proto(&self) -> pb::PoseEvent {
        pb::PoseEvent {
            object_type: self.object_type.clone(),
            pose: Some(pose_from_isometry(&self.world_from_object)),
            action: self.action.into(),
            time: self.time.map(timestamp),
            source: self.source.clone(),
        }
    }
}

/// A connection to one Locus server. Cheap to clone: clones share the HTTP/2
/// connection.
#[derive(Clone, Debug)]
pub struct LocusClient {
    context: ContextClient<Transport>,
    perception: PerceptionClient<Transport>,
    health: HealthClient<Transport>,
}

/// The channel under the generated stubs: adds the bearer token, if any,
/// and reports a passed deadline as `DEADLINE_EXCEEDED`.
pub type Transport = InterceptedService<DeadlineExceeded<Channel>, BearerToken>;

/// tonic's channel enforces a call's `grpc-timeout` itself, and when its
/// timer fires first (it starts before the request is sent, so it usually
/// does) the call fails with `CANCELLED` "Timeout expired". This turns that
/// into `DEADLINE_EXCEEDED`, the code gRPC gives a passed deadline and the
/// one the server answers.
#[derive(Clone, Debug)]
pub struct DeadlineExceeded<S>(pub S);

impl<S, ReqBody, ResBody> tonic::codegen::Service<tonic::codegen::http::Request<ReqBody>>
    for DeadlineExceeded<S>
where
    S: tonic::codegen::Service<
            tonic::codegen::http::Request<ReqBody>,
            Response = tonic::codegen::http::Response<ResBody>,
        >,
    S::Error: std::error::Error + 'static,
    S::Future: Send + 'static,
    ResBody: Default,
{
    type Response = tonic::codegen::http::Response<ResBody>;
    type Error = S::Error;
    type Future = std::pin::Pin<
        Box<dyn std::future::Future<Output = Result<Self::Response, S::Error>> + Send>,
    >;

    fn poll_ready(
        &mut self,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Result<(), Self::Error>> {
        self.0.poll_ready(cx)
    }

    fn call(&mut self, request: tonic::codegen::http::Request<ReqBody>) -> Self::Future {
        let future = self.0.call(request);
        Box::pin(async move {
            match future.await {
                Err(e) if timed_out(&e) => Ok(tonic::Status::deadline_exceeded(
                    "the call's deadline passed before the server answered (client side)",
                )
                .into_http()),
                other => other,
            }
        })
    }
}

/// Whether `e` is tonic's client-side timeout, anywhere in its chain.
fn timed_out(e: &(dyn std::error::Error + 'static)) -> bool {
    let mut source = Some(e);
    while let Some(e) = source {
        if e.is::<tonic::TimeoutExpired>() {
            return true;
        }
        source = e.source();
    }
    false
}

/// Adds `authorization: Bearer <token>` to every call; does nothing without
/// a token.
#[derive(Clone, Debug, Default)]
pub struct BearerToken(Option<MetadataValue<Ascii>>);

impl BearerToken {
    /// `None`: no header. Fails on a token that cannot go in a header.
    pub fn new(token: Option<&str>) -> Result<Self> {
        token
            .map(|t| {
                let mut value: MetadataValue<Ascii> =
                    format!("Bearer {}", t.trim()).parse().map_err(|_| {
                        ClientError::Options("the token holds characters a header cannot".into())
                    })?;
                value.set_sensitive(true);
                Ok(value)
            })
            .transpose()
            .map(Self)
    }
}

impl Interceptor for BearerToken {
    fn call(
        &mut self,
        mut request: tonic::Request<()>,
    ) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            request
                .metadata_mut()
                .insert("authorization", value.clone());
        }
        Ok(request)
    }
}

/// How to reach a server that wants TLS or a token; the default is plain
/// `http://` without a token, like [`LocusClient::connect`].
#[derive(Clone, Default)]
pub struct ClientOptions {
    /// Sent as `authorization: Bearer <token>` on every call.
    pub token: Option<String>,
    /// PEM of the CA that signed the server's certificate (`https://` URLs).
    pub ca_certificate: Option<Vec<u8>>,
    /// PEM certificate chain and key presented to a server that requires
    /// client certificates (mutual TLS).
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
    /// The name to verify the server certificate against, when it differs
    /// from the URL's host.
    pub domain_name: Option<String>,
}

/// Never shows the token or the key.
impl std::fmt::Debug for ClientOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClientOptions")
            .field("token", &self.token.as_ref().map(|_| "redacted"))
            .field("ca_certificate", &self.ca_certificate.is_some())
            .field("identity", &self.identity.is_some())
            .field("domain_name", &self.domain_name)
            .finish()
    }
}

impl ClientOptions {
    /// Options from the CLI's flags: a token and the paths of PEM files.
    pub fn from_files(
        token: Option<String>,
        ca: Option<&std::path::Path>,
        cert: Option<&std::path::Path>,
        key: Option<&std::path::Path>,
    ) -> Result<Self> {
        let read = |what: &str, p: &std::path::Path| {
            std::fs::read(p).map_err(|e| {
                ClientError::Options(format!("cannot read {what} {}: {e}", p.display()))
            })
        };
        let identity = match (cert, key) {
            (Some(c), Some(k)) => Some((read("--cert", c)?, read("--key", k)?)),
            (None, None) => None,
            _ => {
                return Err(ClientError::Options("--cert and --key go together".into()));
            }
        };
        Ok(Self {
            token: token.filter(|t| !t.trim().is_empty()),
            ca_certificate: ca.map(|p| read("--ca", p)).transpose()?,
            identity,
            domain_name: None,
        })
    }

    fn wants_tls(&self) -> bool {
        self.ca_certificate.is_some() || self.identity.is_some() || self.domain_name.is_some()
    }

    /// The rustls settings for an `https://` URL. Without `ca_certificate`
    /// no server is trusted (this build has no system roots).
    fn tls(&self) -> ClientTlsConfig {
        let mut tls = ClientTlsConfig::new();
        if let Some(ca) = &self.ca_certificate {
            tls = tls.ca_certificate(Certificate::from_pem(ca));
        }
        if let Some((cert, key)) = &self.identity {
            tls = tls.identity(Identity::from_pem(cert, key));
        }
        if let Some(name) = &self.domain_name {
            tls = tls.domain_name(name.clone());
        }
        tls
    }
}

impl LocusClient {
    /// Connects to `url`, e.g. `http://127.0.0.1:50051`.
    pub async fn connect(url: impl Into<String>) -> Result<Self> {
        Self::connect_with(url, &ClientOptions::default()).await
    }

    /// Connects to `url` with a token and/or TLS, e.g.
    /// `https://locus.cell3:50051` with the CA that signed its certificate.
    pub async fn connect_with(url: impl Into<String>, options: &ClientOptions) -> Result<Self> {
        let url = url.into();
        let mut endpoint = Endpoint::from_shared(url.clone())
            .map_err(|e| ClientError::Address {
                url: url.clone(),
                reason: e.to_string(),
            })?
            .tcp_nodelay(true)
            .connect_timeout(Duration::from_secs(5));
        if url.starts_with("https://") {
            endpoint =
                endpoint
                    .tls_config(options.tls())
                    .map_err(|source| ClientError::Connect {
                        url: url.clone(),
                        source,
                    })?;
        } else if options.wants_tls() {
            return Err(ClientError::Address {
                url,
                reason: "TLS options (a CA or a client certificate) need an https:// URL".into(),
            });
        }
        let token = BearerToken::new(options.token.as_deref())?;
        let channel = endpoint
            .connect()
            .await
            .map_err(|source| ClientError::Connect { url, source })?;
        Ok(Self::from_intercepted(channel, token))
    }

    /// Uses an existing channel.
    #[must_use]
    pub fn from_channel(channel: Channel) -> Self {
        Self::from_intercepted(channel, BearerToken::default())
    }

    /// Uses an existing channel, sending `token` on every call.
    #[must_use]
    pub fn from_intercepted(channel: Channel, token: BearerToken) -> Self {
        let transport = InterceptedService::new(DeadlineExceeded(channel), token);
        Self {
            context: ContextClient::new(transport.clone())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
            perception: PerceptionClient::new(transport.clone())
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
            health: HealthClient::new(transport),
        }
    }

    /// The generated Context stub, for calls this wrapper does not cover.
    pub fn context(&mut self) -> &mut ContextClient<Transport> {
        &mut self.context
    }

    /// The generated Perception stub.
    pub fn perception(&mut self) -> &mut PerceptionClient<Transport> {
        &mut self.perception
    }

    /// `grpc.health.v1` status of the whole server (`service = ""`).
    pub async fn health(&mut self) -> Result<ServingStatus> {
        let response = self
            .health
            .check(tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            })
            .await?
            .into_inner();
        ServingStatus::try_from(response.status).map_err(|_| ClientError::InvalidResponse {
            what: "health status",
        })
    }

    pub async fn ping(&mut self) -> Result<String> {
        Ok(self
            .context
            .ping(pb::PingRequest {})
            .await?
            .into_inner()
            .version)
    }

    /// Records one event durably; returns its id.
    pub async fn record_event(&mut self, event: &Event) -> Result<u64> {
        let request = pb::RecordEventRequest {
            event: Some(event.to_proto()),
        };
        Ok(self
            .context
            .record_event(request)
            .await?
            .into_inner()
            .event_id)
    }

    /// Streams events for bulk import.
    pub async fn record_events(&mut self, events: Vec<Event>) -> Result<pb::RecordEventsResponse> {
        let stream = tokio_stream::iter(
            events
                .into_iter()
                .map(|e| pb::RecordEventRequest {
                    event: Some(e.to_proto()),
                })
                .collect::<Vec<_>>(),
        );
        Ok(self.context.record_events(stream).await?.into_inner())
    }

    /// One page of events.
    pub async fn list_events(
        &mut self,
        object_type: Option<&str>,
        page_size: u32,
        page_token: &str,
    ) -> Result<pb::ListEventsResponse> {
        let request = pb::ListEventsRequest {
            object_type: object_type.unwrap_or_default().to_owned(),
            page_size,
            page_token: page_token.to_owned(),
            since: None,
            until: None,
        };
        Ok(self.context.list_events(request).await?.into_inner())
    }

    /// Every event, following page tokens.
    pub async fn list_all_events(
        &mut self,
        object_type: Option<&str>,
    ) -> Result<Vec<pb::StoredEvent>> {
        let mut all = Vec::new();
        let mut token = String::new();
        loop {
            let page = self.list_events(object_type, 1000, &token).await?;
            all.extend(page.events);
            if page.next_page_token.is_empty() {
                return Ok(all);
            }
            token = page.next_page_token;
        }
    }

    pub async fn list_constraints(
        &mut self,
        object_type: Option<&str>,
        kind: pb::ConstraintKind,
        include_retired: bool,
    ) -> Result<Vec<pb::Constraint>> {
        let request = pb::ListConstraintsRequest {
            object_type: object_type.unwrap_or_default().to_owned(),
            kind: kind.into(),
            include_retired,
            role: pb::ConstraintRole::Unspecified.into(),
        };
        self.list_constraints_with(request).await
    }

    /// ListConstraints with every filter of the request (role among them).
    pub async fn list_constraints_with(
        &mut self,
        request: pb::ListConstraintsRequest,
    ) -> Result<Vec<pb::Constraint>> {
        Ok(self
            .context
            .list_constraints(request)
            .await?
            .into_inner()
            .constraints)
    }

    pub async fn stable_poses(&mut self, object_type: &str) -> Result<Vec<pb::StablePose>> {
        let request = pb::GetStablePosesRequest {
            object_type: object_type.to_owned(),
        };
        Ok(self
            .context
            .get_stable_poses(request)
            .await?
            .into_inner()
            .stable_poses)
    }

    /// The learned stable poses and those predicted from the CAD model, with
    /// the model's symmetry.
    pub async fn stable_poses_with_predicted(
        &mut self,
        object_type: &str,
    ) -> Result<pb::GetStablePosesResponse> {
        let request = pb::GetStablePosesRequest {
            object_type: object_type.to_owned(),
        };
        Ok(self.context.get_stable_poses(request).await?.into_inner())
    }

    /// A stream of constraint changes.
    pub async fn watch_constraints(
        &mut self,
        object_type: Option<&str>,
        send_initial: bool,
    ) -> Result<tonic::Streaming<pb::ConstraintChange>> {
        let request = pb::WatchConstraintsRequest {
            object_type: object_type.unwrap_or_default().to_owned(),
            send_initial,
        };
        Ok(self.context.watch_constraints(request).await?.into_inner())
    }

    pub async fn declare_constraint(
        &mut self,
        constraint: pb::Constraint,
    ) -> Result<pb::Constraint> {
        let request = pb::DeclareConstraintRequest {
            constraint: Some(constraint),
        };
        self.context
            .declare_constraint(request)
            .await?
            .into_inner()
            .constraint
            .ok_or(ClientError::InvalidResponse {
                what: "DeclareConstraintResponse",
            })
    }

    pub async fn forget_object(&mut self, object_type: &str) -> Result<pb::ForgetObjectResponse> {
        let request = pb::ForgetObjectRequest {
            object_type: object_type.to_owned(),
        };
        Ok(self.context.forget_object(request).await?.into_inner())
    }

    /// Sets ε for an object type; returns the value in force.
    pub async fn configure_object(&mut self, object_type: &str, epsilon: f64) -> Result<f64> {
        let request = pb::ConfigureObjectRequest {
            object_type: object_type.to_owned(),
            epsilon,
        };
        Ok(self
            .context
            .configure_object(request)
            .await?
            .into_inner()
            .epsilon)
    }

    /// Every object type's ConfigureObject settings.
    pub async fn list_object_configs(&mut self) -> Result<Vec<pb::ObjectConfig>> {
        Ok(self
            .context
            .list_object_configs(pb::ListObjectConfigsRequest {})
            .await?
            .into_inner()
            .configs)
    }

    /// The mesh an object type's model was registered from.
    pub async fn export_model(&mut self, object_type: &str) -> Result<pb::ExportModelResponse> {
        let request = pb::ExportModelRequest {
            object_type: object_type.to_owned(),
        };
        Ok(self.perception.export_model(request).await?.into_inner())
    }

    pub async fn register_model(
        &mut self,
        object_type: &str,
        mesh: Vec<u8>,
        format: pb::MeshFormat,
        units: pb::LengthUnit,
    ) -> Result<pb::ModelInfo> {
        let request = pb::RegisterModelRequest {
            object_type: object_type.to_owned(),
            mesh,
            format: format.into(),
            units: units.into(),
        };
        self.perception
            .register_model(request)
            .await?
            .into_inner()
            .model
            .ok_or(ClientError::InvalidResponse {
                what: "RegisterModelResponse",
            })
    }

    pub async fn list_models(&mut self) -> Result<Vec<pb::ModelInfo>> {
        Ok(self
            .perception
            .list_models(pb::ListModelsRequest {})
            .await?
            .into_inner()
            .models)
    }

    pub async fn segment(&mut self, request: pb::SegmentRequest) -> Result<pb::SegmentResponse> {
        Ok(self.perception.segment(request).await?.into_inner())
    }

    /// Where to place the next part of a type (SuggestPlace).
    pub async fn suggest_place(
        &mut self,
        request: pb::SuggestPlaceRequest,
    ) -> Result<pb::SuggestPlaceResponse> {
        Ok(self.perception.suggest_place(request).await?.into_inner())
    }

    pub async fn locate(&mut self, request: pb::LocateRequest) -> Result<pb::LocateResponse> {
        Ok(self.perception.locate(request).await?.into_inner())
    }

    pub async fn report_outcome(
        &mut self,
        request: pb::ReportOutcomeRequest,
    ) -> Result<pb::ReportOutcomeResponse> {
        Ok(self.perception.report_outcome(request).await?.into_inner())
    }
}

/// Packs sensor-frame points as a PointCloud2-layout cloud (point_step 12).
#[must_use]
pub fn point_cloud(points: &[[f32; 3]], width: u32, height: u32, frame_id: &str) -> pb::PointCloud {
    let mut data = Vec::with_capacity(points.len() * 12);
    for p in points {
        for c in p {
            data.extend_from_slice(&c.to_le_bytes());
        }
    }
    pb::PointCloud {
        data,
        point_step: 12,
        width,
        height,
        frame_id: frame_id.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn isometry_round_trips_through_the_wire_pose() {
        let iso = Isometry3::new(
            nalgebra::Vector3::new(0.1, -0.2, 0.9),
            nalgebra::Vector3::new(0.3, -0.1, 1.2),
        );
        let back = isometry_from_pose(&pose_from_isometry(&iso)).unwrap();
        assert!((back.translation.vector - iso.translation.vector).norm() < 1e-12);
        assert!(back.rotation.angle_to(&iso.rotation) < 1e-12);
    }

    #[test]
    fn zero_quaternion_is_not_a_pose() {
        let pose = pb::Pose {
            position: Some(pb::Vec3 {
                x: 0.0,
                y: 0.0,
                z: 0.0,
            }),
            orientation: Some(pb::Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 0.0,
            }),
        };
        assert!(isometry_from_pose(&pose).is_none());
    }

    #[test]
    fn timestamps_round_trip() {
        let t = SystemTime::UNIX_EPOCH + Duration::new(1_765_000_000, 5);
        assert_eq!(system_time(&timestamp(t)), t);
    }
}
