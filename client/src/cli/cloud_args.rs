//! The recorded cloud (PCD or PLY) or depth image (16-bit PNG) that
//! `locus locate` and `locus segment` send, and where the sensor was.

use anyhow::Context as _;
use locus_client::pb;

use super::{UnitsArg, parse_floats};

/// A recorded cloud (or depth image) and where the sensor was.
#[derive(clap::Args)]
pub struct CloudArgs {
    /// The cloud file, sensor frame: .pcd or .ply (told apart by content).
    #[arg(long, required_unless_present = "depth", conflicts_with = "depth")]
    cloud: Option<std::path::PathBuf>,
    /// Instead of --cloud: a depth image, a 16-bit greyscale PNG in
    /// millimetres (0 = no return), sent as is (2 bytes a pixel) for the
    /// server to unproject. Needs --intrinsics.
    #[arg(long, requires = "intrinsics")]
    depth: Option<std::path::PathBuf>,
    /// The depth image's pinhole intrinsics: fx,fy,cx,cy in pixels
    /// (CameraInfo.k[0], k[4], k[2], k[5]; rectified, no distortion).
    #[arg(long, value_parser = parse_floats::<4>, requires = "depth")]
    intrinsics: Option<[f64; 4]>,
    /// world_from_sensor: x,y,z (metres) and quaternion qx,qy,qz,qw.
    #[arg(long, value_parser = parse_floats::<7>, allow_hyphen_values = true)]
    sensor_pose: [f64; 7],
    /// Units of the file's coordinates.
    #[arg(long, value_enum, default_value = "m")]
    cloud_units: UnitsArg,
}

/// A 16-bit greyscale PNG as a `16UC1` depth image (millimetres).
fn read_depth_png(
    path: &std::path::Path,
    [fx, fy, cx, cy]: [f64; 4],
) -> anyhow::Result<pb::DepthImage> {
    let file = std::fs::File::open(path)?;
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    // Keep 16-bit samples as they are (no stripping to 8 bits).
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder.read_info()?;
    let info = reader.info();
    let (width, height) = (info.width, info.height);
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Sixteen {
        anyhow::bail!(
            "{}: a depth image must be 16-bit greyscale (millimetres); this one is {:?} at {:?}",
            path.display(),
            info.color_type,
            info.bit_depth
        );
    }
    let mut data = vec![0; reader.output_buffer_size()];
    let frame = reader.next_frame(&mut data)?;
    data.truncate(frame.buffer_size());
    Ok(pb::DepthImage {
        height,
        width,
        encoding: "16UC1".into(),
        // PNG stores 16-bit samples big-endian.
        is_bigendian: true,
        step: u32::try_from(frame.line_size)?,
        data,
        intrinsics: Some(pb::CameraIntrinsics {
            fx,
            fy,
            cx,
            cy,
            distortion_model: String::new(),
            d: Vec::new(),
        }),
        frame_id: path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
    })
}

impl CloudArgs {
    /// The file's points as a wire cloud (organisation kept), or its depth
    /// image, and the pose.
    pub fn load(
        &self,
    ) -> anyhow::Result<(Option<pb::PointCloud>, Option<pb::DepthImage>, pb::Pose)> {
        let [x, y, z, qx, qy, qz, qw] = self.sensor_pose;
        // Sent as given: the server checks |q| ≈ 1 and names the field.
        let pose = pb::Pose {
            position: Some(pb::Vec3 { x, y, z }),
            orientation: Some(pb::Quaternion {
                x: qx,
                y: qy,
                z: qz,
                w: qw,
            }),
        };
        if let (Some(depth), Some(k)) = (&self.depth, self.intrinsics) {
            let image =
                read_depth_png(depth, k).with_context(|| format!("reading {}", depth.display()))?;
            return Ok((None, Some(image), pose));
        }
        let path = self
            .cloud
            .as_ref()
            .context("--cloud or --depth is required")?;
        let mut file = locus_client::cloud_file::read_cloud_file(path)
            .with_context(|| format!("reading {}", path.display()))?;
        if matches!(self.cloud_units, UnitsArg::Mm) {
            for p in &mut file.points {
                for c in p.iter_mut() {
                    *c *= 1e-3;
                }
            }
        }
        let frame = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let cloud = locus_client::point_cloud(&file.points, file.width, file.height, &frame);
        Ok((Some(cloud), None, pose))
    }
}
