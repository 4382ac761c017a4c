//! Every length of one search, from the part and the sensor, never from one
//! camera or one part: the part's diameter D and thinnest extent, the
//! point spacing r·θ at the cloud's range and the range noise σ, both
//! measured on the cloud itself (`sensor`).
//!
//! | length | rule | why |
//! |---|---|---|
//! | voxel h | max(0.05 D, spacing) | finer than the pixels holds no more data, only empty cells |
//! | inlier | max(3σ, 0.02 D) | a point within 3σ of the model is consistent with it; a pose is never asked to be better than 2 % of D |
//! | free space | max(5σ, 0.035 D) | the camera seeing this far behind the model's surface contradicts it |
//! | support plane | min(inlier, 0.4 × thinnest extent) | a plane fit may not eat a flat part lying on it |
//! | ICP stages | max(k D, m σ) | coarse to fine, never below the noise |
//! | depth map pixel | 0.7 θ | a little finer than the sensor: a map pixel seldom mixes two points |
//! | edge slack | 0.7 θ (one map pixel) | a depth edge is blurred by a pixel or so (mixed and flying pixels, a pose a pixel off): free space seen that close to the surface is no evidence against it |
//! | flying reach | 1.5 θ (3 map pixels each way at 0.7 θ) | a pixel seen behind the model, with a quarter of the pixels round it at the model's range, one behind it, and under a quarter at its own range, is a flying pixel between the model's rim and the background, no evidence against it |

use super::PreparedModel;
use super::sensor::SensorScale;

/// Ratios and multiples of [`Scales`], documented in the module table.
const VOXEL_PER_SPACING: f32 = 1.0;
const INLIER_SIGMAS: f32 = 3.0;
const INLIER_MIN_RATIO: f32 = 0.02;
const FREE_SPACE_SIGMAS: f32 = 5.0;
const FREE_SPACE_MIN_RATIO: f32 = 0.035;
const PLANE_MAX_THICKNESS_RATIO: f32 = 0.4;
/// ICP rejection distances: (ratio of D, multiple of σ) per stage, coarse
/// then fine.
const ICP_COARSE: [(f32, f32); 2] = [(0.25, 8.0), (0.12, 4.0)];
const ICP_FINE: [(f32, f32); 2] = [(0.1, 4.0), (0.05, 2.5)];
/// The verification depth map is a little finer than the sensor, so that
/// a map pixel seldom holds two points (its minimum range would mix a
/// foreground edge into the background); its lookup fills empty pixels from
/// their 3 × 3 neighbours.
const DEPTH_PIXEL_PER_PITCH: f32 = 0.7;
const EDGE_SLACK_PER_PITCH: f32 = 0.7;
/// A flying pixel's rim and background are within the next sensor pixel,
/// diagonals too.
const FLYING_REACH_PER_PITCH: f32 = 1.5;
/// How far beyond the model's sphere ICP may look: the coarse rejection
/// distance and what the pose may still move.
const ICP_MARGIN_RATIO: f32 = 0.3;

/// The lengths of one search (metres).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Scales {
    pub(crate) voxel: f32,
    /// Range noise σ of the cloud's surfaces.
    pub(crate) noise: f32,
    pub(crate) inlier: f32,
    pub(crate) free_space: f32,
    pub(crate) plane_distance: f32,
    pub(crate) icp_coarse: [f32; 2],
    pub(crate) icp_fine: [f32; 2],
    pub(crate) icp_margin: f32,
    /// Angular pixel of the verification depth map, radians.
    pub(crate) depth_pixel: f32,
    /// How far round a depth-map pixel a surface may be and still count
    /// as there, radians.
    pub(crate) edge_slack: f32,
    /// How far round a pixel seen behind the model a flying pixel's rim and
    /// background are looked for (radians).
    pub(crate) flying_reach: f32,
    /// The sensor's pitch (radians) and the range the noise was measured
    /// at (metres).
    pub(crate) pixel_angle: f32,
    pub(crate) median_range: f32,
}

impl Scales {
    /// Every length of a search for `model` in a cloud from `sensor`.
    pub(crate) fn new(model: &PreparedModel, sensor: &SensorScale) -> Self {
        Self::with_noise(model, sensor, sensor.noise)
    }

    /// The lengths for a hypothesis at range `r`: structured-light and
    /// stereo noise grows with the square of the range, and the noise was
    /// measured about the cloud's median range, which a far background
    /// (a floor) pulls beyond the parts.
    pub(crate) fn at_range(&self, model: &PreparedModel, r: f32) -> Self {
        let k = (r / self.median_range.max(1e-3)).powi(2).clamp(0.25, 1.5);
        if !k.is_finite() {
            return *self;
        }
        let mut s = Self::with_noise_parts(
            model,
            self.pixel_angle,
            self.median_range,
            self.voxel,
            self.noise * k,
        );
        s.voxel = self.voxel;
        s
    }

    fn with_noise(model: &PreparedModel, sensor: &SensorScale, noise: f32) -> Self {
        let voxel = model
            .step
            .max(VOXEL_PER_SPACING * sensor.spacing_at(sensor.median_range));
        Self::with_noise_parts(model, sensor.pixel_angle, sensor.median_range, voxel, noise)
    }

    fn with_noise_parts(
        model: &PreparedModel,
        pixel_angle: f32,
        median_range: f32,
        voxel: f32,
        noise: f32,
    ) -> Self {
        let d = model.diameter;
        let inlier = (INLIER_SIGMAS * noise).max(INLIER_MIN_RATIO * d);
        let stage = |(ratio, sigmas): (f32, f32)| (ratio * d).max(sigmas * noise);
        Self {
            voxel,
            noise,
            inlier,
            free_space: (FREE_SPACE_SIGMAS * noise).max(FREE_SPACE_MIN_RATIO * d),
            plane_distance: inlier
                .min(PLANE_MAX_THICKNESS_RATIO * model.thinnest_extent())
                .max(1e-5),
            icp_coarse: ICP_COARSE.map(stage),
            icp_fine: ICP_FINE.map(stage),
            icp_margin: ICP_MARGIN_RATIO * d,
            depth_pixel: DEPTH_PIXEL_PER_PITCH * pixel_angle,
            edge_slack: EDGE_SLACK_PER_PITCH * pixel_angle,
            flying_reach: FLYING_REACH_PER_PITCH * pixel_angle,
            pixel_angle,
            median_range,
        }
    }
}
