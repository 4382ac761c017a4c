//! Bad input, table-driven: each case is one request a buggy client might
//! send, with the status code and the start of the message it must get.
//! After every case the server still serves and what it stores (events,
//! constraints, stable poses, models) is unchanged.

use std::future::Future;
use std::pin::Pin;

use locus_client::{LocusClient, pb};
use locus_proto::pose_from_isometry;
use locus_server::config::Config;
use locus_server::service::RunningServer;
use locus_tests::{connect, sample_event};
use nalgebra::{Isometry3, Vector3};
use tonic::Code;

/// A closed binary STL cube of edge 40 mm, in metres.
fn cube_stl() -> Vec<u8> {
    sim_harness::mesh::box_mesh(Vector3::new(0.02, 0.02, 0.02)).to_stl_bytes()
}

/// A binary STL of `triangles` whose header claims `count` of them.
fn binary_stl(triangles: &[[[f32; 3]; 3]], count: u32) -> Vec<u8> {
    let mut out = vec![0u8; 80];
    out.extend_from_slice(&count.to_le_bytes());
    for t in triangles {
        out.extend_from_slice(&[0u8; 12]);
        for p in t {
            for c in p {
                out.extend_from_slice(&c.to_le_bytes());
            }
        }
        out.extend_from_slice(&[0u8; 2]);
    }
    out
}

const PLY_HEADER: &str = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n";

fn cloud(points: usize, width: u32, height: u32) -> pb::PointCloud {
    let pts: Vec<[f32; 3]> = (0..points)
        .map(|i| [0.001 * (i % 100) as f32, 0.001 * (i / 100) as f32, 1.0])
        .collect();
    let mut c = locus_client::point_cloud(&pts, width, height, "camera");
    c.width = width;
    c.height = height;
    c
}

fn locate(object_type: &str, cloud: pb::PointCloud) -> pb::LocateRequest {
    pb::LocateRequest {
        object_type: object_type.into(),
        cloud: Some(cloud),
        sensor_pose: Some(pose_from_isometry(&Isometry3::identity())),
        mode: pb::LocateMode::FullScene.into(),
        max_instances: 0,
        purpose: pb::LocatePurpose::Unspecified.into(),
        depth: None,
        resting: false,
    }
}

fn record(mutate: impl FnOnce(&mut pb::PoseEvent)) -> pb::RecordEventRequest {
    let mut event = sample_event(0, 1).to_proto();
    event.object_type = "cube".into();
    mutate(&mut event);
    pb::RecordEventRequest { event: Some(event) }
}

fn belt(mutate: impl FnOnce(&mut pb::Constraint)) -> pb::DeclareConstraintRequest {
    let v = |x, y, z| Some(pb::Vec3 { x, y, z });
    let mut c = pb::Constraint {
        object_type: "cube".into(),
        kind: pb::ConstraintKind::Belt.into(),
        epsilon: 0.05,
        geometry: Some(pb::constraint::Geometry::Belt(pb::BeltGeometry {
            point: v(0.0, 0.5, 0.8),
            direction: v(1.0, 0.0, 0.0),
            t_min: -0.2,
            t_max: 0.2,
        })),
        ..pb::Constraint::default()
    };
    mutate(&mut c);
    pb::DeclareConstraintRequest {
        constraint: Some(c),
    }
}

fn register(mesh: Vec<u8>, format: pb::MeshFormat, units: i32) -> pb::RegisterModelRequest {
    pb::RegisterModelRequest {
        object_type: "cube".into(),
        mesh,
        format: format.into(),
        units,
    }
}

/// Typed client calls and raw stub calls fail with a status alike.
trait IntoStatus {
    fn into_status(self) -> tonic::Status;
}

impl IntoStatus for tonic::Status {
    fn into_status(self) -> tonic::Status {
        self
    }
}

impl IntoStatus for locus_client::ClientError {
    fn into_status(self) -> tonic::Status {
        match self {
            locus_client::ClientError::Status(s) => s,
            other => tonic::Status::unknown(other.to_string()),
        }
    }
}

/// A RecordEventRequest whose event's object_type (field 1 of field 1) is
/// the bytes ff fe, which no UTF-8 decoder accepts.
fn non_utf8_record() -> Vec<u8> {
    let object_type = [0x0a, 0x02, 0xff, 0xfe];
    let mut out = vec![0x0a, object_type.len() as u8];
    out.extend_from_slice(&object_type);
    out
}

/// Sends `body` as the protobuf of one unary call, bypassing the generated
/// client's encoding.
async fn raw_unary(url: String, path: &'static str, body: Vec<u8>) -> Result<(), tonic::Status> {
    let channel = tonic::transport::Endpoint::from_shared(url)
        .map_err(|e| tonic::Status::unknown(e.to_string()))?
        .connect()
        .await
        .map_err(|e| tonic::Status::unknown(e.to_string()))?;
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready()
        .await
        .map_err(|e| tonic::Status::unknown(e.to_string()))?;
    grpc.unary(
        tonic::Request::new(body),
        http::uri::PathAndQuery::from_static(path),
        RawCodec,
    )
    .await
    .map(drop)
}

/// Bytes in, bytes out: the codec of [`raw_unary`].
#[derive(Clone, Copy, Default)]
struct RawCodec;

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawCodec;
    type Decoder = RawCodec;

    fn encoder(&mut self) -> Self::Encoder {
        RawCodec
    }

    fn decoder(&mut self) -> Self::Decoder {
        RawCodec
    }
}

impl tonic::codec::Encoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn encode(
        &mut self,
        item: Vec<u8>,
        dst: &mut tonic::codec::EncodeBuf<'_>,
    ) -> Result<(), tonic::Status> {
        bytes::BufMut::put_slice(dst, &item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawCodec {
    type Item = Vec<u8>;
    type Error = tonic::Status;

    fn decode(
        &mut self,
        src: &mut tonic::codec::DecodeBuf<'_>,
    ) -> Result<Option<Vec<u8>>, tonic::Status> {
        let n = bytes::Buf::remaining(src);
        Ok(Some(bytes::Buf::copy_to_bytes(src, n).to_vec()))
    }
}

type Call = Pin<Box<dyn Future<Output = Result<(), tonic::Status>> + Send>>;

/// What the server stores, as seen through its API.
#[derive(Debug, PartialEq)]
struct State {
    events: Vec<pb::StoredEvent>,
    constraints: Vec<pb::Constraint>,
    stable_poses: Vec<pb::StablePose>,
    models: Vec<pb::ModelInfo>,
}

async fn state(client: &mut LocusClient) -> State {
    State {
        events: client.list_all_events(None).await.expect("lists events"),
        constraints: client
            .list_constraints(None, pb::ConstraintKind::Unspecified, true)
            .await
            .expect("lists constraints"),
        stable_poses: client
            .stable_poses("cube")
            .await
            .expect("lists stable poses"),
        models: client.list_models().await.expect("lists models"),
    }
}

const MAX_MESSAGE: usize = 8 * 1024 * 1024;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_kind_of_bad_input_gets_its_status_and_changes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let server = RunningServer::start(Config {
        max_points: 50_000,
        max_message_bytes: MAX_MESSAGE,
        // "cube" is the one type: any other is over the limit.
        max_object_types: 1,
        ..Config::for_data_dir(dir.path())
    })
    .await
    .unwrap();
    let mut client = connect(&server.url()).await;
    // Something to keep: a model, a learned belt, a declared point.
    client
        .perception()
        .register_model(register(cube_stl(), pb::MeshFormat::Stl, 1))
        .await
        .unwrap();
    for i in 0..6 {
        let pose = Isometry3::new(
            Vector3::new(-0.3 + 0.1 * i as f64, 0.2, 0.8),
            Vector3::zeros(),
        );
        let event = locus_client::Event::new("cube", pose, pb::Action::Pick);
        client.record_event(&event).await.unwrap();
    }
    client
        .context()
        .declare_constraint(belt(|c| {
            c.kind = pb::ConstraintKind::Point.into();
            c.geometry = Some(pb::constraint::Geometry::Point(pb::PointGeometry {
                center: Some(pb::Vec3 {
                    x: 0.3,
                    y: -0.3,
                    z: 0.8,
                }),
            }));
        }))
        .await
        .unwrap();
    let before = state(&mut client).await;
    assert_eq!(before.events.len(), 6);
    assert!(!before.constraints.is_empty());

    let url = server.url();
    let ev = "locus.v1.RecordEventRequest.event";
    let dc = "locus.v1.DeclareConstraintRequest.constraint";
    let lr = "locus.v1.LocateRequest";
    let rm = "locus.v1.RegisterModelRequest";
    // (name, expected code, expected message prefix, text the message must
    // also hold, the call)
    let mut cases: Vec<(&str, Code, String, &str, Call)> = Vec::new();
    macro_rules! case {
        ($name:expr, $code:expr, $prefix:expr, |$c:ident| $body:expr) => {
            case!($name, $code, $prefix, holds "", |$c| $body)
        };
        ($name:expr, $code:expr, $prefix:expr, holds $holds:expr, |$c:ident| $body:expr) => {{
            let url = url.clone();
            let call: Call = Box::pin(async move {
                #[allow(unused_mut)]
                let mut $c = LocusClient::connect(url).await.unwrap();
                $body.await.map(|_| ()).map_err(IntoStatus::into_status)
            });
            cases.push(($name, $code, $prefix.to_string(), $holds, call));
        }};
    }
    let nan = f64::NAN;
    let inf = f64::INFINITY;
    let ia = Code::InvalidArgument;

    // Events: every numeric field non-finite, bad quaternions, labels, enums.
    for (name, field, value) in [
        ("NaN position.x", "pose.position.x", nan),
        ("inf position.y", "pose.position.y", inf),
        ("-inf position.z", "pose.position.z", -inf),
    ] {
        case!(name, ia, format!("{ev}.{field}"), |c| c
            .context()
            .record_event(record(|e| {
                let p = e.pose.as_mut().unwrap().position.as_mut().unwrap();
                match field {
                    "pose.position.x" => p.x = value,
                    "pose.position.y" => p.y = value,
                    _ => p.z = value,
                }
            })));
    }
    for (name, field, value) in [
        ("NaN orientation.x", "pose.orientation.x", nan),
        ("inf orientation.w", "pose.orientation.w", inf),
        ("non-unit quaternion", "pose.orientation", 2.0),
        ("zero quaternion", "pose.orientation", 0.0),
    ] {
        case!(name, ia, format!("{ev}.{field}"), |c| c
            .context()
            .record_event(record(|e| {
                let q = e.pose.as_mut().unwrap().orientation.as_mut().unwrap();
                if field.ends_with(".x") {
                    q.x = value;
                } else {
                    *q = pb::Quaternion {
                        x: 0.0,
                        y: 0.0,
                        z: 0.0,
                        w: value,
                    };
                }
            })));
    }
    case!("empty object type", ia, format!("{ev}.object_type"), |c| c
        .context()
        .record_event(record(|e| e.object_type.clear())));
    case!("huge object type", ia, format!("{ev}.object_type"), |c| c
        .context()
        .record_event(record(|e| e.object_type = "x".repeat(100_000))));
    case!(
        "object type with a newline",
        ia,
        format!("{ev}.object_type"),
        |c| c
            .context()
            .record_event(record(|e| e.object_type = "cu\nbe".into()))
    );
    case!("unknown action", ia, format!("{ev}.action"), |c| c
        .context()
        .record_event(record(|e| e.action = 99)));
    case!("negative nanos", ia, format!("{ev}.time"), |c| c
        .context()
        .record_event(record(|e| e.time =
            Some(prost_types::Timestamp {
                seconds: 1,
                nanos: -1
            }))));
    case!("no event", ia, ev, |c| c
        .context()
        .record_event(pb::RecordEventRequest { event: None }));

    // Declared constraints and configuration.
    case!("negative epsilon", ia, format!("{dc}.epsilon"), |c| c
        .context()
        .declare_constraint(belt(|b| b.epsilon = -0.01)));
    case!("NaN epsilon", ia, format!("{dc}.epsilon"), |c| c
        .context()
        .declare_constraint(belt(|b| b.epsilon = nan)));
    case!(
        "NaN belt direction",
        ia,
        format!("{dc}.belt.direction"),
        |c| c.context().declare_constraint(belt(|b| {
            if let Some(pb::constraint::Geometry::Belt(g)) = b.geometry.as_mut() {
                g.direction = Some(pb::Vec3 {
                    x: nan,
                    y: 0.0,
                    z: 0.0,
                });
            }
        }))
    );
    case!("inf belt extent", ia, format!("{dc}.belt"), |c| c
        .context()
        .declare_constraint(belt(|b| {
            if let Some(pb::constraint::Geometry::Belt(g)) = b.geometry.as_mut() {
                g.t_max = inf;
            }
        })));
    case!("unknown constraint kind", ia, format!("{dc}.kind"), |c| c
        .context()
        .declare_constraint(belt(|b| b.kind = 42)));
    case!(
        "configure: epsilon over 10 m",
        ia,
        "locus.v1.ConfigureObjectRequest.epsilon",
        |c| c.configure_object("cube", 11.0)
    );
    case!(
        "configure: negative epsilon",
        ia,
        "locus.v1.ConfigureObjectRequest.epsilon",
        |c| c.configure_object("cube", -1.0)
    );
    case!(
        "configure: NaN epsilon",
        ia,
        "locus.v1.ConfigureObjectRequest.epsilon",
        |c| c.configure_object("cube", nan)
    );

    case!(
        "configure: a type beyond --max-object-types",
        Code::ResourceExhausted,
        "object type \"gear\" would be type 2",
        |c| c.configure_object("gear", 0.05)
    );

    // Failure reports.
    let ro = "locus.v1.ReportOutcomeRequest";
    let failure = |object_type: &str| pb::ReportOutcomeRequest {
        object_type: object_type.into(),
        pose: Some(pose_from_isometry(&Isometry3::translation(0.1, 0.2, 0.8))),
        outcome: pb::Outcome::Failure.into(),
        ..Default::default()
    };
    for (name, angle) in [
        ("blacklist_angle over π", 3.2),
        ("negative blacklist_angle", -0.1),
        ("NaN blacklist_angle", nan),
    ] {
        let request = pb::ReportOutcomeRequest {
            blacklist_angle: angle,
            ..failure("cube")
        };
        case!(name, ia, format!("{ro}.blacklist_angle"), |c| c
            .report_outcome(request));
    }
    let request = pb::ReportOutcomeRequest {
        blacklist_radius: 2.0,
        ..failure("cube")
    };
    case!(
        "blacklist_radius over 1 m",
        ia,
        format!("{ro}.blacklist_radius"),
        |c| c.report_outcome(request)
    );
    let request = failure("gear");
    case!(
        "failure report for a type beyond --max-object-types",
        Code::ResourceExhausted,
        "object type \"gear\" would be type 2",
        |c| c.report_outcome(request)
    );

    // Clouds.
    case!(
        "point_step < 12",
        ia,
        format!("{lr}.cloud.point_step"),
        |c| c.locate({
            let mut cl = cloud(100, 100, 1);
            cl.point_step = 8;
            locate("cube", cl)
        })
    );
    case!(
        "data not a multiple of point_step",
        ia,
        format!("{lr}.cloud.data"),
        |c| c.locate({
            let mut cl = cloud(100, 100, 1);
            cl.data.truncate(cl.data.len() - 3);
            locate("cube", cl)
        })
    );
    case!(
        "width × height ≠ points",
        ia,
        format!("{lr}.cloud"),
        |c| c.locate(locate("cube", cloud(100, 7, 3)))
    );
    case!(
        "a declared count far beyond the data",
        ia,
        format!("{lr}.cloud"),
        |c| c.locate(locate("cube", cloud(100, 1_000_000, 1_000)))
    );
    case!("empty cloud", ia, format!("{lr}.cloud"), |c| c
        .locate(locate("cube", cloud(0, 0, 0))));
    case!(
        "more points than --max-points",
        Code::ResourceExhausted,
        format!("{lr}.cloud"),
        |c| c.locate(locate("cube", cloud(50_001, 50_001, 1)))
    );
    case!(
        "NaN sensor pose",
        ia,
        format!("{lr}.sensor_pose.position.x"),
        |c| c.locate({
            let mut r = locate("cube", cloud(100, 100, 1));
            r.sensor_pose.as_mut().unwrap().position.as_mut().unwrap().x = nan;
            r
        })
    );
    case!("unknown locate mode", ia, format!("{lr}.mode"), |c| c
        .locate({
            let mut r = locate("cube", cloud(100, 100, 1));
            r.mode = 42;
            r
        }));
    case!("unknown object type", Code::NotFound, "", |c| c
        .locate(locate("gear", cloud(100, 100, 1))));

    // Meshes.
    let one = [[[0.0f32, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]]];
    case!(
        "STL truncated (header says 1000 triangles)",
        ia,
        format!("{rm}.mesh"),
        |c| c
            .perception()
            .register_model(register(binary_stl(&one, 1000), pb::MeshFormat::Stl, 1))
    );
    case!(
        "STL header says 0 triangles",
        ia,
        format!("{rm}.mesh"),
        |c| c
            .perception()
            .register_model(register(binary_stl(&one, 0), pb::MeshFormat::Stl, 1))
    );
    case!("STL with a NaN vertex", ia, format!("{rm}.mesh"), |c| c
        .perception()
        .register_model(register(
            binary_stl(
                &[[[f32::NAN, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]]],
                1
            ),
            pb::MeshFormat::Stl,
            1
        )));
    case!("mesh of zero area", ia, format!("{rm}.mesh"), |c| c
        .perception()
        .register_model(register(
            binary_stl(
                &[[[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.02, 0.0, 0.0]]; 4],
                4
            ),
            pb::MeshFormat::Stl,
            1
        )));
    case!("PLY with a wrong header", ia, format!("{rm}.mesh"), |c| c
        .perception()
        .register_model(register(
            b"ply\nformat klingon 1.0\nend_header\n".to_vec(),
            pb::MeshFormat::Ply,
            1
        )));
    case!(
        "PLY face pointing at a missing vertex",
        ia,
        format!("{rm}.mesh"),
        |c| c.perception().register_model(register(
            format!("{PLY_HEADER}0 0 0\n0.01 0 0\n0 0.01 0\n3 0 1 7\n").into_bytes(),
            pb::MeshFormat::Ply,
            1
        ))
    );
    case!("empty mesh", ia, format!("{rm}.mesh"), |c| c
        .perception()
        .register_model(register(Vec::new(), pb::MeshFormat::Stl, 1)));
    case!("unknown units", ia, format!("{rm}.units"), |c| c
        .perception()
        .register_model(register(cube_stl(), pb::MeshFormat::Stl, 7)));

    // Paging and size limits.
    case!(
        "a page token from nowhere",
        ia,
        "locus.v1.ListEventsRequest.page_token",
        |c| c.list_events(None, 10, "not-a-token")
    );
    case!(
        "a page larger than 1000",
        ia,
        "locus.v1.ListEventsRequest.page_size",
        |c| c.list_events(None, 5000, "")
    );
    case!(
        "a message over --max-message-bytes",
        Code::OutOfRange,
        "",
        |c| c.perception().register_model(register(
            vec![0u8; MAX_MESSAGE + 1],
            pb::MeshFormat::Stl,
            1
        ))
    );
    case!(
        "segment for a type with no constraints",
        Code::FailedPrecondition,
        "",
        |c| c.segment(pb::SegmentRequest {
            object_type: "gear".into(),
            cloud: Some(cloud(100, 100, 1)),
            sensor_pose: Some(pose_from_isometry(&Isometry3::identity())),
            return_points: false,
            depth: None,
        })
    );

    // Issue 15.6: depth images with intrinsics instead of clouds.
    let depth = |mutate: &dyn Fn(&mut pb::DepthImage)| {
        let mut d = pb::DepthImage {
            height: 4,
            width: 8,
            encoding: "16UC1".into(),
            is_bigendian: false,
            step: 16,
            data: [1000u16; 32].iter().flat_map(|d| d.to_le_bytes()).collect(),
            intrinsics: Some(pb::CameraIntrinsics {
                fx: 500.0,
                fy: 500.0,
                cx: 3.5,
                cy: 1.5,
                distortion_model: "plumb_bob".into(),
                d: vec![0.0; 5],
            }),
            frame_id: "camera".into(),
        };
        mutate(&mut d);
        let mut r = locate("gear", cloud(1, 1, 1));
        r.cloud = None;
        r.depth = Some(d);
        r
    };
    let ld = format!("{lr}.depth");
    for (name, field, holds, request) in [
        (
            "depth: data shorter than height × step",
            "data",
            "needs 64",
            depth(&|d| d.data.truncate(40)),
        ),
        (
            "depth: step less than a row",
            "step",
            "less than width 8",
            depth(&|d| d.step = 15),
        ),
        (
            "depth: unknown encoding",
            "encoding",
            "rgb8",
            depth(&|d| d.encoding = "rgb8".into()),
        ),
        (
            "depth: no pixels",
            "width",
            "0 × 4",
            depth(&|d| d.width = 0),
        ),
        (
            "depth: NaN fx",
            "intrinsics.fx",
            "NaN",
            depth(&|d| d.intrinsics.as_mut().unwrap().fx = f64::NAN),
        ),
        (
            "depth: fy 0",
            "intrinsics.fy",
            "positive",
            depth(&|d| d.intrinsics.as_mut().unwrap().fy = 0.0),
        ),
        (
            "depth: infinite cx",
            "intrinsics.cx",
            "finite",
            depth(&|d| d.intrinsics.as_mut().unwrap().cx = f64::INFINITY),
        ),
        (
            "depth: plumb_bob distortion, not applied",
            "intrinsics.d",
            "rectify",
            depth(&|d| d.intrinsics.as_mut().unwrap().d = vec![0.1, -0.05, 0.0, 0.0, 0.0]),
        ),
        (
            "depth: no intrinsics",
            "intrinsics",
            "required",
            depth(&|d| d.intrinsics = None),
        ),
        ("depth and cloud both", "", "one of cloud and depth", {
            let mut r = depth(&|_| {});
            r.cloud = Some(cloud(10, 10, 1));
            r
        }),
    ] {
        let prefix = if field.is_empty() {
            ld.clone()
        } else {
            format!("{ld}.{field}")
        };
        case!(name, ia, prefix, holds holds, |c| c.locate(request));
    }
    case!(
        "depth: more pixels than --max-points",
        Code::ResourceExhausted,
        format!("{ld}.data"),
        holds "62500 pixels",
        |c| c.locate(depth(&|d| {
            d.width = 250;
            d.height = 250;
            d.step = 500;
            d.data = vec![0; 250 * 500];
        }))
    );
    case!(
        "neither cloud nor depth",
        ia,
        format!("{lr}.cloud"),
        holds "or depth",
        |c| c.locate({
            let mut r = locate("gear", cloud(1, 1, 1));
            r.cloud = None;
            r
        })
    );
    case!(
        "segment: depth with a bad encoding",
        ia,
        "locus.v1.SegmentRequest.depth.encoding",
        |c| c.segment(pb::SegmentRequest {
            object_type: "gear".into(),
            cloud: None,
            sensor_pose: Some(pose_from_isometry(&Isometry3::identity())),
            return_points: false,
            depth: depth(&|d| d.encoding = "32FC3".into()).depth,
        })
    );
    // SuggestPlace takes a depth image too (its vision), checked the same.
    let sp = "locus.v1.SuggestPlaceRequest";
    let suggest = |depth: Option<pb::DepthImage>, cloud_too: bool| pb::SuggestPlaceRequest {
        object_type: "gear".into(),
        cloud: cloud_too.then(|| cloud(10, 10, 1)),
        sensor_pose: Some(pose_from_isometry(&Isometry3::identity())),
        depth,
    };
    case!(
        "suggest place: depth with a bad encoding",
        ia,
        format!("{sp}.depth.encoding"),
        holds "32FC3",
        |c| c.suggest_place(suggest(depth(&|d| d.encoding = "32FC3".into()).depth, false))
    );
    case!(
        "suggest place: depth with a distortion not applied",
        ia,
        format!("{sp}.depth.intrinsics.d"),
        holds "rectify",
        |c| c.suggest_place(suggest(
            depth(&|d| d.intrinsics.as_mut().unwrap().d = vec![0.1, 0.0, 0.0, 0.0, 0.0]).depth,
            false
        ))
    );
    case!(
        "suggest place: depth and cloud both",
        ia,
        format!("{sp}.depth"),
        holds "one of cloud and depth",
        |c| c.suggest_place(suggest(depth(&|_| {}).depth, true))
    );
    case!(
        "suggest place: depth without its sensor_pose",
        ia,
        format!("{sp}.sensor_pose"),
        |c| c.suggest_place(pb::SuggestPlaceRequest {
            sensor_pose: None,
            ..suggest(depth(&|_| {}).depth, false)
        })
    );

    // Issue 13.4: inputs that used to be accepted, and wrong messages.
    let far_cube = {
        let mut mesh = sim_harness::mesh::box_mesh(Vector3::new(0.015, 0.015, 0.015));
        for v in &mut mesh.vertices {
            v.x += 5000.0;
        }
        mesh.to_stl_bytes()
    };
    case!(
        "a 30 mm cube 5 km from its origin",
        ia,
        format!("{rm}.mesh"),
        holds "from its own origin",
        |c| c
            .perception()
            .register_model(register(far_cube, pb::MeshFormat::Stl, 1))
    );
    let trailing = {
        let mut stl = cube_stl();
        stl.extend(std::iter::repeat_n(0u8, 1 << 20));
        stl
    };
    case!(
        "binary STL with 1 MB of trailing bytes",
        ia,
        format!("{rm}.mesh"),
        holds "1048576 bytes more",
        |c| c
            .perception()
            .register_model(register(trailing, pb::MeshFormat::Stl, 1))
    );
    case!(
        "constraint kind UNSPECIFIED",
        ia,
        format!("{dc}.kind"),
        holds "UNSPECIFIED",
        |c| c.context().declare_constraint(belt(|b| b.kind = 0))
    );
    for (name, source) in [
        ("source with a CR", "cell\r1"),
        ("source with a LF", "cell\n1"),
        ("source with a NUL", "cell\u{0}1"),
    ] {
        case!(name, ia, format!("{ev}.source"), holds "control characters", |c| c
            .context()
            .record_event(record(|e| e.source = source.into())));
    }
    case!(
        "CONSTRAINTS_ONLY for a type with no constraints",
        Code::FailedPrecondition,
        "object type \"gear\" has no constraints",
        |c| c.locate({
            let mut r = locate("gear", cloud(100, 100, 1));
            r.mode = pb::LocateMode::ConstraintsOnly.into();
            r
        })
    );
    let v = |x, y, z| Some(pb::Vec3 { x, y, z });
    case!(
        "a left-handed table (normal = −(axis_u × axis_w))",
        ia,
        format!("{dc}.table: normal is not axis_u × axis_w"),
        holds "left-handed",
        |c| c.context().declare_constraint(belt(|b| {
            b.kind = pb::ConstraintKind::Table.into();
            b.geometry = Some(pb::constraint::Geometry::Table(pb::TableGeometry {
                point: v(0.0, 0.0, 0.8),
                normal: v(0.0, 0.0, -1.0),
                axis_u: v(1.0, 0.0, 0.0),
                axis_w: v(0.0, 1.0, 0.0),
                u_min: -0.1,
                u_max: 0.1,
                w_min: -0.1,
                w_max: 0.1,
            }));
        }))
    );
    case!(
        "a fixture index range of i32::MIN..=i32::MAX",
        ia,
        format!("{dc}.fixture: the index range holds 4294967296 nodes"),
        |c| c.context().declare_constraint(belt(|b| {
            b.kind = pb::ConstraintKind::Fixture.into();
            b.geometry = Some(pb::constraint::Geometry::Fixture(pb::FixtureGeometry {
                origin: v(0.0, 0.0, 0.8),
                span1: v(0.05, 0.0, 0.0),
                span2: v(0.0, 0.05, 0.0),
                n_min: i32::MIN,
                n_max: i32::MAX,
                m_min: 0,
                m_max: 0,
                slots: Vec::new(),
            }));
        }))
    );
    case!(
        "stable_pose_id 999999",
        ia,
        format!("{dc}.stable_pose_id"),
        holds "999999",
        |c| c.context().declare_constraint(belt(|b| {
            b.structured = true;
            b.stable_pose_id = 999_999;
        }))
    );
    case!(
        "position.x 1e300, printed compactly",
        ia,
        format!("{ev}.pose.position.x"),
        holds "is 1e300,",
        |c| c.context().record_event(record(|e| {
            e.pose.as_mut().unwrap().position.as_mut().unwrap().x = 1e300;
        }))
    );
    case!(
        "epsilon 1e300, printed compactly",
        ia,
        format!("{dc}.epsilon"),
        holds "is 1e300,",
        |c| c.context().declare_constraint(belt(|b| b.epsilon = 1e300))
    );

    // A string field that is not UTF-8 cannot be decoded at all: gRPC's
    // status code rules make that INTERNAL, with tonic's message.
    case!(
        "non-UTF-8 object type",
        Code::Internal,
        "failed to decode Protobuf message",
        |c| {
            drop(c);
            raw_unary(
                url.clone(),
                "/locus.v1.Context/RecordEvent",
                non_utf8_record(),
            )
        }
    );

    let total = cases.len();
    eprintln!("{total} bad-input cases");
    let mut failures = Vec::new();
    for (name, code, prefix, holds, call) in cases {
        let result = call.await;
        match result {
            Err(s)
                if s.code() == code
                    && s.message().starts_with(&prefix)
                    && s.message().contains(holds)
                    && s.message().len() < 400 => {}
            Err(s) => failures.push(format!(
                "{name}: expected {code:?} '{prefix}…{holds}…' (under 400 bytes), got {:?} '{}'",
                s.code(),
                s.message()
            )),
            Ok(()) => failures.push(format!("{name}: expected {code:?}, got OK")),
        }
        assert_eq!(
            client.health().await.unwrap(),
            tonic_health::pb::health_check_response::ServingStatus::Serving,
            "{name}: the server still serves"
        );
        let after = state(&mut client).await;
        if after != before {
            failures.push(format!("{name}: the stored state changed"));
        }
    }
    assert!(total >= 30, "{total} cases");
    assert!(
        failures.is_empty(),
        "{} of {total} cases failed:\n{}",
        failures.len(),
        failures.join("\n")
    );
    server.stop().await.unwrap();
}
