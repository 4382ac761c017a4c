//! The last Locate calls, for the web view: a bounded ring of summaries
//! (path, timings, points, detections) and, for the newest, a top view of
//! its cloud downsampled to at most [`PICTURE_POINTS`] world-frame points.
//!
//! Recording costs one pass over at most [`PICTURE_POINTS`] records of the
//! cloud (a stride through it) and a short lock: nothing per point of the
//! full cloud.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};

use nalgebra::Isometry3;
use serde::Serialize;

use crate::cloud::CloudView;
use crate::events::{ObjectType, Timestamp};
use crate::segment_and_locate::{LocateAsk, LocateMode, LocateOutcome, LocatePath, LocatePurpose};

/// Locate summaries kept.
pub const KEPT: usize = 20;
/// Most points in the picture of the last Locate.
pub const PICTURE_POINTS: usize = 4000;

/// One detection, as the page draws it.
#[derive(Clone, Debug, Serialize)]
pub struct DetectionSummary {
    /// World position, metres.
    pub position: [f64; 3],
    /// Rotation about world z, radians (the top view's heading).
    pub yaw: f64,
    pub score: f64,
    pub constraint_id: Option<String>,
    pub stable_pose: Option<u32>,
}

/// One Locate call.
#[derive(Clone, Debug, Serialize)]
pub struct LocateSummary {
    /// 1, 2, … in call order since the server started.
    pub seq: u64,
    /// Milliseconds since the Unix epoch.
    pub at_ms: i64,
    pub object_type: String,
    pub mode: &'static str,
    pub purpose: &'static str,
    pub path: &'static str,
    pub segment_ms: f64,
    pub estimate_ms: f64,
    pub refine_ms: f64,
    pub total_ms: f64,
    pub points_in: usize,
    pub points_searched: usize,
    pub regions_searched: u32,
    pub dropped_stable_pose: u32,
    pub dropped_blacklist: u32,
    pub dropped_target: u32,
    pub detections: Vec<DetectionSummary>,
}

/// The newest Locate's cloud from above.
#[derive(Clone, Debug, Serialize)]
pub struct Picture {
    /// The [`LocateSummary::seq`] it belongs to.
    pub seq: u64,
    pub object_type: String,
    /// World-frame points, metres, finite only.
    pub points: Vec<[f32; 3]>,
    /// Records in the cloud, finite or not.
    pub cloud_points: usize,
    /// Where the sensor is, world frame.
    pub sensor: [f64; 3],
}

#[derive(Debug, Default)]
struct Inner {
    next_seq: u64,
    ring: VecDeque<LocateSummary>,
    picture: Option<Arc<Picture>>,
}

/// The ring of recent Locate calls; cheap to share.
#[derive(Debug, Default)]
pub struct RecentLocates {
    inner: Mutex<Inner>,
}

fn path_str(path: LocatePath) -> &'static str {
    match path {
        LocatePath::Constraint => "constraint",
        LocatePath::Fallback => "fallback",
        LocatePath::FullScene => "full_scene",
    }
}

fn mode_str(mode: LocateMode) -> &'static str {
    match mode {
        LocateMode::Auto => "auto",
        LocateMode::FullScene => "full_scene",
        LocateMode::ConstraintsOnly => "constraints_only",
    }
}

fn purpose_str(purpose: LocatePurpose) -> &'static str {
    match purpose {
        LocatePurpose::Inspect => "inspect",
        LocatePurpose::Pick => "pick",
    }
}

/// At most `limit` finite world-frame points of `cloud`: a regular grid
/// of its pixels when it is organised (every s-th column of every s-th
/// row, so the picture has no stride stripes), else every s-th record.
#[must_use]
pub fn downsample(
    cloud: &CloudView<'_>,
    world_from_sensor: &Isometry3<f64>,
    limit: usize,
) -> Vec<[f32; 3]> {
    let n = cloud.len();
    if n == 0 || limit == 0 {
        return Vec::new();
    }
    let indices: Box<dyn Iterator<Item = usize>> = match cloud.shape() {
        Some((w, h)) if w > 1 && h > 1 => {
            let (w, h) = (w as usize, h as usize);
            let mut s = ((n as f64 / limit as f64).sqrt().ceil() as usize).max(1);
            while w.div_ceil(s) * h.div_ceil(s) > limit {
                s += 1;
            }
            Box::new(
                (0..h)
                    .step_by(s)
                    .flat_map(move |v| (0..w).step_by(s).map(move |u| v * w + u)),
            )
        }
        _ => Box::new((0..n).step_by(n.div_ceil(limit).max(1))),
    };
    let mut out = Vec::with_capacity(limit.min(n));
    for i in indices {
        if let Some(p) = cloud.get(i)
            && p.iter().all(|c| c.is_finite())
        {
            let q = world_from_sensor
                * nalgebra::Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
            if q.coords.iter().all(|c| c.is_finite()) {
                out.push([q.x as f32, q.y as f32, q.z as f32]);
            }
        }
    }
    out
}

impl RecentLocates {
    /// Records one finished Locate.
    pub fn record(
        &self,
        object_type: &ObjectType,
        cloud: &CloudView<'_>,
        world_from_sensor: &Isometry3<f64>,
        ask: LocateAsk,
        o: &LocateOutcome,
    ) {
        let points = downsample(cloud, world_from_sensor, PICTURE_POINTS);
        let detections = o
            .detections
            .iter()
            .map(|d| {
                let t = d.world_from_object.translation.vector;
                let x_axis = d.world_from_object.rotation * nalgebra::Vector3::x();
                DetectionSummary {
                    position: [t.x, t.y, t.z],
                    yaw: x_axis.y.atan2(x_axis.x),
                    score: d.score,
                    constraint_id: d.constraint_id.as_ref().map(|c| c.0.clone()),
                    stable_pose: d.stable_pose.map(|s| s.0),
                }
            })
            .collect();
        let Ok(mut inner) = self.inner.lock() else {
            return;
        };
        inner.next_seq += 1;
        let seq = inner.next_seq;
        let summary = LocateSummary {
            seq,
            at_ms: Timestamp::now().0 / 1_000_000,
            object_type: object_type.as_str().to_owned(),
            mode: mode_str(ask.mode),
            purpose: purpose_str(ask.purpose),
            path: path_str(o.path),
            segment_ms: o.segment_ms,
            estimate_ms: o.estimate_ms,
            refine_ms: o.refine_ms,
            total_ms: o.total_ms,
            points_in: o.points_in,
            points_searched: o.points_searched,
            regions_searched: o.regions_searched,
            dropped_stable_pose: o.dropped_stable_pose,
            dropped_blacklist: o.dropped_blacklist,
            dropped_target: o.dropped_target,
            detections,
        };
        if inner.ring.len() == KEPT {
            inner.ring.pop_front();
        }
        inner.ring.push_back(summary);
        let s = world_from_sensor.translation.vector;
        inner.picture = Some(Arc::new(Picture {
            seq,
            object_type: object_type.as_str().to_owned(),
            points,
            cloud_points: cloud.len(),
            sensor: [s.x, s.y, s.z],
        }));
    }

    /// The kept summaries, newest first.
    #[must_use]
    pub fn summaries(&self) -> Vec<LocateSummary> {
        self.inner
            .lock()
            .map(|i| i.ring.iter().rev().cloned().collect())
            .unwrap_or_default()
    }

    /// The newest Locate's picture.
    #[must_use]
    pub fn picture(&self) -> Option<Arc<Picture>> {
        self.inner.lock().ok().and_then(|i| i.picture.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud;

    fn outcome(n: usize) -> LocateOutcome {
        LocateOutcome {
            detections: Vec::new(),
            path: LocatePath::FullScene,
            segment_ms: 0.0,
            estimate_ms: 1.0,
            refine_ms: 2.0,
            total_ms: 3.0,
            points_in: n,
            points_searched: n,
            dropped_stable_pose: 0,
            dropped_blacklist: 0,
            dropped_target: 0,
            regions_searched: 0,
        }
    }

    const ASK: LocateAsk = LocateAsk {
        mode: LocateMode::Auto,
        max_instances: 16,
        purpose: LocatePurpose::Inspect,
        resting: false,
    };

    #[test]
    fn the_ring_keeps_the_newest_and_the_picture_is_bounded() {
        let points: Vec<[f32; 3]> = (0..100_000)
            .map(|i| {
                [
                    i as f32 * 1e-5,
                    0.0,
                    if i % 7 == 0 { f32::NAN } else { 1.0 },
                ]
            })
            .collect();
        let bytes = cloud::encode(&points, 16);
        let view = CloudView::try_new(&bytes, 16, 0, 0, usize::MAX).unwrap();
        let recent = RecentLocates::default();
        let t = ObjectType::try_new("part").unwrap();
        let up = Isometry3::translation(0.0, 0.0, 0.5);
        for _ in 0..KEPT + 5 {
            recent.record(&t, &view, &up, ASK, &outcome(points.len()));
        }
        let s = recent.summaries();
        assert_eq!(s.len(), KEPT);
        assert_eq!(s[0].seq, (KEPT + 5) as u64, "newest first");
        assert_eq!(s[KEPT - 1].seq, 6);
        let p = recent.picture().expect("a picture");
        assert_eq!(p.seq, (KEPT + 5) as u64);
        assert!(p.points.len() <= PICTURE_POINTS, "{}", p.points.len());
        assert!(p.points.len() > PICTURE_POINTS / 2, "{}", p.points.len());
        assert!(p.points.iter().all(|q| q[2] == 1.5), "moved to the world");
        assert_eq!(p.cloud_points, 100_000);
    }

    #[test]
    fn an_organised_cloud_is_sampled_on_a_grid() {
        let (w, h) = (640u32, 480u32);
        let points: Vec<[f32; 3]> = (0..w * h)
            .map(|i| [(i % w) as f32, (i / w) as f32, 1.0])
            .collect();
        let bytes = cloud::encode(&points, 12);
        let view = CloudView::try_new(&bytes, 12, w, h, usize::MAX).unwrap();
        let p = downsample(&view, &Isometry3::identity(), PICTURE_POINTS);
        assert!(
            p.len() <= PICTURE_POINTS && p.len() > PICTURE_POINTS / 2,
            "{}",
            p.len()
        );
        let columns: std::collections::BTreeSet<u32> = p.iter().map(|q| q[0] as u32).collect();
        let rows: std::collections::BTreeSet<u32> = p.iter().map(|q| q[1] as u32).collect();
        assert_eq!(columns.len() * rows.len(), p.len(), "a grid");
    }

    #[test]
    fn a_small_cloud_is_kept_whole() {
        let bytes = cloud::encode(&[[0.0, 0.0, 1.0], [f32::NAN, 0.0, 0.0]], 12);
        let view = CloudView::try_new(&bytes, 12, 0, 0, 10).unwrap();
        assert_eq!(downsample(&view, &Isometry3::identity(), 10).len(), 1);
        assert!(downsample(&view, &Isometry3::identity(), 0).is_empty());
    }
}
