//! The cell's action loop (paper Fig. 5): locate → pick → place, until the
//! fixture is full, driving Locus only through [`LocusClient`].
//!
//! Simulated time, as in paper V-B: a pick costs [`PICK_S`], a place
//! [`PLACE_S`], a failed pick [`FAILED_PICK_PENALTY_S`] more, and a locate
//! its **measured wall time as the server reports it**
//! (`LocateResponse.timings.total_ms`: segmentation, estimation and
//! refinement, without the transfer of the cloud). The round trip is
//! recorded beside it. Rendering a frame is the simulated sensor and costs
//! nothing, as grabbing an image costs nothing in the paper's simulation.
//!
//! Verification (paper IV, "sample verification"): a picked detection counts
//! when its ADD to a real part in the source — the mean distance between
//! the model's points under the two poses — is below 10 % of the model's
//! diameter (ADD, not ADD-S: the rotorcap's boss makes its yaw matter).

use std::collections::HashMap;
use std::fmt;
use std::sync::Arc;
use std::time::Instant;

use locus_client::{LocusClient, isometry_from_pose, pb, pose_from_isometry};
use nalgebra::{Isometry3, Point3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use crate::camera::{Camera, DepthFrame, POINT_STEP, RenderOptions, render};
use crate::cell::{Fixture, upright};
use crate::rotorcap::{FLANGE_RADIUS, rotorcap_mesh};
use crate::scenario::{RefillPolicy, ScenarioCell};
use crate::scene::{ObjectId, Scene};

/// Simulated duration of a pick (s, paper V-B).
pub const PICK_S: f64 = 2.0;
/// Simulated duration of a place (s, paper V-B).
pub const PLACE_S: f64 = 2.0;
/// Extra cost of a failed pick (s, paper V-B).
pub const FAILED_PICK_PENALTY_S: f64 = 6.0;
/// A detection is a true positive when its ADD is below this fraction of the
/// model's diameter.
pub const ADD_FRACTION: f64 = 0.10;
/// Locates per iteration before the cell gives up on it (refills between).
const MAX_REFILLS_PER_ITERATION: usize = 2;

/// Why the simulation stopped.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A call to the service failed.
    #[error("{rpc} failed")]
    Rpc {
        /// The RPC.
        rpc: &'static str,
        /// The client's error.
        source: locus_client::ClientError,
    },
    /// The renderer's task died.
    #[error("render task failed: {0}")]
    Render(String),
}

fn rpc(rpc: &'static str) -> impl FnOnce(locus_client::ClientError) -> SimError {
    move |source| SimError::Rpc { rpc, source }
}

/// The two locate actions of the paper.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Mode {
    /// Locate on the whole scene (`LOCATE_MODE_FULL_SCENE`); places find
    /// free slots by vision.
    WithoutConstraints,
    /// Locate on the learned constraints' crops, falling back to the scene
    /// (`LOCATE_MODE_AUTO`); places use the learned fixture once there is
    /// one.
    WithConstraints,
}

impl Mode {
    /// Both, without first (the order of the paper's figures).
    pub const BOTH: [Mode; 2] = [Mode::WithoutConstraints, Mode::WithConstraints];

    /// The name used in CSV and plots.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Mode::WithoutConstraints => "without",
            Mode::WithConstraints => "with",
        }
    }
}

impl fmt::Display for Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Mode::WithoutConstraints => "without constraints",
            Mode::WithConstraints => "with constraints",
        })
    }
}

/// Paper Fig. 9's categories of locate time.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Category {
    /// The full scene was searched (mode FULL_SCENE, or the fallback) and
    /// the detection acted on was right.
    SceneSuccess,
    /// The full scene was searched and gave nothing to pick, or a wrong pose.
    SceneFailure,
    /// The constraint crops were searched and the detection was right.
    ConstraintSuccess,
    /// The crops were searched and gave nothing to pick, or a wrong pose.
    ConstraintFailure,
}

impl Category {
    /// All four, in the figure's order.
    pub const ALL: [Category; 4] = [
        Category::SceneSuccess,
        Category::SceneFailure,
        Category::ConstraintSuccess,
        Category::ConstraintFailure,
    ];

    /// The category of a locate that took `path`, by whether the detection
    /// acted on was right.
    #[must_use]
    pub fn of_path(path: pb::LocatePath, success: bool) -> Self {
        match (path == pb::LocatePath::Constraint, success) {
            (false, true) => Category::SceneSuccess,
            (false, false) => Category::SceneFailure,
            (true, true) => Category::ConstraintSuccess,
            (true, false) => Category::ConstraintFailure,
        }
    }

    /// The name used in CSV and plots.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Category::SceneSuccess => "scene success",
            Category::SceneFailure => "scene failure",
            Category::ConstraintSuccess => "constraint success",
            Category::ConstraintFailure => "constraint failure",
        }
    }
}

/// The wire name of a locate path, for CSV.
#[must_use]
pub fn path_name(path: pb::LocatePath) -> &'static str {
    match path {
        pb::LocatePath::Unspecified => "unspecified",
        pb::LocatePath::Constraint => "constraint",
        pb::LocatePath::Fallback => "fallback",
        pb::LocatePath::FullScene => "full_scene",
    }
}

/// One `Locate` call.
#[derive(Clone, Debug)]
pub struct LocateRecord {
    /// Repetition of the experiment, from 0.
    pub repetition: usize,
    /// The locate action.
    pub mode: Mode,
    /// Pick-and-place iteration it belongs to, from 0.
    pub iteration: usize,
    /// The path the service took.
    pub path: pb::LocatePath,
    /// Server-measured wall time (`timings.total_ms`), ms: the locate's cost.
    pub locate_ms: f64,
    /// Client-measured round trip, ms.
    pub rtt_ms: f64,
    /// `timings.segment_ms`.
    pub segment_ms: f64,
    /// `timings.estimate_ms`.
    pub estimate_ms: f64,
    /// `timings.refine_ms`.
    pub refine_ms: f64,
    /// Points in the cloud.
    pub points_in: u64,
    /// Points the estimator searched.
    pub points_searched: u64,
    /// Detections returned.
    pub detections: usize,
    /// Of them, outside the destination fixture (parts the cell may pick).
    pub pickable: usize,
    /// Detections the service dropped by its stable-pose filter.
    pub dropped_stable_pose: u32,
    /// Detections the service dropped by its blacklist.
    pub dropped_blacklist: u32,
    /// Fig. 9 category, once the pick (if any) is verified.
    pub category: Category,
}

/// How a part was placed.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum PlaceMethod {
    /// Free slots found in the camera frame.
    Vision,
    /// The service's suggestion (SuggestPlace: the learned target fixture).
    Learned,
}

/// One pick-and-place attempt (paper Fig. 8's x axis).
#[derive(Clone, Debug)]
pub struct IterationRecord {
    /// Repetition, from 0.
    pub repetition: usize,
    /// The locate action.
    pub mode: Mode,
    /// From 0.
    pub iteration: usize,
    /// Summed over the iteration's locates (server time), ms.
    pub locate_ms: f64,
    /// Summed client round trips, ms.
    pub rtt_ms: f64,
    /// Summed segmentation time, ms.
    pub segment_ms: f64,
    /// Summed pose estimation time (`estimate_ms + refine_ms`), ms.
    pub estimate_ms: f64,
    /// Points in the cloud of the locate acted on.
    pub points_in: u64,
    /// Points searched by the locate acted on.
    pub points_searched: u64,
    /// Path of the locate acted on.
    pub path: pb::LocatePath,
    /// Detections of the locate acted on.
    pub found: usize,
    /// Whether a part was picked (and then placed).
    pub success: bool,
    /// Simulated time of the whole attempt, s.
    pub pick_place_s: f64,
    /// Category of the locate acted on.
    pub category: Category,
    /// ADD of the picked detection to the nearest real part, mm.
    pub add_mm: Option<f64>,
    /// How the part was placed.
    pub place: Option<PlaceMethod>,
    /// Locates in this iteration.
    pub locates: usize,
    /// Belt refills in this iteration.
    pub refills: usize,
}

/// One fill of the fixture.
#[derive(Clone, Debug)]
pub struct RunRecord {
    /// Repetition, from 0.
    pub repetition: usize,
    /// The locate action.
    pub mode: Mode,
    /// The object type the run used.
    pub object_type: String,
    /// Every pick-and-place attempt.
    pub iterations: Vec<IterationRecord>,
    /// Every locate.
    pub locates: Vec<LocateRecord>,
    /// Whether every slot of the fixture holds a part at the end.
    pub fixture_full: bool,
    /// The constraints learned by the end.
    pub constraints: Vec<pb::Constraint>,
    /// The stable poses learned by the end.
    pub stable_poses: Vec<pb::StablePose>,
}

/// The registered model as the cell's verification sees it.
#[derive(Clone, Debug)]
pub struct ModelTruth {
    /// Points of the CAD model, object frame (m).
    pub points: Arc<Vec<Point3<f64>>>,
    /// The model's diameter (m).
    pub diameter: f64,
}

impl ModelTruth {
    /// The rotorcap: about 600 of its mesh vertices; the diameter from the
    /// service's `ModelInfo` when it reports one, else from the vertices.
    #[must_use]
    pub fn rotorcap(info: Option<&pb::ModelInfo>) -> Self {
        let mesh = rotorcap_mesh();
        let step = (mesh.vertices.len() / 600).max(1);
        let points: Vec<Point3<f64>> = mesh
            .vertices
            .iter()
            .step_by(step)
            .map(|v| v.cast::<f64>())
            .collect();
        let measured = info.map_or(0.0, |i| i.diameter);
        let diameter = if measured > 0.0 {
            measured
        } else {
            let mut d2: f64 = 0.0;
            for a in &points {
                for b in &points {
                    d2 = d2.max((a - b).norm_squared());
                }
            }
            d2.sqrt()
        };
        Self {
            points: Arc::new(points),
            diameter,
        }
    }

    /// ADD (m): the mean of ‖a·x − b·x‖ over the model points x.
    #[must_use]
    pub fn add(&self, a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
        let sum: f64 = self.points.iter().map(|x| (a * x - b * x).norm()).sum();
        sum / self.points.len().max(1) as f64
    }
}

/// Registers the rotorcap's STL under `object_type`, as any CAD file.
///
/// # Errors
/// When `RegisterModel` fails.
pub async fn register_rotorcap(
    client: &mut LocusClient,
    object_type: &str,
) -> Result<pb::ModelInfo, SimError> {
    client
        .register_model(
            object_type,
            rotorcap_mesh().to_stl_bytes(),
            pb::MeshFormat::Stl,
            pb::LengthUnit::Metres,
        )
        .await
        .map_err(rpc("RegisterModel"))
}

/// Which of a fixture's slots are free, seen in a frame (row-major).
///
/// Generic vision, knowing only the fixture's drawing (slot grid and collar
/// height): a slot is free when fewer than 10 points within 30 mm of its
/// axis stand more than 28 mm above the plate. A rotorcap's body top is
/// 32 mm above it (its boss 40 mm); an empty slot shows only the plate, the
/// 10 mm collar and, at slot (0, 0), the edge of a 40 mm box of clutter
/// standing on the table beside the plate.
#[must_use]
pub fn free_slots_by_vision(frame: &DepthFrame, fixture: &Fixture) -> Vec<bool> {
    let centres = fixture.slot_centres();
    let mut counts = vec![0_usize; centres.len()];
    let top = fixture.top_centre.z + 0.028;
    let r2 = 0.03_f64 * 0.03;
    for p in frame.world_points() {
        if p.z <= top
            || p.z > top + 0.1
            || !fixture.covers(&Point3::new(p.x, p.y, fixture.top_centre.z))
        {
            continue;
        }
        for (c, n) in centres.iter().zip(counts.iter_mut()) {
            if (p.x - c.x).powi(2) + (p.y - c.y).powi(2) < r2 {
                *n += 1;
            }
        }
    }
    counts.into_iter().map(|n| n < 10).collect()
}

/// How a frame goes to the server.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Wire {
    /// A PointCloud of 16-byte points (x, y, z, rgb).
    #[default]
    Cloud,
    /// A 16UC1 depth image in millimetres with the camera's intrinsics, 2
    /// bytes a pixel, which the server unprojects.
    Depth,
}

/// A frame as a `locus.v1.DepthImage` (16UC1, millimetres) with the
/// camera's pinhole intrinsics.
#[must_use]
pub fn depth_image(frame: &DepthFrame, k: &crate::camera::Intrinsics) -> pb::DepthImage {
    pb::DepthImage {
        height: frame.height,
        width: frame.width,
        encoding: "16UC1".into(),
        is_bigendian: false,
        step: frame.width * 2,
        data: frame
            .to_depth_mm()
            .iter()
            .flat_map(|d| d.to_le_bytes())
            .collect(),
        intrinsics: Some(pb::CameraIntrinsics {
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
        }),
        frame_id: "camera".into(),
    }
}

/// Settings of one simulated cell.
#[derive(Clone, Debug)]
pub struct CellConfig {
    /// The scenario.
    pub scenario: crate::scenario::Scenario,
    /// Camera resolution (pixels).
    pub width: u32,
    /// Camera resolution (pixels).
    pub height: u32,
    /// Seed of the parts' placement and the sensor noise.
    pub seed: u64,
    /// Attempts before a run gives up on filling the fixture.
    pub max_iterations: usize,
    /// The depth-sensor model of the cell's camera.
    pub sensor: crate::camera::Sensor,
    /// How frames go to the server.
    pub wire: Wire,
    /// `LocateRequest.max_instances` of every locate (0: the server's 16).
    pub max_instances: u32,
}

/// A simulated cell: the scene, its ground truth, and the client.
pub struct CellSim {
    client: LocusClient,
    cell: ScenarioCell,
    scene: Scene,
    camera: Camera,
    rng: Pcg64,
    noise_seed: u64,
    sensor: crate::camera::Sensor,
    wire: Wire,
    max_instances: u32,
    frames: u64,
    /// Ground truth of the destination fixture, row-major.
    slots: Vec<Option<ObjectId>>,
    model: ModelTruth,
    object_type: String,
    mode: Mode,
    repetition: usize,
    max_iterations: usize,
}

/// A locate's record with the frame it was made on.
struct Located {
    frame: DepthFrame,
    record: LocateRecord,
    /// Detections outside the destination fixture, best first.
    pickable: Vec<Isometry3<f64>>,
}

impl CellSim {
    /// A cell after the source's first refill. `object_type` must have the
    /// rotorcap registered.
    #[must_use]
    pub fn new(
        client: LocusClient,
        config: &CellConfig,
        mode: Mode,
        repetition: usize,
        object_type: impl Into<String>,
        model: ModelTruth,
    ) -> Self {
        let cell = ScenarioCell::new(config.scenario);
        let (mut scene, _) = cell.static_scene();
        let mut rng = Pcg64::seed_from_u64(config.seed);
        for pose in cell.refill_poses(&[], &mut rng) {
            scene.add_part(pose);
        }
        let camera = cell.layout.camera_sized(config.width, config.height);
        let f = cell.layout.fixture;
        Self {
            client,
            scene,
            camera,
            rng,
            noise_seed: config.seed,
            sensor: config.sensor,
            wire: config.wire,
            max_instances: config.max_instances,
            frames: 0,
            slots: vec![None; f.rows * f.cols],
            cell,
            model,
            object_type: object_type.into(),
            mode,
            repetition,
            max_iterations: config.max_iterations,
        }
    }

    /// The scene as it is now.
    #[must_use]
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// Whether every slot of the destination fixture holds a part.
    #[must_use]
    pub fn fixture_full(&self) -> bool {
        self.slots.iter().all(Option::is_some)
    }

    /// Fills the fixture: pick-and-place attempts until it is full or
    /// `max_iterations` attempts were made; `on_iteration` sees each.
    ///
    /// # Errors
    /// When an RPC fails.
    pub async fn run(
        mut self,
        mut on_iteration: impl FnMut(&IterationRecord),
    ) -> Result<RunRecord, SimError> {
        let mut iterations = Vec::new();
        let mut locates = Vec::new();
        while !self.fixture_full() && iterations.len() < self.max_iterations {
            let (record, mut ls) = self.iteration(iterations.len()).await?;
            on_iteration(&record);
            iterations.push(record);
            locates.append(&mut ls);
        }
        let constraints = self
            .client
            .list_constraints(
                Some(&self.object_type),
                pb::ConstraintKind::Unspecified,
                false,
            )
            .await
            .map_err(rpc("ListConstraints"))?;
        let stable_poses = self
            .client
            .stable_poses(&self.object_type)
            .await
            .map_err(rpc("GetStablePoses"))?;
        Ok(RunRecord {
            repetition: self.repetition,
            mode: self.mode,
            object_type: self.object_type.clone(),
            fixture_full: self.fixture_full(),
            iterations,
            locates,
            constraints,
            stable_poses,
        })
    }

    /// Renders the camera frame of the scene as it is now (off the async
    /// threads), with a fresh noise seed.
    async fn grab(&mut self) -> Result<DepthFrame, SimError> {
        let scene = self.scene.clone();
        let camera = self.camera;
        let options = RenderOptions {
            seed: self
                .noise_seed
                .wrapping_mul(1_000_003)
                .wrapping_add(self.frames),
            sensor: self.sensor,
            ..RenderOptions::default()
        };
        self.frames += 1;
        tokio::task::spawn_blocking(move || render(&scene, &camera, &options))
            .await
            .map_err(|e| SimError::Render(e.to_string()))
    }

    /// A frame as the request's `cloud` or `depth`, by [`Wire`].
    fn wire_frame(&self, frame: &DepthFrame) -> (Option<pb::PointCloud>, Option<pb::DepthImage>) {
        match self.wire {
            Wire::Cloud => (
                Some(pb::PointCloud {
                    data: frame.to_pointcloud2_bytes(),
                    point_step: POINT_STEP as u32,
                    width: frame.width,
                    height: frame.height,
                    frame_id: "camera".into(),
                }),
                None,
            ),
            Wire::Depth => (None, Some(depth_image(frame, &self.camera.intrinsics))),
        }
    }

    async fn locate(
        &mut self,
        mode: pb::LocateMode,
        iteration: usize,
    ) -> Result<Located, SimError> {
        let frame = self.grab().await?;
        let (cloud, depth) = self.wire_frame(&frame);
        let request = pb::LocateRequest {
            object_type: self.object_type.clone(),
            cloud,
            sensor_pose: Some(pose_from_isometry(&frame.world_from_sensor)),
            mode: mode.into(),
            max_instances: self.max_instances,
            // The service drops parts already placed (target regions): the
            // cell picks what it is given.
            purpose: pb::LocatePurpose::Pick.into(),
            depth,
            resting: false,
        };
        let start = Instant::now();
        let response = self.client.locate(request).await.map_err(rpc("Locate"))?;
        let rtt_ms = start.elapsed().as_secs_f64() * 1e3;
        let timings = response.timings.unwrap_or_default();
        let pickable: Vec<Isometry3<f64>> = response
            .detections
            .iter()
            .filter_map(|d| d.pose.as_ref().and_then(isometry_from_pose))
            .collect();
        let path = response.path();
        let record = LocateRecord {
            repetition: self.repetition,
            mode: self.mode,
            iteration,
            path,
            locate_ms: if timings.total_ms > 0.0 {
                timings.total_ms
            } else {
                rtt_ms
            },
            rtt_ms,
            segment_ms: timings.segment_ms,
            estimate_ms: timings.estimate_ms,
            refine_ms: timings.refine_ms,
            points_in: response.points_in,
            points_searched: response.points_searched,
            detections: response.detections.len(),
            pickable: pickable.len(),
            dropped_stable_pose: response.dropped_stable_pose,
            dropped_blacklist: response.dropped_blacklist,
            category: Category::of_path(path, false),
        };
        Ok(Located {
            frame,
            record,
            pickable,
        })
    }

    /// Puts new parts into the source (carrying leftovers off a belt first).
    fn refill(&mut self) {
        let present = self.cell.source_parts(&self.scene);
        if self.cell.refill_clears_leftovers() {
            for (id, _) in &present {
                self.scene.remove(*id);
            }
        }
        let kept: Vec<Isometry3<f64>> = if self.cell.refill_clears_leftovers() {
            Vec::new()
        } else {
            present.iter().map(|(_, p)| *p).collect()
        };
        for pose in self.cell.refill_poses(&kept, &mut self.rng) {
            self.scene.add_part(pose);
        }
    }

    /// One pick-and-place attempt: locate (refilling when nothing is found),
    /// pick the best pickable detection, verify it, report, place.
    async fn iteration(
        &mut self,
        index: usize,
    ) -> Result<(IterationRecord, Vec<LocateRecord>), SimError> {
        let mut locates: Vec<LocateRecord> = Vec::new();
        let mut refills = 0;
        let wire_mode = match self.mode {
            Mode::WithoutConstraints => pb::LocateMode::FullScene,
            Mode::WithConstraints => pb::LocateMode::Auto,
        };
        let acted = loop {
            if self.cell.refill_policy() == RefillPolicy::WhenEmpty
                && self.cell.source_parts(&self.scene).is_empty()
            {
                self.refill();
            }
            let located = self.locate(wire_mode, index).await?;
            if !located.pickable.is_empty() {
                break Some(located);
            }
            locates.push(located.record);
            if refills >= MAX_REFILLS_PER_ITERATION {
                break None;
            }
            match self.cell.refill_policy() {
                RefillPolicy::WhenNoneFound => self.refill(),
                // The feeder's part is there but not seen (or blacklisted):
                // it ejects it and presents the next.
                RefillPolicy::WhenEmpty => {
                    for (id, _) in self.cell.source_parts(&self.scene) {
                        self.scene.remove(id);
                    }
                }
            }
            refills += 1;
        };

        let mut record = IterationRecord {
            repetition: self.repetition,
            mode: self.mode,
            iteration: index,
            locate_ms: 0.0,
            rtt_ms: 0.0,
            segment_ms: 0.0,
            estimate_ms: 0.0,
            points_in: 0,
            points_searched: 0,
            path: pb::LocatePath::Unspecified,
            found: 0,
            success: false,
            pick_place_s: 0.0,
            category: Category::SceneFailure,
            add_mm: None,
            place: None,
            locates: 0,
            refills,
        };
        let mut robot_s = 0.0;
        if let Some(located) = acted {
            let detection = located.pickable[0];
            // Sample verification against the ground truth.
            let best = self
                .cell
                .source_parts(&self.scene)
                .into_iter()
                .map(|(id, truth)| (id, self.model.add(&detection, &truth)))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            let hit = best.filter(|(_, add)| *add < ADD_FRACTION * self.model.diameter);
            record.add_mm = best.map(|(_, add)| add * 1e3);
            let mut located_record = located.record;
            located_record.category = Category::of_path(located_record.path, hit.is_some());
            record.points_in = located_record.points_in;
            record.points_searched = located_record.points_searched;
            record.path = located_record.path;
            record.found = located_record.detections;
            record.category = located_record.category;
            locates.push(located_record);
            robot_s += PICK_S;
            match hit {
                Some((id, _)) => {
                    let picked = self.scene.remove_part(id);
                    self.report(&detection, pb::Outcome::Success, pb::Action::Pick)
                        .await?;
                    let (place_s, method) = self.place(&located.frame).await?;
                    robot_s += place_s;
                    record.place = method;
                    record.success = method.is_some();
                    if method.is_none()
                        && let Some(pose) = picked
                    {
                        // No free slot seen: the robot puts the part back.
                        self.scene.add_part(pose);
                        robot_s += PLACE_S;
                    }
                }
                None => {
                    robot_s += FAILED_PICK_PENALTY_S;
                    self.report(&detection, pb::Outcome::Failure, pb::Action::Pick)
                        .await?;
                }
            }
        } else if let Some(last) = locates.last() {
            record.points_in = last.points_in;
            record.points_searched = last.points_searched;
            record.path = last.path;
            record.category = last.category;
        }
        record.locates = locates.len();
        for l in &locates {
            record.locate_ms += l.locate_ms;
            record.rtt_ms += l.rtt_ms;
            record.segment_ms += l.segment_ms;
            record.estimate_ms += l.estimate_ms + l.refine_ms;
        }
        record.pick_place_s = record.locate_ms / 1e3 + robot_s;
        Ok((record, locates))
    }

    async fn report(
        &mut self,
        pose: &Isometry3<f64>,
        outcome: pb::Outcome,
        action: pb::Action,
    ) -> Result<(), SimError> {
        let request = pb::ReportOutcomeRequest {
            object_type: self.object_type.clone(),
            pose: Some(pose_from_isometry(pose)),
            outcome: outcome.into(),
            action: action.into(),
            time: None,
            source: "locus-sim".into(),
            blacklist_radius: self.cell.blacklist_radius(),
            blacklist_ttl: None,
            // The server's default: the failed pose's orientation within 15°.
            blacklist_angle: 0.0,
        };
        self.client
            .report_outcome(request)
            .await
            .map_err(rpc("ReportOutcome"))?;
        Ok(())
    }

    /// The slot to place into. With constraints: where `SuggestPlace`
    /// says, given the frame (the next free slot of the learned target
    /// fixture); before the service knows a target fixture (NOT_FOUND), and
    /// without constraints, the first free slot (row-major) found by the
    /// cell's own vision in `frame`. Returns the slot index and how it was
    /// found, plus the time spent finding it. Ground truth only scores: a
    /// suggestion of a slot that holds a part is a wrong call, and the cell
    /// falls back to its own vision.
    async fn choose_slot(
        &mut self,
        frame: &DepthFrame,
    ) -> Result<Option<(usize, PlaceMethod, f64)>, SimError> {
        let fixture = self.cell.layout.fixture;
        let centres = fixture.slot_centres();
        if self.mode == Mode::WithConstraints {
            let start = Instant::now();
            let (cloud, depth) = self.wire_frame(frame);
            let request = pb::SuggestPlaceRequest {
                object_type: self.object_type.clone(),
                cloud,
                sensor_pose: Some(pose_from_isometry(&frame.world_from_sensor)),
                depth,
            };
            let suggested = match self.client.suggest_place(request).await {
                Ok(s) => s.pose.as_ref().and_then(isometry_from_pose),
                // No target fixture learned yet, or none free by what the
                // service knows: the cell looks itself.
                Err(locus_client::ClientError::Status(s))
                    if matches!(
                        locus_client::code_name(s.code()),
                        "NOT_FOUND" | "FAILED_PRECONDITION"
                    ) =>
                {
                    None
                }
                Err(e) => {
                    return Err(SimError::Rpc {
                        rpc: "SuggestPlace",
                        source: e,
                    });
                }
            };
            let elapsed = start.elapsed().as_secs_f64();
            let next = suggested.and_then(|p| {
                let p = Point3::from(p.translation.vector);
                centres.iter().position(|c| (c - p).norm() < 0.02)
            });
            if let Some(i) = next.filter(|&i| self.slots[i].is_none()) {
                return Ok(Some((i, PlaceMethod::Learned, elapsed)));
            }
        }
        let start = Instant::now();
        let free = free_slots_by_vision(frame, &fixture);
        let elapsed = start.elapsed().as_secs_f64();
        // Vision may call an occupied slot free (a part it cannot see); the
        // robot's place would fail there, so only truly free slots count and
        // a wrong call falls through to the next.
        Ok(free
            .iter()
            .enumerate()
            .find(|&(i, &f)| f && self.slots[i].is_none())
            .map(|(i, _)| (i, PlaceMethod::Vision, elapsed)))
    }

    /// Places the held part; returns the simulated time and how the slot
    /// was found (`None`: no free slot, the part is dropped back).
    async fn place(&mut self, frame: &DepthFrame) -> Result<(f64, Option<PlaceMethod>), SimError> {
        let Some((slot, method, search_s)) = self.choose_slot(frame).await? else {
            return Ok((0.0, None));
        };
        let f = self.cell.layout.fixture;
        let yaw = self.rng.random_range(0.0..std::f64::consts::TAU);
        let pose = upright(f.slot_centre(slot / f.cols, slot % f.cols), yaw);
        self.slots[slot] = Some(self.scene.add_part(pose));
        self.report(&pose, pb::Outcome::Success, pb::Action::Place)
            .await?;
        Ok((PLACE_S + search_s, Some(method)))
    }
}

/// Per-category sums of locate time (s), for Fig. 9.
#[must_use]
pub fn locate_seconds_by_category(locates: &[LocateRecord]) -> HashMap<Category, f64> {
    let mut sums = HashMap::new();
    for l in locates {
        *sums.entry(l.category).or_insert(0.0) += l.locate_ms / 1e3;
    }
    sums
}

/// Whether two flanges would overlap (for tests of placements).
#[must_use]
pub fn flanges_overlap(a: &Isometry3<f64>, b: &Isometry3<f64>) -> bool {
    (a.translation.vector - b.translation.vector).norm() < 2.0 * FLANGE_RADIUS
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cell::CellLayout;

    #[test]
    fn vision_sees_which_slots_are_free() {
        let layout = CellLayout::paper();
        let (mut scene, _) = layout.static_scene();
        let f = layout.fixture;
        let filled = [1, 2, 5, 11];
        for &i in &filled {
            scene.add_part(layout.slot_pose(i / f.cols, i % f.cols, 0.3 * i as f64));
        }
        for (w, h) in [(640, 480), (320, 240)] {
            let frame = render(
                &scene,
                &layout.camera_sized(w, h),
                &RenderOptions::default(),
            );
            let free = free_slots_by_vision(&frame, &f);
            for (i, free) in free.iter().enumerate() {
                assert_eq!(*free, !filled.contains(&i), "{w}x{h} slot {i}");
            }
        }
    }

    #[test]
    fn add_is_zero_on_the_truth_and_grows_with_yaw() {
        let model = ModelTruth::rotorcap(None);
        assert!(
            model.diameter > 0.09 && model.diameter < 0.11,
            "{}",
            model.diameter
        );
        let a = upright(Point3::new(0.1, 0.2, 0.8), 0.3);
        assert!(model.add(&a, &a) < 1e-12);
        let turned = upright(Point3::new(0.1, 0.2, 0.8), 0.3 + 20_f64.to_radians());
        let add = model.add(&a, &turned);
        // 20° about the axis moves a point at radius r by 2r sin 10°.
        assert!(add > 0.005 && add < 0.02, "{add}");
        let moved = upright(Point3::new(0.105, 0.2, 0.8), 0.3);
        assert!((model.add(&a, &moved) - 0.005).abs() < 1e-9);
    }
}
