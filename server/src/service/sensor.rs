//! What a Locate or Segment sees, at the door: a `PointCloud`, or a
//! `DepthImage` with its intrinsics ([`crate::depth`] unprojects it), exactly
//! one of the two.

use locus_proto::v1 as pb;
use tonic::Status;

use crate::cloud::{CloudError, CloudView};
use crate::depth::{DepthCloud, DepthImage, DepthInput, Intrinsics};

use super::convert::{self, FieldViolation};

/// Validates the cloud's layout; the view borrows the request's bytes.
pub fn cloud_view<'a>(
    cloud: &'a Option<pb::PointCloud>,
    parent: &str,
    max_points: usize,
) -> Result<CloudView<'a>, Status> {
    let field = format!("{parent}.cloud");
    let c = convert::required(cloud, &field)?;
    let pb::PointCloud {
        data,
        point_step,
        width,
        height,
        frame_id: _,
    } = c;
    if data.is_empty() {
        return Err(FieldViolation::new(
            format!("{field}.data"),
            "is empty: a cloud needs at least one point",
        )
        .into());
    }
    CloudView::try_new(data, *point_step, *width, *height, max_points).map_err(|e| match e {
        CloudError::TooManyPoints { .. } => {
            Status::resource_exhausted(format!("{field}.data: {e}"))
        }
        CloudError::PointStepTooSmall { .. } => {
            FieldViolation::new(format!("{field}.point_step"), e).into()
        }
        CloudError::LengthNotMultiple { .. } => {
            FieldViolation::new(format!("{field}.data"), e).into()
        }
        CloudError::ShapeMismatch { .. } => FieldViolation::new(format!("{field}.width"), e).into(),
    })
}

/// Validates a depth image and its intrinsics (no conversion yet).
pub fn depth_image<'a>(
    depth: &'a pb::DepthImage,
    parent: &str,
    max_points: usize,
) -> Result<DepthImage<'a>, Status> {
    let field = format!("{parent}.depth");
    let pb::DepthImage {
        height,
        width,
        encoding,
        is_bigendian,
        step,
        data,
        intrinsics,
        frame_id: _,
    } = depth;
    let k = convert::required(intrinsics, &format!("{field}.intrinsics"))?;
    let pb::CameraIntrinsics {
        fx,
        fy,
        cx,
        cy,
        distortion_model,
        d,
    } = k;
    DepthImage::try_new(
        DepthInput {
            width: *width,
            height: *height,
            encoding,
            big_endian: *is_bigendian,
            step: *step,
            data,
            intrinsics: Intrinsics {
                fx: *fx,
                fy: *fy,
                cx: *cx,
                cy: *cy,
            },
            distortion_model,
            distortion: d,
        },
        max_points,
    )
    .map_err(|e| super::error::depth_status(&e, &field))
}

/// The points of a request, from whichever form it came in.
pub enum Points<'a> {
    Cloud(CloudView<'a>),
    Depth(DepthCloud),
}

impl Points<'_> {
    /// The organised (or not) sensor-frame cloud to segment and locate in.
    pub fn view(&self, max_points: usize) -> Result<CloudView<'_>, Status> {
        match self {
            Points::Cloud(view) => Ok(*view),
            // Validated as an image already: the shape and count hold.
            Points::Depth(cloud) => cloud
                .view(max_points)
                .map_err(|e| Status::internal(format!("depth image unprojected badly: {e}"))),
        }
    }
}

enum Validated<'a> {
    Cloud(CloudView<'a>),
    Depth(DepthImage<'a>),
}

/// Exactly one of `cloud` and `depth`, validated.
fn validate<'a>(
    cloud: &'a Option<pb::PointCloud>,
    depth: &'a Option<pb::DepthImage>,
    parent: &str,
    max_points: usize,
) -> Result<Validated<'a>, Status> {
    match (cloud, depth) {
        (Some(_), Some(_)) => Err(FieldViolation::new(
            format!("{parent}.depth"),
            "is set with cloud: send one of cloud and depth",
        )
        .into()),
        (None, Some(d)) => depth_image(d, parent, max_points).map(Validated::Depth),
        (None, None) => Err(FieldViolation::new(
            format!("{parent}.cloud"),
            "is required (or depth: a depth image with its intrinsics)",
        )
        .into()),
        (Some(_), None) => cloud_view(cloud, parent, max_points).map(Validated::Cloud),
    }
}

/// Checks a request's cloud or depth image, cheaply (before admission):
/// a depth image is not unprojected.
pub fn check(
    cloud: &Option<pb::PointCloud>,
    depth: &Option<pb::DepthImage>,
    parent: &str,
    max_points: usize,
) -> Result<(), Status> {
    validate(cloud, depth, parent, max_points).map(|_| ())
}

/// The bytes of points a request holds, its cloud's data and its depth
/// image's: what a call waiting for admission keeps in memory.
#[must_use]
pub fn held_bytes(cloud: &Option<pb::PointCloud>, depth: &Option<pb::DepthImage>) -> usize {
    let cloud = cloud.as_ref().map_or(0, |c| c.data.len());
    let depth = depth.as_ref().map_or(0, |d| d.data.len());
    cloud.saturating_add(depth)
}

/// A request's points: its cloud as sent, or its depth image unprojected.
pub fn points<'a>(
    cloud: &'a Option<pb::PointCloud>,
    depth: &'a Option<pb::DepthImage>,
    parent: &str,
    max_points: usize,
) -> Result<Points<'a>, Status> {
    Ok(match validate(cloud, depth, parent, max_points)? {
        Validated::Cloud(view) => Points::Cloud(view),
        Validated::Depth(image) => Points::Depth(DepthCloud::new(&image)),
    })
}
