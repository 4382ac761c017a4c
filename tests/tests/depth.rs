//! Depth images on the wire (issue 15.6): the same frame sent as a cloud
//! and as a depth image with its intrinsics (16UC1 in mm, 32FC1 in m) gives
//! the same Locate and Segment.

use locus_client::{isometry_from_pose, pb, pose_from_isometry};
use locus_tests::{connect, start_server};
use nalgebra::Point3;
use sim_harness::camera::{DepthFrame, RenderOptions, render};
use sim_harness::cell::{CellLayout, paper_cell_scene};
use sim_harness::sim::depth_image;

const TYPE: &str = "rotorcap";

fn request(
    frame: &DepthFrame,
    cloud: Option<pb::PointCloud>,
    depth: Option<pb::DepthImage>,
) -> pb::LocateRequest {
    pb::LocateRequest {
        object_type: TYPE.into(),
        cloud,
        sensor_pose: Some(pose_from_isometry(&frame.world_from_sensor)),
        mode: pb::LocateMode::FullScene.into(),
        max_instances: 0,
        purpose: pb::LocatePurpose::Inspect.into(),
        resting: false,
        depth,
    }
}

fn positions(r: &pb::LocateResponse) -> Vec<Point3<f64>> {
    r.detections
        .iter()
        .map(|d| {
            let p = isometry_from_pose(d.pose.as_ref().expect("a pose")).expect("valid");
            Point3::from(p.translation.vector)
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_depth_image_locates_and_segments_like_its_cloud() {
    let dir = tempfile::tempdir().unwrap();
    let server = start_server(dir.path()).await;
    let mut client = connect(&server.url()).await;
    locus_tests::register_rotorcap(&mut client, TYPE)
        .await
        .expect("the rotorcap registers");
    let layout = CellLayout::paper();
    let camera = layout.camera();
    let (scene, truth) = paper_cell_scene(3);
    let frame = render(&scene, &camera, &RenderOptions::ideal());
    let cloud = pb::PointCloud {
        data: frame.to_pointcloud2_bytes(),
        point_step: 16,
        width: frame.width,
        height: frame.height,
        frame_id: "camera".into(),
    };
    let mm = depth_image(&frame, &camera.intrinsics);
    assert_eq!(
        mm.data.len(),
        cloud.data.len() / 8,
        "2 bytes a pixel, not 16"
    );
    // 32FC1, big-endian, rows padded by 4 bytes.
    let metres = {
        let mut d = depth_image(&frame, &camera.intrinsics);
        d.encoding = "32FC1".into();
        d.is_bigendian = true;
        d.step = frame.width * 4 + 4;
        d.data = frame
            .points
            .chunks(frame.width as usize)
            .flat_map(|row| row.iter().flat_map(|p| p[2].to_be_bytes()).chain([0u8; 4]))
            .collect();
        d
    };

    let by_cloud = client
        .locate(request(&frame, Some(cloud.clone()), None))
        .await
        .unwrap();
    let from_cloud = positions(&by_cloud);
    assert!(
        from_cloud.len() >= truth.parts.len() / 2,
        "{} detections from the cloud",
        from_cloud.len()
    );
    for (name, depth, tolerance) in [("16UC1", mm, 0.004), ("32FC1", metres.clone(), 0.002)] {
        let r = client
            .locate(request(&frame, None, Some(depth)))
            .await
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(r.points_in, by_cloud.points_in, "{name}: one point a pixel");
        assert_eq!(r.path(), pb::LocatePath::FullScene);
        let found = positions(&r);
        assert_eq!(found.len(), from_cloud.len(), "{name}: as many detections");
        for p in &found {
            let nearest = from_cloud
                .iter()
                .map(|q| (p - q).norm())
                .fold(f64::INFINITY, f64::min);
            assert!(
                nearest < tolerance,
                "{name}: a detection {nearest} m from the cloud's"
            );
        }
    }

    // A belt from picks: Segment crops the depth image as it crops the cloud.
    for (_, pose) in &truth.parts {
        client
            .record_event(&locus_client::Event::new(TYPE, *pose, pb::Action::Pick))
            .await
            .unwrap();
    }
    let segment =
        |cloud: Option<pb::PointCloud>, depth: Option<pb::DepthImage>| pb::SegmentRequest {
            object_type: TYPE.into(),
            cloud,
            sensor_pose: Some(pose_from_isometry(&frame.world_from_sensor)),
            return_points: false,
            depth,
        };
    let kept_cloud = client.segment(segment(Some(cloud), None)).await.unwrap();
    let kept_depth = client.segment(segment(None, Some(metres))).await.unwrap();
    assert!(kept_cloud.points_kept > 1000, "{kept_cloud:?}");
    assert_eq!(kept_depth.points_in, kept_cloud.points_in);
    assert_eq!(kept_depth.points_nonfinite, kept_cloud.points_nonfinite);
    let diff = kept_depth.points_kept.abs_diff(kept_cloud.points_kept);
    assert!(
        diff * 200 <= kept_cloud.points_kept,
        "kept {} from depth, {} from the cloud",
        kept_depth.points_kept,
        kept_cloud.points_kept
    );
    server.stop().await.unwrap();
}
