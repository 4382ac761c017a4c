//! Hypotheses from flat tops (docs/pose-estimation.md, step 3). A part
//! resting on a support in one of its stable poses shows the camera above
//! it the faces of that pose that point up. When such a face is most of
//! what is seen (a plate or a washer face up, a nut on its face, a knob on
//! its stem), the point-pair vote has nothing to go on: its pairs are
//! coplanar, and coplanar pairs fix no rotation, so they are skipped. The
//! face's outline pins it instead: the tilt is the resting axis's, the
//! height the patch's, and the yaw and place are a 2D match of the face's
//! cells against the up-facing patch, by rotation and a few cells of shift.
//! The best placements join the blob's clusters as the resting axis's, and
//! are settled and verified as the vote's are.

use nalgebra::{Point3, Translation3, Unit, UnitQuaternion, Vector3};

use super::PreparedModel;
use super::cluster::Cluster;
use super::scene::{NO_BLOB, Scene};

/// A face or a scene patch points up when its normal is this close to the
/// support normal (degrees): a little wider than the plane search's 15°,
/// as a small top's voxel normals are noisy; the patch only seeds a height,
/// and the top is then every blob voxel at that height.
pub(super) const UP_DEG: f32 = 20.0;
/// A resting axis within this cosine of the axis of symmetry is along it.
const ALONG_COS: f32 = 0.985;
/// Heights within this fraction of a cell are one face.
const FACE_BAND_CELLS: f64 = 0.25;
/// A face smaller than this many cells, or than this share of the resting
/// pose's largest face, is a ledge its outline cannot pin.
pub(super) const MIN_FACE_CELLS: usize = 8;
const MIN_FACE_SHARE: f64 = 0.15;
/// An up-facing patch of fewer voxels than this seeds no flat top.
pub(super) const MIN_SEED_VOXELS: usize = 4;
/// The faces kept per resting axis, largest first.
const MAX_FACES: usize = 3;
/// A patch holding less than this share of a face's cells is too little of
/// it to place it by.
const MIN_PATCH_SHARE: f64 = 0.35;
/// A patch holds this many faces at most (a row of touching parts).
const MAX_PARTS_PER_PATCH: usize = 6;
/// A top's cells are at least this many of the sensor's pixels at its
/// range wide, the voxel grown by `CELL_GROWTH` steps up to
/// `MAX_CELL_STEPS` times.
const CELL_PIXELS: f64 = 1.5;
const CELL_GROWTH: f64 = 1.25;
const MAX_CELL_STEPS: usize = 6;
/// An empty cell of a patch with this many of its 8 neighbours set is a
/// gap between the sensor's points, not beyond the outline.
const HOLE_NEIGHBOURS: usize = 5;
/// The yaw steps of the coarse 2D match, and its refinement.
pub(super) const YAW_STEPS: usize = 36;
const FINE_YAW_DEG: f64 = 5.0;
/// Shifts searched about a chunk's centroid: ±1 cell for every yaw, ±3
/// about the best yaws.
const COARSE_SHIFT: i32 = 1;
const FINE_SHIFT: i32 = 3;
/// A placement must cover this share of the larger of face and chunk.
const MIN_MATCH: f64 = 0.5;
/// A second placement of one chunk is kept when it scores this share of
/// the best (a rectangle's outline matches turned half round too).
const RUNNER_UP: f64 = 0.85;
/// Placements kept per chunk.
const MAX_PER_CHUNK: usize = 4;
/// Faces' cells are thinned to about this many for the match.
const MAX_MATCH_CELLS: usize = 256;

/// The world-frame 2D frame of the support: its normal `n` and two
/// in-plane axes, (e1, e2, n) right-handed.
pub(super) struct Frame {
    pub(super) n: Vector3<f64>,
    pub(super) e1: Vector3<f64>,
    pub(super) e2: Vector3<f64>,
}

impl Frame {
    pub(super) fn new(n: Unit<Vector3<f64>>) -> Self {
        let n = n.into_inner();
        let helper = if n.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let e1 = (helper - n * n.dot(&helper)).normalize();
        let e2 = n.cross(&e1);
        Self { n, e1, e2 }
    }

    pub(super) fn plane(&self, p: &Vector3<f64>) -> [f64; 2] {
        [p.dot(&self.e1), p.dot(&self.e2)]
    }
}

/// One up-facing face of the part resting on one axis.
pub(super) struct Face {
    /// Object → world rotation of the resting pose at yaw 0.
    rest: UnitQuaternion<f64>,
    /// The face's height along n, rest frame (object origin at 0).
    height: f64,
    /// Its centroid in the support plane, rest frame.
    centre: [f64; 2],
    /// One point per occupied cell, about `centre`, and per cell just
    /// outside its outline (thinned alike).
    cells: Vec<[f64; 2]>,
    ring: Vec<[f64; 2]>,
    /// How many cells it covers.
    pub(super) area: usize,
    /// Its axis lies along the part's axis of symmetry: turned about it,
    /// the face is itself, and one yaw places it.
    along: bool,
}

/// The up-facing faces of the part in each resting pose about `n`.
pub(super) fn faces(
    model: &PreparedModel,
    axes: impl Iterator<Item = Unit<Vector3<f32>>>,
    frame: &Frame,
    cell: f64,
) -> Vec<Face> {
    let up_cos = f64::from(UP_DEG.to_radians().cos());
    let mut out = Vec::new();
    let symmetry = model.symmetry_axis();
    for u in axes {
        let along = symmetry.is_some_and(|s| u.dot(&s).abs() > ALONG_COS);
        let u = u.into_inner().cast::<f64>();
        let rest = UnitQuaternion::rotation_between(&u, &frame.n).unwrap_or_else(|| {
            // u = −n: half a turn about any axis across it.
            UnitQuaternion::from_axis_angle(&Unit::new_normalize(frame.e1), std::f64::consts::PI)
        });
        let mut up: Vec<(f64, [f64; 2])> = model
            .fine_pts
            .iter()
            .zip(&model.fine_nrm)
            .filter_map(|(p, m)| {
                let m = rest * Vector3::from(*m).cast::<f64>();
                (m.dot(&frame.n) > up_cos).then(|| {
                    let q = rest * Vector3::from(*p).cast::<f64>();
                    (q.dot(&frame.n), frame.plane(&q))
                })
            })
            .collect();
        up.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut axis_faces: Vec<Face> = Vec::new();
        let mut start = 0;
        for i in 1..=up.len() {
            if i < up.len() && up[i].0 - up[i - 1].0 < FACE_BAND_CELLS * cell {
                continue;
            }
            if let Some(f) = face(rest, &up[start..i], cell, along) {
                axis_faces.push(f);
            }
            start = i;
        }
        axis_faces.sort_by_key(|f| std::cmp::Reverse(f.area));
        let largest = axis_faces.first().map_or(0, |f| f.area);
        axis_faces.retain(|f| {
            f.area >= MIN_FACE_CELLS && f.area as f64 >= MIN_FACE_SHARE * largest as f64
        });
        axis_faces.truncate(MAX_FACES);
        out.extend(axis_faces);
    }
    out
}

/// A face from its points (height, plane coordinates), with one point per
/// occupied cell.
fn face(
    rest: UnitQuaternion<f64>,
    pts: &[(f64, [f64; 2])],
    cell: f64,
    along: bool,
) -> Option<Face> {
    if pts.is_empty() {
        return None;
    }
    let n = pts.len() as f64;
    let height = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let centre = [
        pts.iter().map(|p| p.1[0]).sum::<f64>() / n,
        pts.iter().map(|p| p.1[1]).sum::<f64>() / n,
    ];
    let mut keyed: Vec<((i64, i64), [f64; 2])> = pts
        .iter()
        .map(|p| {
            let a = [p.1[0] - centre[0], p.1[1] - centre[1]];
            (
                ((a[0] / cell).floor() as i64, (a[1] / cell).floor() as i64),
                a,
            )
        })
        .collect();
    keyed.sort_by_key(|k| k.0);
    keyed.dedup_by_key(|k| k.0);
    let area = keyed.len();
    let at = |(i, j): (i64, i64)| [(i as f64 + 0.5) * cell, (j as f64 + 0.5) * cell];
    let mut ring: Vec<(i64, i64)> = keyed
        .iter()
        .flat_map(|&((i, j), _)| {
            (-1..=1).flat_map(move |di| (-1..=1).map(move |dj| (i + di, j + dj)))
        })
        .filter(|c| keyed.binary_search_by_key(c, |k| k.0).is_err())
        .collect();
    ring.sort_unstable();
    ring.dedup();
    let thin = |cells: Vec<[f64; 2]>| -> Vec<[f64; 2]> {
        let stride = cells.len().div_ceil(MAX_MATCH_CELLS).max(1);
        cells.into_iter().step_by(stride).collect()
    };
    Some(Face {
        rest,
        height,
        centre,
        cells: thin(keyed.iter().map(|k| at(k.0)).collect()),
        ring: thin(ring.into_iter().map(at).collect()),
        area,
        along,
    })
}

/// One connected up-facing patch of a blob: its voxels' plane coordinates
/// and heights.
pub(super) struct Patch {
    pub(super) blob: u32,
    pub(super) plane: Vec<[f64; 2]>,
    pub(super) heights: Vec<f64>,
}

/// The flat tops of the scene's blobs: each blob's voxels within `band`
/// of the height of one of its up-facing patches. A small part's top is a
/// few voxels across, and the noise turns many of their normals away from
/// up; its height is what they share.
fn patches(scene: &Scene, frame: &Frame, band: f64) -> Vec<Patch> {
    let up_cos = UP_DEG.to_radians().cos();
    let n = frame.n.cast::<f32>();
    let mask: Vec<bool> = (0..scene.pts.len())
        .map(|v| scene.blob[v] != NO_BLOB && Vector3::from(scene.nrm[v]).dot(&n) > up_cos)
        .collect();
    let members = scene.component_members(&mask);
    let height = |v: usize| Vector3::from(scene.pts[v]).cast::<f64>().dot(&frame.n);
    // (blob, height, size) of each up-facing patch, largest first; one per
    // height band of a blob.
    let mut seeds: Vec<(u32, f64, usize)> = members
        .iter()
        .filter(|m| m.len() >= MIN_SEED_VOXELS)
        .map(|m| {
            let mut h: Vec<f64> = m.iter().map(|&v| height(v as usize)).collect();
            h.sort_by(f64::total_cmp);
            (scene.blob[m[0] as usize], h[h.len() / 2], m.len())
        })
        .collect();
    seeds.sort_by_key(|s| std::cmp::Reverse(s.2));
    let mut kept: Vec<(u32, f64, usize)> = Vec::new();
    for s in seeds {
        if !kept.iter().any(|k| k.0 == s.0 && (k.1 - s.1).abs() < band) {
            kept.push(s);
        }
    }
    // A thin part's top is nearer the support than the inlier distance where
    // the noise is large: its band stops halfway down to the support.
    let support = scene
        .support_point
        .map(|o| Vector3::from(o).cast::<f64>().dot(&frame.n));
    kept.into_iter()
        .filter_map(|(blob, h, _)| {
            let band = support.map_or(band, |s| band.min(0.5 * (h - s).abs()));
            let (mut plane, mut heights) = (Vec::new(), Vec::new());
            for &v in &scene.blobs[blob as usize] {
                let q = Vector3::from(scene.pts[v as usize]).cast::<f64>();
                let hv = q.dot(&frame.n);
                if (hv - h).abs() < band {
                    plane.push(frame.plane(&q));
                    heights.push(hv);
                }
            }
            (plane.len() >= MIN_FACE_CELLS).then_some(Patch {
                blob,
                plane,
                heights,
            })
        })
        .collect()
}

/// A patch's occupied cells, as a bitmap over its bounding box grown by a
/// margin.
struct Bitmap {
    origin: [f64; 2],
    inv_cell: f64,
    width: usize,
    height: usize,
    bits: Vec<bool>,
}

impl Bitmap {
    fn new(pts: &[[f64; 2]], cell: f64, margin: f64) -> Self {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in pts {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let origin = [lo[0] - margin, lo[1] - margin];
        let width = ((hi[0] - origin[0] + margin) / cell).ceil() as usize + 1;
        let height = ((hi[1] - origin[1] + margin) / cell).ceil() as usize + 1;
        let mut b = Self {
            origin,
            inv_cell: 1.0 / cell,
            width,
            height,
            bits: vec![false; width * height],
        };
        for p in pts {
            if let Some(i) = b.index(p[0], p[1]) {
                b.bits[i] = true;
            }
        }
        b.fill_holes();
        b
    }

    /// Sets the empty cells with at least `HOLE_NEIGHBOURS` of their 8
    /// neighbours set: where the sensor's points are sparser than the
    /// voxels, a flat top's cells are a sieve, while a cell just outside
    /// a straight outline has 3 set neighbours, and one at a corner fewer.
    fn fill_holes(&mut self) {
        let (w, h) = (self.width, self.height);
        let mut fill = Vec::new();
        for j in 1..h.saturating_sub(1) {
            for i in 1..w.saturating_sub(1) {
                if self.bits[j * w + i] {
                    continue;
                }
                let set = (-1i64..=1)
                    .flat_map(|dj| (-1i64..=1).map(move |di| (di, dj)))
                    .filter(|&(di, dj)| {
                        let (x, y) = ((i as i64 + di) as usize, (j as i64 + dj) as usize);
                        self.bits[y * w + x]
                    })
                    .count();
                if set >= HOLE_NEIGHBOURS {
                    fill.push(j * w + i);
                }
            }
        }
        for k in fill {
            self.bits[k] = true;
        }
    }

    #[inline]
    fn index(&self, x: f64, y: f64) -> Option<usize> {
        let i = ((x - self.origin[0]) * self.inv_cell).floor();
        let j = ((y - self.origin[1]) * self.inv_cell).floor();
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.width && (j as usize) < self.height)
            .then(|| j as usize * self.width + i as usize)
    }

    /// How many of the face's cells, turned by (cos, sin) and put at `at`,
    /// land on the patch.
    fn hits(&self, cells: &[[f64; 2]], (c, s): (f64, f64), at: [f64; 2]) -> usize {
        cells
            .iter()
            .filter(|a| {
                let x = at[0] + c * a[0] - s * a[1];
                let y = at[1] + s * a[0] + c * a[1];
                self.index(x, y).is_some_and(|i| self.bits[i])
            })
            .count()
    }
}

/// A chunk of a patch: its centroid and how many voxels.
type Chunk = ([f64; 2], usize);

/// `k` chunks of a patch by Lloyd's k-means from farthest-point seeds:
/// each chunk's centroid and size. A row of touching parts is one patch;
/// its chunks are about one part each.
fn chunks(pts: &[[f64; 2]], k: usize) -> Vec<Chunk> {
    let mean = |idx: &mut dyn Iterator<Item = &[f64; 2]>| {
        let (mut s, mut n) = ([0.0; 2], 0usize);
        for p in idx {
            s[0] += p[0];
            s[1] += p[1];
            n += 1;
        }
        ([s[0] / n.max(1) as f64, s[1] / n.max(1) as f64], n)
    };
    let d2 = |a: &[f64; 2], b: &[f64; 2]| (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
    let all = mean(&mut pts.iter());
    if k <= 1 {
        return vec![all];
    }
    let mut seeds = vec![all.0];
    while seeds.len() < k {
        let far = pts.iter().max_by(|a, b| {
            let da = seeds.iter().map(|s| d2(a, s)).fold(f64::INFINITY, f64::min);
            let db = seeds.iter().map(|s| d2(b, s)).fold(f64::INFINITY, f64::min);
            da.total_cmp(&db)
        });
        match far {
            Some(p) => seeds.push(*p),
            None => break,
        }
    }
    // The overall mean seeded the search for the far points only.
    seeds.remove(0);
    seeds.push(all.0);
    seeds.truncate(k);
    let mut owner = vec![0usize; pts.len()];
    let mut out = Vec::new();
    for _ in 0..10 {
        for (o, p) in owner.iter_mut().zip(pts) {
            *o = (0..seeds.len())
                .min_by(|&a, &b| d2(p, &seeds[a]).total_cmp(&d2(p, &seeds[b])))
                .unwrap_or(0);
        }
        out = (0..seeds.len())
            .map(|c| {
                mean(
                    &mut pts
                        .iter()
                        .zip(&owner)
                        .filter(|(_, o)| **o == c)
                        .map(|(p, _)| p),
                )
            })
            .collect();
        for (s, c) in seeds.iter_mut().zip(&out) {
            if c.1 > 0 {
                *s = c.0;
            }
        }
    }
    out.retain(|c| c.1 > 0);
    out
}

/// One placement of a face on a chunk: its score, yaw and 2D position.
#[derive(Clone, Copy)]
struct Placement {
    score: f64,
    yaw: f64,
    at: [f64; 2],
}

/// The best placements of `face` about a chunk's centroid: every yaw at
/// ±1 cell, then the best few yaws refined by ±`FINE_YAW_DEG` and ±3 cells.
fn place(
    face: &Face,
    map: &Bitmap,
    at: [f64; 2],
    chunk: usize,
    cell: f64,
    yaws: usize,
    min_match: f64,
) -> Vec<Placement> {
    // The share of the face on the patch (of the chunk, when that is the
    // larger), less the share of the cells round its outline that are
    // patch too: a face inside a larger flat surface is not pinned by it.
    let norm = face.area.max(chunk) as f64 * face.cells.len() as f64 / face.area as f64;
    let ring = face.ring.len().max(1) as f64;
    let search = |yaw: f64, reach: i32, best: &mut Placement| {
        let cs = (yaw.cos(), yaw.sin());
        for dx in -reach..=reach {
            for dy in -reach..=reach {
                let p = [at[0] + f64::from(dx) * cell, at[1] + f64::from(dy) * cell];
                let score = map.hits(&face.cells, cs, p) as f64 / norm
                    - map.hits(&face.ring, cs, p) as f64 / ring;
                if score > best.score {
                    *best = Placement { score, yaw, at: p };
                }
            }
        }
    };
    let step = std::f64::consts::TAU / yaws as f64;
    let mut coarse: Vec<Placement> = (0..yaws)
        .map(|k| {
            let mut best = Placement {
                score: 0.0,
                yaw: k as f64 * step,
                at,
            };
            search(k as f64 * step, COARSE_SHIFT, &mut best);
            best
        })
        .collect();
    coarse.sort_by(|a, b| b.score.total_cmp(&a.score));
    let mut kept: Vec<Placement> = Vec::new();
    for c in coarse {
        if kept.len() >= MAX_PER_CHUNK || c.score < min_match {
            break;
        }
        // One per yaw basin: a neighbour of a kept yaw is the same peak.
        let apart = |a: f64, b: f64| {
            let d = (a - b).rem_euclid(std::f64::consts::TAU);
            d.min(std::f64::consts::TAU - d)
        };
        if kept.iter().any(|k| apart(k.yaw, c.yaw) < 1.5 * step) {
            continue;
        }
        let mut best = c;
        let fine = FINE_YAW_DEG.to_radians();
        for yaw in [c.yaw - fine, c.yaw, c.yaw + fine] {
            search(yaw, FINE_SHIFT, &mut best);
        }
        if kept
            .first()
            .is_none_or(|b| best.score >= RUNNER_UP * b.score)
        {
            kept.push(best);
        }
    }
    kept
}

/// Clusters from the blobs' up-facing patches matched against the part's
/// up-facing faces in each resting axis, per blob, best match first; each
/// marked as resting on `n`. `cell` is the scene's voxel; a flat top is
/// `band` thick (the inlier distance).
#[allow(clippy::too_many_arguments)]
pub(crate) fn top_clusters(
    model: &PreparedModel,
    scene: &Scene,
    axes: impl Iterator<Item = Unit<Vector3<f32>>>,
    n: Unit<Vector3<f64>>,
    sensor: &Point3<f32>,
    pixel_angle: f32,
    voxel: f32,
    band: f32,
) -> Vec<Vec<(f64, Cluster)>> {
    let axes: Vec<Unit<Vector3<f32>>> = axes.collect();
    let tops = Tops {
        frame: Frame::new(n),
        n,
        c_obj: Vector3::from(model.centroid).cast::<f64>(),
        // Turned about its axis of symmetry a face is itself: one yaw
        // places it (36 cost a full-scene search of the paper cell 100 ms).
        yaws: if model.symmetry.is_some() {
            1
        } else {
            YAW_STEPS
        },
        to_frame: UnitQuaternion::identity(),
        up: Some(n),
        max_share: MAX_PARTS_PER_PATCH as f64 + 0.5,
        min_match: MIN_MATCH,
    };
    let mut out: Vec<Vec<(f64, Cluster)>> = vec![Vec::new(); scene.blobs.len()];
    let mut faces_by_cell = FacesByCell::new();
    let sensor = sensor.coords.cast::<f64>();
    for patch in patches(scene, &tops.frame, f64::from(band)) {
        let spacing = (patch.centroid(&tops.frame) - sensor).norm() * f64::from(pixel_angle);
        let (step, cell) = cell_for(spacing, voxel);
        let (faces, radius) = faces_by_cell.get(step, || {
            faces(model, axes.iter().copied(), &tops.frame, cell)
        });
        if faces.is_empty() {
            continue;
        }
        tops.place_on(&patch, faces, *radius, cell, &mut out[patch.blob as usize]);
    }
    for list in &mut out {
        list.sort_by(|a, b| b.0.total_cmp(&a.0));
    }
    out
}

/// Where the sensor's points are sparser than the voxels, a top's cells
/// would be a sieve: its cells are at least [`CELL_PIXELS`] pixels wide
/// (`spacing`, m, is one pixel's at the patch). The step of the voxel's
/// growth, and the cell (m).
pub(super) fn cell_for(spacing: f64, voxel: f32) -> (usize, f64) {
    let step = (0..=MAX_CELL_STEPS)
        .find(|&k| f64::from(voxel) * CELL_GROWTH.powi(k as i32) >= CELL_PIXELS * spacing)
        .unwrap_or(MAX_CELL_STEPS);
    (step, f64::from(voxel) * CELL_GROWTH.powi(step as i32))
}

/// The part's faces rasterised per cell step, made as patches ask for
/// them, with the radius their cells reach from their centres (m).
pub(super) struct FacesByCell(Vec<Option<(Vec<Face>, f64)>>);

impl FacesByCell {
    pub(super) fn new() -> Self {
        Self((0..=MAX_CELL_STEPS).map(|_| None).collect())
    }

    pub(super) fn get(
        &mut self,
        step: usize,
        make: impl FnOnce() -> Vec<Face>,
    ) -> &(Vec<Face>, f64) {
        self.0[step].get_or_insert_with(|| {
            let faces = make();
            let radius = faces
                .iter()
                .flat_map(|f| f.cells.iter())
                .map(|a| a[0].hypot(a[1]))
                .fold(0.0, f64::max);
            (faces, radius)
        })
    }
}

impl Patch {
    /// The patch's centroid (world, m).
    pub(super) fn centroid(&self, frame: &Frame) -> Vector3<f64> {
        let m = self.plane.len() as f64;
        self.plane
            .iter()
            .map(|a| a[0] * frame.e1 + a[1] * frame.e2)
            .sum::<Vector3<f64>>()
            / m
            + frame.n * (self.heights.iter().sum::<f64>() / m)
    }

    /// The median of its voxels' heights along n (m).
    fn median_height(&self) -> f64 {
        let mut sorted = self.heights.clone();
        sorted.sort_by(f64::total_cmp);
        sorted[sorted.len() / 2]
    }
}

/// What placing faces on every patch reads: the patches' frame and
/// normal `n`, the model's centroid (object frame), the yaws of the coarse
/// match, the rotation from the frame the faces were made in to the
/// patches' (the identity on the support), the normal the clusters rest
/// on, if any, and the match's bounds.
pub(super) struct Tops {
    pub(super) frame: Frame,
    pub(super) n: Unit<Vector3<f64>>,
    pub(super) c_obj: Vector3<f64>,
    pub(super) yaws: usize,
    pub(super) to_frame: UnitQuaternion<f64>,
    pub(super) up: Option<Unit<Vector3<f64>>>,
    /// A patch is matched when it holds `MIN_PATCH_SHARE` to `max_share`
    /// faces' worth of cells, and a placement kept when it scores
    /// `min_match`.
    pub(super) max_share: f64,
    pub(super) min_match: f64,
}

impl Tops {
    /// Appends to `out` the clusters of each face placed on `patch` (split
    /// into as many chunks as the face fits times in it), rasterised at
    /// `cell` (m); `radius` is the faces' reach (m).
    pub(super) fn place_on(
        &self,
        patch: &Patch,
        faces: &[Face],
        radius: f64,
        cell: f64,
        out: &mut Vec<(f64, Cluster)>,
    ) {
        let max_share = self.max_share;
        let map = Bitmap::new(
            &patch.plane,
            cell,
            radius + f64::from(FINE_SHIFT + 1) * cell,
        );
        let height = patch.median_height();
        // A flat patch straddles two voxel layers where it is not level
        // with the grid: its area is counted in cells of the plane, as the
        // faces' are, not in voxels.
        let area = map.bits.iter().filter(|&&b| b).count();
        let per_voxel = area as f64 / patch.plane.len() as f64;
        let max_parts = ((max_share - 0.5).round() as usize).clamp(1, MAX_PARTS_PER_PATCH);
        let mut split: Vec<Option<Vec<Chunk>>> = vec![None; max_parts + 1];
        for f in faces {
            let share = area as f64 / f.area as f64;
            if !(MIN_PATCH_SHARE..=max_share).contains(&share) {
                continue;
            }
            let k = (share.round() as usize).clamp(1, max_parts);
            let parts = split[k].get_or_insert_with(|| chunks(&patch.plane, k));
            for &(at, voxels) in parts.iter() {
                let size = (voxels as f64 * per_voxel).round() as usize;
                let yaws = if f.along { 1 } else { self.yaws };
                for p in place(f, &map, at, size, cell, yaws, self.min_match) {
                    out.push((p.score, self.cluster(f, &p, height)));
                }
            }
        }
    }

    /// The cluster of face `f` at placement `p` on a patch at `height`
    /// (m): the face's centroid lands at the placement, at that height.
    fn cluster(&self, f: &Face, p: &Placement, height: f64) -> Cluster {
        let frame = &self.frame;
        let yaw = UnitQuaternion::from_axis_angle(&self.n, p.yaw);
        let rot = yaw * self.to_frame * f.rest;
        let c = yaw * (f.centre[0] * frame.e1 + f.centre[1] * frame.e2);
        let t = p.at[0] * frame.e1 + p.at[1] * frame.e2 - c + (height - f.height) * frame.n;
        let pose = Translation3::from(t) * rot;
        let centre = pose * Point3::from(self.c_obj);
        Cluster {
            pose,
            votes: p.score as f32,
            centre: centre.cast::<f32>(),
            up: self.up,
        }
    }
}
