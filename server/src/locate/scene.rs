//! Scene preparation (docs/pose-estimation.md, step 1), O(N): voxelisation with
//! moments in f64, PCA normals toward the sensor, support-plane removal and
//! 26-connected blobs.

use nalgebra::{Matrix3, Point3, Vector3};
use rayon::prelude::*;

use super::SupportPlane;
use super::sampling::SplitMix64;
use super::voxel::{KEY_BITS, KeyIndex, cell_of, voxel_key};
use crate::maths::{
    RawMoments, centred_covariance, dot, norm2, smallest_eigenvector, sorted_eigen, sub,
};

/// Voxel of a block with fewer points than this gets no normal.
const MIN_BLOCK_POINTS: u32 = 5;
/// A normal within acos(this) of perpendicular to its view ray (85°) is
/// not trusted: a veil of flying pixels runs along the rays, so its normal
/// is within a few degrees of perpendicular. At 80° the walls of a part
/// seen from above (an upside-down cap's inside) were lost too.
const GRAZING_COS: f64 = 0.087;
/// Plane hypotheses per RANSAC round, each scored on a probe of voxels.
const RANSAC_HYPOTHESES: usize = 64;
const RANSAC_PROBE: usize = 1500;
/// A plane with this many minimum patches of inliers is removed whole.
const HUGE_PLANE_PATCHES: usize = 10;
/// Least-squares refits of a RANSAC plane (`Scene::remove_planes`): on
/// its inliers, then in a wide band (a support-sized plane only), and the
/// normal change (cos) under which it has settled (0.01°).
const NARROW_REFITS: usize = 2;
const PLANE_REFITS: usize = 8;
const PLANE_SETTLED_COS: f32 = 0.999_999_98;
/// Least-squares refits of the support found (`Scene::refit_support`).
const SUPPORT_REFITS: usize = 3;

/// Heights of the support histogram, metres per bin.
const SUPPORT_BIN: f32 = 0.001;
/// Fewer points than this in the band: the support is not in view, keep the
/// plane as given.
const MIN_SUPPORT_POINTS: usize = 64;

/// The support plane `plane` settled onto the data: within `band` of it, the
/// densest height (3-bin window, 1 mm bins) of `points` is the surface the
/// parts rest on. `plane` comes from the learned poses (their level and the
/// model's lowest point), which are good to a few millimetres; the surface
/// itself is the largest flat thing at about that height.
pub(crate) fn settle_support(
    points: &[[f32; 3]],
    plane: &SupportPlane,
    band: f32,
    plane_dist: f32,
) -> SupportPlane {
    if !(band.is_finite() && band > 0.0) {
        return *plane;
    }
    let bins = (2.0 * band / SUPPORT_BIN).ceil() as usize + 1;
    let o = [plane.point.x, plane.point.y, plane.point.z];
    let n: [f32; 3] = plane.normal.into_inner().into();
    let stride = (points.len() / 50_000).max(1);
    let height = |q: &[f32; 3]| dot(&sub(q, &o), &n);
    let mut hist = vec![0u32; bins];
    let mut total = 0usize;
    for q in points.iter().step_by(stride) {
        let h = height(q);
        if h.is_finite() && h.abs() <= band {
            hist[(((h + band) / SUPPORT_BIN) as usize).min(bins - 1)] += 1;
            total += 1;
        }
    }
    if total < MIN_SUPPORT_POINTS {
        return *plane;
    }
    let window = |i: usize| -> u32 { hist[i.saturating_sub(1)..(i + 2).min(bins)].iter().sum() };
    let best = (0..bins)
        .max_by_key(|&i| (window(i), std::cmp::Reverse(i)))
        .unwrap_or(0);
    // The mean height of the points of the winning window.
    let lo = best.saturating_sub(1) as f32 * SUPPORT_BIN - band - 0.5 * plane_dist;
    let hi = (best + 2) as f32 * SUPPORT_BIN - band + 0.5 * plane_dist;
    let (mut sum, mut count) = (0.0f64, 0usize);
    for q in points.iter().step_by(stride) {
        let h = height(q);
        if h >= lo && h < hi {
            sum += f64::from(h);
            count += 1;
        }
    }
    let level = if count > 0 {
        (sum / count as f64) as f32
    } else {
        0.0
    };
    SupportPlane {
        point: plane.point + plane.normal.into_inner() * level,
        normal: plane.normal,
    }
}

/// A voxelised scene.
pub(crate) struct Scene {
    pub(crate) inv_step: f32,
    /// Voxel means, world frame.
    pub(crate) pts: Vec<[f32; 3]>,
    /// Unit normals toward the sensor (zero when unknown).
    pub(crate) nrm: Vec<[f32; 3]>,
    /// Voxel keys, ascending (x, then y, then z).
    keys: Vec<u64>,
    pub(crate) index: KeyIndex,
    /// Blob of each voxel; `NO_BLOB` for plane, unknown normal or tiny blobs.
    pub(crate) blob: Vec<u32>,
    pub(crate) blobs: Vec<Vec<u32>>,
    pub(crate) planes_removed: usize,
    /// The normal (toward the sensor) of the support the parts rest on:
    /// the hinted plane, or else the removed plane of most voxels.
    pub(crate) support_normal: Option<[f32; 3]>,
    /// A point of that support.
    pub(crate) support_point: Option<[f32; 3]>,
    /// Where the cloud was seen from, world frame.
    pub(crate) sensor: Point3<f32>,
    pub(crate) voxel_ms: f64,
}

pub(crate) const NO_BLOB: u32 = u32::MAX;

/// A support plane: its normal (toward the sensor) and a point of it.
type Support = ([f32; 3], [f32; 3]);

pub(crate) struct SceneParams {
    pub(crate) step: f32,
    pub(crate) plane_dist: f32,
    pub(crate) plane_cos: f32,
    /// Connected plane patches at least this many voxels are removed.
    pub(crate) plane_min_patch: usize,
    pub(crate) max_planes: usize,
    pub(crate) min_blob: usize,
    /// Second principal standard deviation a blob needs, metres.
    pub(crate) min_blob_spread: f32,
    /// How far above the support a blob must reach, metres.
    pub(crate) min_blob_rise: f32,
    /// The part's heights on the support, one per resting axis (metres): a
    /// plane patch at one of them is the tops of parts side by side (a row
    /// of plates on a belt), kept however large.
    pub(crate) part_heights: Vec<f32>,
}

impl Scene {
    pub(crate) fn build(
        points: &[[f32; 3]],
        sensor: Point3<f32>,
        hint: Option<&SupportPlane>,
        p: &SceneParams,
    ) -> Self {
        let t0 = std::time::Instant::now();
        let inv_step = 1.0 / p.step;
        // A part rests on the hinted support: points on or below it are not
        // the part's, and dropping them here spares their voxels, normals and
        // the plane search.
        let (cut_point, cut_normal, cut) = match hint {
            Some(h) => (
                [h.point.x, h.point.y, h.point.z],
                h.normal.into_inner().into(),
                p.plane_dist,
            ),
            None => ([0.0; 3], [0.0; 3], f32::NEG_INFINITY),
        };
        let mut keyed: Vec<(u64, u32)> = points
            .par_iter()
            .enumerate()
            .filter_map(|(i, q)| {
                if !(q[0].is_finite() && q[1].is_finite() && q[2].is_finite()) {
                    return None;
                }
                if dot(&sub(q, &cut_point), &cut_normal) <= cut {
                    return None;
                }
                voxel_key(cell_of(q, inv_step)).map(|k| (k, i as u32))
            })
            .collect();
        keyed.par_sort_unstable_by_key(|e| e.0);
        let mut starts = Vec::with_capacity(keyed.len() / 4 + 1);
        for j in 0..keyed.len() {
            if j == 0 || keyed[j - 1].0 != keyed[j].0 {
                starts.push(j);
            }
        }
        starts.push(keyed.len());
        let n_vox = starts.len() - 1;
        let o = keyed
            .first()
            .map_or([0.0f64; 3], |&(_, i)| points[i as usize].map(f64::from));
        // Each voxel's raw moments relative to the scene origin O (the
        // first point): sums over a block of voxels are plain adds.
        let moments: Vec<RawMoments> = (0..n_vox)
            .into_par_iter()
            .map(|v| {
                let mut m = RawMoments::default();
                for &(_, i) in &keyed[starts[v]..starts[v + 1]] {
                    let q = points[i as usize];
                    m.add(q[0] as f64 - o[0], q[1] as f64 - o[1], q[2] as f64 - o[2]);
                }
                m
            })
            .collect();
        let mut index = KeyIndex::with_capacity(n_vox);
        for (v, &s) in starts[..n_vox].iter().enumerate() {
            index.insert(keyed[s].0, v as u32);
        }
        let origin = sensor.coords.cast::<f64>();
        let keys: Vec<u64> = starts[..n_vox].iter().map(|&s| keyed[s].0).collect();
        let normal_of = |v: usize, nb: &[u32]| -> ([f32; 3], [f32; 3]) {
            let own = moments[v].mean();
            let p = [
                (o[0] + own[0]) as f32,
                (o[1] + own[1]) as f32,
                (o[2] + own[2]) as f32,
            ];
            let mut block = RawMoments::default();
            for &j in nb {
                block.merge(&moments[j as usize]);
            }
            if block.count() < MIN_BLOCK_POINTS {
                return (p, [0.0; 3]);
            }
            let cov = block.scatter();
            let Some(mut nv) = smallest_eigenvector(&cov) else {
                return (p, [0.0; 3]);
            };
            let to_sensor = Vector3::new(
                origin.x - p[0] as f64,
                origin.y - p[1] as f64,
                origin.z - p[2] as f64,
            );
            if nv.dot(&to_sensor) < 0.0 {
                nv = -nv;
            }
            // A patch seen edge-on is the veil of flying pixels a depth edge
            // leaves between foreground and background (its points run
            // along the rays), or a surface too grazing to measure: neither
            // is the part's.
            if nv.dot(&to_sensor) < GRAZING_COS * to_sensor.norm() {
                return (p, [0.0; 3]);
            }
            (p, [nv.x as f32, nv.y as f32, nv.z as f32])
        };
        let chunk = 4096;
        let (pts, nrm): (Vec<[f32; 3]>, Vec<[f32; 3]>) = (0..n_vox.div_ceil(chunk))
            .into_par_iter()
            .flat_map_iter(|c| {
                let range = c * chunk..((c + 1) * chunk).min(n_vox);
                let mut out = Vec::with_capacity(range.len());
                let mut walk = BlockWalk::new(&keys, range.start);
                for v in range {
                    let nb = walk.neighbours(&keys, v);
                    out.push(normal_of(v, nb));
                }
                out
            })
            .unzip();
        let mut scene = Self {
            inv_step,
            pts,
            nrm,
            keys,
            index,
            blob: vec![NO_BLOB; n_vox],
            blobs: Vec::new(),
            planes_removed: 0,
            support_normal: None,
            support_point: None,
            sensor,
            voxel_ms: t0.elapsed().as_secs_f64() * 1e3,
        };
        let mut active: Vec<bool> = scene.nrm.iter().map(|n| norm2(n) > 0.5).collect();
        let (removed, support) = scene.remove_planes(&mut active, hint, p);
        // A hinted support is known; a found one is refitted on everything
        // near it.
        let support = match hint {
            Some(_) => support,
            None => support.map(|(n, o)| scene.refit_support(n, o, p.plane_dist)),
        };
        scene.planes_removed = removed;
        scene.support_normal = support.map(|s| s.0);
        scene.support_point = support.map(|s| s.1);
        scene.label_blobs(&active, p);
        scene
    }

    fn plane_inlier(&self, v: usize, point: &[f32; 3], normal: &[f32; 3], p: &SceneParams) -> bool {
        let dist = dot(&sub(&self.pts[v], point), normal).abs();
        dist < p.plane_dist
            && (dot(&self.nrm[v], normal).abs() > p.plane_cos || dist < 0.3 * p.plane_dist)
    }

    /// Removes the hinted plane, then up to `max_planes` large planar
    /// patches found by normal-aided RANSAC. Returns how many planes, and
    /// the support's normal and a point of it (the hint's, or the largest
    /// removed plane's).
    fn remove_planes(
        &self,
        active: &mut [bool],
        hint: Option<&SupportPlane>,
        p: &SceneParams,
    ) -> (usize, Option<Support>) {
        let mut removed = 0;
        let mut support: Option<(usize, [f32; 3], [f32; 3])> = None;
        if let Some(h) = hint {
            let point = [h.point.x, h.point.y, h.point.z];
            let n = h.normal.into_inner();
            let normal = [n.x, n.y, n.z];
            let mut any = false;
            for (v, a) in active.iter_mut().enumerate() {
                if *a && self.plane_inlier(v, &point, &normal, p) {
                    *a = false;
                    any = true;
                }
            }
            removed += usize::from(any);
            support = Some((usize::MAX, normal, point));
        }

        // The support-sized planes removed so far, each a support a part
        // may rest on.
        let mut rested_on: Vec<([f32; 3], [f32; 3])> = support.iter().map(|s| (s.1, s.2)).collect();
        let mut rng = SplitMix64::new(0x9a11_7ab1e);
        let mut sampleable: Vec<bool> = active.to_vec();
        if p.max_planes == 0 {
            return (removed, support.map(|s| (s.1, s.2)));
        }
        for _ in 0..p.max_planes + 2 {
            if removed >= p.max_planes + usize::from(hint.is_some()) {
                break;
            }
            let cand: Vec<u32> = (0..active.len())
                .filter(|&v| sampleable[v])
                .map(|v| v as u32)
                .collect();
            if cand.len() < p.plane_min_patch {
                break;
            }
            let probe: Vec<u32> = (0..cand.len().min(RANSAC_PROBE))
                .map(|_| cand[rng.below(cand.len())])
                .collect();
            let seeds: Vec<usize> = (0..RANSAC_HYPOTHESES)
                .map(|_| cand[rng.below(cand.len())] as usize)
                .collect();
            let best = seeds
                .par_iter()
                .map(|&s| {
                    let (point, normal) = (self.pts[s], self.nrm[s]);
                    let count = probe
                        .iter()
                        .filter(|&&v| self.plane_inlier(v as usize, &point, &normal, p))
                        .count();
                    (count, point, normal)
                })
                .max_by_key(|b| b.0)
                .unwrap_or((0, [0.0; 3], [0.0; 3]));
            // Stop when the best plane cannot hold a patch worth removing.
            if best.0 == 0 || best.0 * cand.len() < p.plane_min_patch * probe.len() {
                break;
            }
            let (_, mut point, mut normal) = best;
            // Least-squares refits: twice on the hypothesis's inliers;
            // then, for a plane as large as a support, on every voxel within
            // twice the plane distance of the last fit, until it settles.
            // Inliers of a band select themselves: a hypothesis tilted by
            // its seed's noisy normal (a degree or two) keeps only the strip
            // of a table its band crosses, and a refit on that strip alone
            // keeps the tilt. The table was then removed in strips, one
            // plane each, and a flat part lying on it swallowed by a strip
            // tilted up to its height. A smaller plane keeps the narrow
            // refit: a wide band across a belt's rails and a fixture's
            // tops tilts it instead (the paper cell's empty belt at
            // 320 × 240 gave a false cap).
            let band = 2.0 * p.plane_dist;
            for k in 0..PLANE_REFITS {
                let wide = k >= NARROW_REFITS;
                // One pass: the members of this refit and, for a wide one,
                // how many inliers the last fit has (a support's size).
                let mut inliers = 0usize;
                let mut inl: Vec<Point3<f32>> = Vec::new();
                for v in (0..active.len()).filter(|&v| active[v]) {
                    let inlier = self.plane_inlier(v, &point, &normal, p);
                    inliers += usize::from(inlier);
                    let member = if wide {
                        dot(&sub(&self.pts[v], &point), &normal).abs() < band
                    } else {
                        inlier
                    };
                    if member {
                        inl.push(Point3::from(self.pts[v]));
                    }
                }
                if (wide && inliers < HUGE_PLANE_PATCHES * p.plane_min_patch) || inl.len() < 3 {
                    break;
                }
                let (c, cov) = centred_covariance(&inl);
                let (_, vecs) = sorted_eigen(&cov);
                let mut n = vecs.column(0).into_owned().cast::<f32>();
                if n.dot(&Vector3::from(normal)) < 0.0 {
                    n = -n;
                }
                let settled = n.dot(&Vector3::from(normal)) > PLANE_SETTLED_COS;
                point = [c.x as f32, c.y as f32, c.z as f32];
                normal = n.into();
                if wide && settled {
                    break;
                }
            }
            let inliers: Vec<bool> = (0..active.len())
                .map(|v| active[v] && self.plane_inlier(v, &point, &normal, p))
                .collect();
            // A plane this large is a support: remove all of it. Smaller
            // ones lose only their large connected patches, so that the
            // coplanar tops of parts standing side by side survive.
            let count = inliers.iter().filter(|&&i| i).count();
            let whole = count >= HUGE_PLANE_PATCHES * p.plane_min_patch;
            let (labels, sizes) = if whole {
                (Vec::new(), Vec::new())
            } else {
                self.components(&inliers)
            };
            // A patch level with the parts' tops, parallel to a support,
            // is those tops. Any support-sized plane removed before may be
            // what they rest on: a belt above the floor, not only the
            // largest. A box top is not one: the clutter's many planes
            // would keep patches that happen to stand a part's height off
            // one of them.
            let under: Vec<([f32; 3], [f32; 3])> = rested_on
                .iter()
                .copied()
                .filter(|(up, _)| dot(up, &normal).abs() > p.plane_cos)
                .collect();
            let tops = if whole || under.is_empty() {
                Vec::new()
            } else {
                self.patches_at_heights(&labels, sizes.len(), &inliers, &under, p)
            };
            let mut taken = 0usize;
            for v in 0..active.len() {
                if inliers[v] {
                    sampleable[v] = false;
                    if whole
                        || (sizes[labels[v] as usize] as usize >= p.plane_min_patch
                            && !tops.get(labels[v] as usize).copied().unwrap_or(false))
                    {
                        active[v] = false;
                        taken += 1;
                    }
                }
            }
            removed += usize::from(taken > 0);
            if whole {
                rested_on.push((normal, point));
            }
            if taken > 0 && support.is_none_or(|s| taken > s.0) {
                support = Some((taken, normal, point));
            }
        }
        (removed, support.map(|s| (s.1, s.2)))
    }

    /// Which of the connected patches (`labels`, `count` of them) of the
    /// plane's `inliers` stand, on average, at one of the part's heights
    /// above one of the planes `under` (each its normal toward the sensor
    /// and a point of it), within the plane distance. A patch below a
    /// plane is not above it.
    fn patches_at_heights(
        &self,
        labels: &[u32],
        count: usize,
        inliers: &[bool],
        under: &[([f32; 3], [f32; 3])],
        p: &SceneParams,
    ) -> Vec<bool> {
        if p.part_heights.is_empty() {
            return Vec::new();
        }
        // Each patch's mean position; its height above a plane is then one
        // dot product.
        let mut sum = vec![([0.0f64; 3], 0u32); count];
        for (v, &inlier) in inliers.iter().enumerate() {
            if inlier {
                let e = &mut sum[labels[v] as usize];
                for (s, x) in e.0.iter_mut().zip(self.pts[v]) {
                    *s += f64::from(x);
                }
                e.1 += 1;
            }
        }
        sum.iter()
            .map(|&(c, n)| {
                let m = n.max(1) as f64;
                let c = c.map(|x| (x / m) as f32);
                n > 0
                    && under.iter().any(|(up, at)| {
                        let h = dot(&sub(&c, at), up);
                        p.part_heights.iter().any(|t| (h - t).abs() < p.plane_dist)
                    })
            })
            .collect()
    }

    /// The support plane least-squares fitted to every voxel within twice
    /// `band` of it, normals aside, three times over. RANSAC's refit keeps
    /// only the voxels inside the band of its own first guess, and of a
    /// noisy table only those whose noisy normals agree: a tilt of a tenth
    /// of a degree survives it, a millimetre or two across the table,
    /// which is the height of a small part's first layer.
    fn refit_support(&self, normal: [f32; 3], point: [f32; 3], band: f32) -> Support {
        let (mut n, mut o) = (normal, point);
        for _ in 0..SUPPORT_REFITS {
            let near = |v: &usize| dot(&sub(&self.pts[*v], &o), &n).abs() < 2.0 * band;
            let members: Vec<Point3<f32>> = (0..self.pts.len())
                .filter(near)
                .map(|v| Point3::from(self.pts[v]))
                .collect();
            if members.len() < 3 {
                break;
            }
            let (c, cov) = centred_covariance(&members);
            let Some(mut m) = smallest_eigenvector(&cov) else {
                break;
            };
            if m.dot(&Vector3::from(n).cast::<f64>()) < 0.0 {
                m = -m;
            }
            n = [m.x as f32, m.y as f32, m.z as f32];
            o = [c.x as f32, c.y as f32, c.z as f32];
        }
        (n, o)
    }

    /// The voxels of each 26-connected component of `mask`, ascending.
    pub(crate) fn component_members(&self, mask: &[bool]) -> Vec<Vec<u32>> {
        let (labels, sizes) = self.components(mask);
        let mut members: Vec<Vec<u32>> = sizes
            .iter()
            .map(|&s| Vec::with_capacity(s as usize))
            .collect();
        for (v, &l) in labels.iter().enumerate() {
            if l != NO_BLOB {
                members[l as usize].push(v as u32);
            }
        }
        members
    }

    /// 26-connected components of the voxels in `mask`.
    pub(crate) fn components(&self, mask: &[bool]) -> (Vec<u32>, Vec<u32>) {
        // Union-find over the masked voxels only (a plane's inliers are a
        // fraction of the scene); each joins its 26 neighbours found by a
        // monotone walk over their sorted keys (no hashing).
        let members: Vec<u32> = (0..mask.len() as u32)
            .filter(|&v| mask[v as usize])
            .collect();
        let keys: Vec<u64> = members.iter().map(|&v| self.keys[v as usize]).collect();
        let m = members.len();
        let mut parent: Vec<u32> = (0..m as u32).collect();
        fn find(parent: &mut [u32], mut x: u32) -> u32 {
            while parent[x as usize] != x {
                let p = parent[x as usize];
                parent[x as usize] = parent[p as usize];
                x = p;
            }
            x
        }
        let mut walk = BackWalk::default();
        for i in 0..m {
            for &j in walk.neighbours(&keys, i) {
                let (a, b) = (find(&mut parent, i as u32), find(&mut parent, j));
                if a != b {
                    parent[a.max(b) as usize] = a.min(b);
                }
            }
        }
        let mut labels = vec![NO_BLOB; mask.len()];
        let mut sizes: Vec<u32> = Vec::new();
        let mut root_label = vec![NO_BLOB; m];
        for (i, &v) in members.iter().enumerate() {
            let r = find(&mut parent, i as u32) as usize;
            if root_label[r] == NO_BLOB {
                root_label[r] = sizes.len() as u32;
                sizes.push(0);
            }
            labels[v as usize] = root_label[r];
            sizes[root_label[r] as usize] += 1;
        }
        (labels, sizes)
    }

    /// Blobs of at least `min_blob` voxels whose second principal spread
    /// is at least `min_blob_spread` (drops rails, edges and wires that
    /// cannot hold the model), and that rise at least `min_blob_rise` above
    /// the support: a part resting on it stands at least its thinnest
    /// extent tall, while the support's own noise, where its normals are
    /// too noisy for the plane test, leaves patches within a few σ of it.
    fn label_blobs(&mut self, active: &[bool], p: &SceneParams) {
        let (min_blob, min_spread) = (p.min_blob, p.min_blob_spread);
        let (labels, sizes) = self.components(active);
        // Each component's largest connected patch of voxels standing
        // `min_blob_rise` above the support: a blob needs one of `min_blob`
        // voxels. Hysteresis, as an edge detector's: the support's noise
        // left by the plane removal, a few σ beyond the plane distance,
        // forms components of hundreds of voxels whose highest are as high
        // as a washer's top (some tens of them, scattered one or two
        // together), while a part's top is one patch.
        let mut standing = vec![0u32; sizes.len()];
        if let (Some(n), Some(o)) = (self.support_normal, self.support_point) {
            let up: Vec<bool> = (0..active.len())
                .map(|v| active[v] && dot(&sub(&self.pts[v], &o), &n) >= p.min_blob_rise)
                .collect();
            let (patch, patch_sizes) = self.components(&up);
            for (v, &l) in labels.iter().enumerate() {
                if l != NO_BLOB && patch[v] != NO_BLOB {
                    let s = &mut standing[l as usize];
                    *s = (*s).max(patch_sizes[patch[v] as usize]);
                }
            }
        } else {
            standing.copy_from_slice(&sizes);
        }
        // Per component: Σp, Σppᵀ about the first voxel (f64).
        let mut first = vec![u32::MAX; sizes.len()];
        let mut sums = vec![(Vector3::<f64>::zeros(), Matrix3::<f64>::zeros()); sizes.len()];
        for (v, &l) in labels.iter().enumerate() {
            if l == NO_BLOB || (sizes[l as usize] as usize) < min_blob {
                continue;
            }
            let l = l as usize;
            if first[l] == u32::MAX {
                first[l] = v as u32;
            }
            let o = Vector3::from(self.pts[first[l] as usize]).cast::<f64>();
            let d = Vector3::from(self.pts[v]).cast::<f64>() - o;
            sums[l].0 += d;
            sums[l].1 += d * d.transpose();
        }
        let mut remap = vec![NO_BLOB; sizes.len()];
        for (i, &s) in sizes.iter().enumerate() {
            if (s as usize) < min_blob || (standing[i] as usize) < min_blob {
                continue;
            }
            let n = s as f64;
            let m = sums[i].0 / n;
            let cov = sums[i].1 / n - m * m.transpose();
            let (vals, _) = sorted_eigen(&cov);
            if vals[1].max(0.0).sqrt() < min_spread as f64 {
                continue;
            }
            remap[i] = self.blobs.len() as u32;
            self.blobs.push(Vec::with_capacity(s as usize));
        }
        for (v, &l) in labels.iter().enumerate() {
            if l != NO_BLOB && remap[l as usize] != NO_BLOB {
                let b = remap[l as usize];
                self.blob[v] = b;
                self.blobs[b as usize].push(v as u32);
            }
        }
    }

    /// The nearest voxel among the 8 toward `q`'s nearest voxel corner
    /// (hashed lookups; [`LocalGrid`] answers the same query from a dense
    /// array around one instance).
    #[inline]
    pub(crate) fn nearest(&self, q: &[f32; 3]) -> Option<(usize, f32)> {
        let mut best: Option<(usize, f32)> = None;
        for cell in corner_block(q, self.inv_step) {
            if let Some(j) = self.index.get_cell(cell) {
                let j = j as usize;
                let d2 = norm2(&sub(&self.pts[j], q));
                if best.is_none_or(|b| d2 < b.1) {
                    best = Some((j, d2));
                }
            }
        }
        best
    }

    /// The voxels in the axis-aligned box `lo..hi` (world, metres) in a
    /// dense array. Keys sort by x, then y, then z, so each (x, y) column of
    /// the box is one binary search and one contiguous run.
    pub(crate) fn local_grid(&self, lo: &[f32; 3], hi: &[f32; 3]) -> LocalGrid<'_> {
        let c0 = cell_of(lo, self.inv_step);
        let c1 = cell_of(hi, self.inv_step);
        let dims = [0, 1, 2].map(|a| (c1[a] - c0[a] + 1).max(0));
        let n = dims.iter().map(|&d| d as usize).product::<usize>();
        if n == 0 || n > MAX_LOCAL_CELLS {
            return LocalGrid {
                scene: self,
                lo: c0,
                dims: [0; 3],
                cells: Vec::new(),
            };
        }
        let mut cells = vec![u32::MAX; n];
        for x in 0..dims[0] {
            for y in 0..dims[1] {
                let (Some(k0), Some(k1)) = (
                    voxel_key([c0[0] + x, c0[1] + y, c0[2]]),
                    voxel_key([c0[0] + x, c0[1] + y, c1[2]]),
                ) else {
                    continue;
                };
                let base = ((x * dims[1] + y) * dims[2]) as usize;
                let mut v = self.keys.partition_point(|&k| k < k0);
                while v < self.keys.len() && self.keys[v] <= k1 {
                    let z = (self.keys[v] - k0) as usize;
                    cells[base + z] = v as u32;
                    v += 1;
                }
            }
        }
        LocalGrid {
            scene: self,
            lo: c0,
            dims,
            cells,
        }
    }
}

/// Cells of a [`LocalGrid`] at most (1 MiB of indices); a larger box falls
/// back to hashed lookups.
const MAX_LOCAL_CELLS: usize = 1 << 18;

/// The 2×2×2 voxels around the voxel corner nearest `q`: every voxel mean
/// within half a voxel of `q` is in one of them.
#[inline]
fn corner_block(q: &[f32; 3], inv_step: f32) -> impl Iterator<Item = [i32; 3]> {
    let f = [q[0] * inv_step, q[1] * inv_step, q[2] * inv_step];
    let c = [
        f[0].floor() as i32,
        f[1].floor() as i32,
        f[2].floor() as i32,
    ];
    let o = [0, 1, 2].map(|a| if f[a] - c[a] as f32 >= 0.5 { 1 } else { -1 });
    (0..8).map(move |k| {
        [
            c[0] + if k & 4 != 0 { o[0] } else { 0 },
            c[1] + if k & 2 != 0 { o[1] } else { 0 },
            c[2] + if k & 1 != 0 { o[2] } else { 0 },
        ]
    })
}

/// The scene's voxels in a box around one instance, densely indexed: ICP
/// asks a few thousand nearest-voxel queries per instance, and 8 array
/// reads are several times cheaper than 8 hash probes. Queries outside the
/// box go to the scene's hash.
pub(crate) struct LocalGrid<'a> {
    pub(crate) scene: &'a Scene,
    lo: [i32; 3],
    dims: [i32; 3],
    cells: Vec<u32>,
}

impl LocalGrid<'_> {
    /// [`Scene::nearest`], from the dense box: the 2×2×2 block's bounds are
    /// checked once and its 8 cells read at fixed offsets, in
    /// [`corner_block`]'s order (ties go to the same voxel).
    #[inline]
    pub(crate) fn nearest(&self, q: &[f32; 3]) -> Option<(usize, f32)> {
        let s = self.scene;
        let f = [q[0] * s.inv_step, q[1] * s.inv_step, q[2] * s.inv_step];
        let c = [
            f[0].floor() as i32,
            f[1].floor() as i32,
            f[2].floor() as i32,
        ];
        let o = [0, 1, 2].map(|a| if f[a] - c[a] as f32 >= 0.5 { 1 } else { -1 });
        let r = [0, 1, 2].map(|a| c[a] - self.lo[a]);
        if (0..3).any(|a| r[a].min(r[a] + o[a]) < 0 || r[a].max(r[a] + o[a]) >= self.dims[a]) {
            return s.nearest(q);
        }
        let base = (r[0] * self.dims[1] + r[1]) * self.dims[2] + r[2];
        let step = [
            o[0] * self.dims[1] * self.dims[2],
            o[1] * self.dims[2],
            o[2],
        ];
        let mut best: Option<(usize, f32)> = None;
        for k in 0..8 {
            let at = base
                + if k & 4 != 0 { step[0] } else { 0 }
                + if k & 2 != 0 { step[1] } else { 0 }
                + if k & 1 != 0 { step[2] } else { 0 };
            let j = self.cells[at as usize];
            if j != u32::MAX {
                let j = j as usize;
                let d2 = norm2(&sub(&s.pts[j], q));
                if best.is_none_or(|b| d2 < b.1) {
                    best = Some((j, d2));
                }
            }
        }
        best
    }

    /// The nearest voxel within `reach` (metres) of `q`, at most
    /// [`MAX_REACH_CELLS`] voxels away: the 2×2×2 block round `q` when it
    /// holds one within half a voxel (every query of a converged pose),
    /// else the cube of cells round `q`. ICP's coarse stages start a few
    /// voxels off, where the block alone finds nothing to pull toward.
    #[inline]
    pub(crate) fn nearest_within(&self, q: &[f32; 3], reach: f32) -> Option<(usize, f32)> {
        let s = self.scene;
        let step = 1.0 / s.inv_step;
        let near = self.nearest(q);
        if near.is_some_and(|(_, d2)| d2 <= 0.25 * step * step) {
            return near;
        }
        let k = ((reach * s.inv_step).ceil() as i32).clamp(1, MAX_REACH_CELLS);
        let c = cell_of(q, s.inv_step);
        let r = [0, 1, 2].map(|a| c[a] - self.lo[a]);
        if (0..3).any(|a| r[a] - k < 0 || r[a] + k >= self.dims[a]) {
            return near;
        }
        // Shell by shell: a voxel mean in shell s + 1 (Chebyshev distance
        // in cells) is at least s voxels from q, so the search ends once
        // the best is nearer than that.
        let mut best = near;
        for shell in 1..=k {
            for x in r[0] - shell..=r[0] + shell {
                let edge_x = (x - r[0]).abs() == shell;
                for y in r[1] - shell..=r[1] + shell {
                    let edge_xy = edge_x || (y - r[1]).abs() == shell;
                    let base = (x * self.dims[1] + y) * self.dims[2];
                    let mut visit = |z: i32| {
                        let j = self.cells[(base + z) as usize];
                        if j != u32::MAX {
                            let j = j as usize;
                            let d2 = norm2(&sub(&s.pts[j], q));
                            if best.is_none_or(|b| d2 < b.1) {
                                best = Some((j, d2));
                            }
                        }
                    };
                    // Inside the shell's x–y edge only its two z faces
                    // (plain loops: this is ICP's inner loop).
                    if edge_xy {
                        for z in r[2] - shell..=r[2] + shell {
                            visit(z);
                        }
                    } else {
                        visit(r[2] - shell);
                        visit(r[2] + shell);
                    }
                }
            }
            let done = shell as f32 * step;
            if best.is_some_and(|(_, d2)| d2 <= done * done) {
                break;
            }
        }
        best
    }
}

/// How many voxels away [`LocalGrid::nearest_within`] looks, at most.
const MAX_REACH_CELLS: i32 = 4;

/// Blob voxels sorted into cells of edge ≥ the model diameter, for the
/// pairing radius query of voting.
pub(crate) struct CoarseGrid {
    inv_cell: f32,
    pub(crate) pts: Vec<[f32; 3]>,
    pub(crate) nrm: Vec<[f32; 3]>,
    pub(crate) blob: Vec<u32>,
    starts: Vec<u32>,
    index: KeyIndex,
}

impl CoarseGrid {
    pub(crate) fn new(scene: &Scene, cell: f32) -> Self {
        let inv_cell = 1.0 / cell;
        // Sorted by cell, then blob: a reference pairs only within its own
        // blob, and its run in each cell is two binary searches away.
        let mut keyed: Vec<(u64, u32, u32)> = scene
            .blobs
            .iter()
            .flatten()
            .filter_map(|&v| {
                voxel_key(cell_of(&scene.pts[v as usize], inv_cell))
                    .map(|k| (k, scene.blob[v as usize], v))
            })
            .collect();
        keyed.sort_unstable();
        let mut index = KeyIndex::with_capacity(keyed.len() / 8 + 8);
        let mut starts = Vec::new();
        for (j, &(k, ..)) in keyed.iter().enumerate() {
            if j == 0 || keyed[j - 1].0 != k {
                index.insert(k, starts.len() as u32);
                starts.push(j as u32);
            }
        }
        starts.push(keyed.len() as u32);
        Self {
            inv_cell,
            pts: keyed.iter().map(|&(.., v)| scene.pts[v as usize]).collect(),
            nrm: keyed.iter().map(|&(.., v)| scene.nrm[v as usize]).collect(),
            blob: keyed.iter().map(|&(_, b, _)| b).collect(),
            starts,
            index,
        }
    }

    /// Ranges of blob `blob`'s voxels in the (up to 27) cells around `p`;
    /// returns how many.
    pub(crate) fn ranges(
        &self,
        p: &[f32; 3],
        blob: u32,
        out: &mut [std::ops::Range<usize>; 27],
    ) -> usize {
        let c = cell_of(p, self.inv_cell);
        let mut k = 0;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(i) = self.index.get_cell([c[0] + dx, c[1] + dy, c[2] + dz]) {
                        let (a, b) = (
                            self.starts[i as usize] as usize,
                            self.starts[i as usize + 1] as usize,
                        );
                        let cell = &self.blob[a..b];
                        let lo = a + cell.partition_point(|&l| l < blob);
                        let hi = a + cell.partition_point(|&l| l <= blob);
                        if lo < hi {
                            out[k] = lo..hi;
                            k += 1;
                        }
                    }
                }
            }
        }
        k
    }
}

/// The 13 voxels of the 3×3×3 block around each voxel that sort before it
/// (the columns dx = −1 and (0, −1), and the one below it), visited in key
/// order: each neighbouring pair once, which is all union-find needs, with 4
/// cursors instead of [`BlockWalk`]'s 9.
#[derive(Default)]
struct BackWalk {
    cursors: [usize; 4],
    buf: [u32; 13],
}

impl BackWalk {
    #[inline]
    fn neighbours(&mut self, keys: &[u64], v: usize) -> &[u32] {
        const COLUMNS: [(i64, i64); 4] = [(-1, -1), (-1, 0), (-1, 1), (0, -1)];
        let key = keys[v] as i64;
        let mut k = 0;
        for (c, &(dx, dy)) in COLUMNS.iter().enumerate() {
            let lo = key + (dx << (2 * KEY_BITS)) + (dy << KEY_BITS) - 1;
            if lo < 0 {
                continue;
            }
            let (lo, hi) = (lo as u64, (lo + 2) as u64);
            let cur = &mut self.cursors[c];
            while *cur < v && keys[*cur] < lo {
                *cur += 1;
            }
            let mut j = *cur;
            while j < v && keys[j] <= hi {
                self.buf[k] = j as u32;
                k += 1;
                j += 1;
            }
        }
        if v > 0 && keys[v - 1] + 1 == keys[v] {
            self.buf[k] = (v - 1) as u32;
            k += 1;
        }
        &self.buf[..k]
    }
}

/// The 3×3×3 block around each voxel, visited in key order: for each of the
/// nine (dx, dy) columns a cursor only moves forward, so a pass over sorted
/// voxels reads memory sequentially.
struct BlockWalk {
    cursors: [usize; 9],
    buf: [u32; 27],
}

impl BlockWalk {
    /// Key offset of column c (dx = c / 3 − 1, dy = c % 3 − 1) at dz = −1.
    #[inline]
    fn column_offset(c: usize) -> i64 {
        let (dx, dy) = ((c / 3) as i64 - 1, (c % 3) as i64 - 1);
        (dx << (2 * KEY_BITS)) + (dy << KEY_BITS) - 1
    }

    fn new(keys: &[u64], start: usize) -> Self {
        let mut cursors = [0usize; 9];
        if let Some(&key) = keys.get(start) {
            for (c, cur) in cursors.iter_mut().enumerate() {
                let lo = (key as i64 + Self::column_offset(c)).max(0) as u64;
                *cur = keys.partition_point(|&k| k < lo);
            }
        }
        Self {
            cursors,
            buf: [0; 27],
        }
    }

    /// Neighbours of voxel `v` (itself included); `v` must not decrease
    /// between calls. Keys are offsets of the packed coordinates, so a cell
    /// at the edge of the key range (±2²⁰ voxels) may miss neighbours.
    #[inline]
    fn neighbours(&mut self, keys: &[u64], v: usize) -> &[u32] {
        let key = keys[v] as i64;
        let mut k = 0;
        for c in 0..9 {
            let lo = key + Self::column_offset(c);
            if lo < 0 {
                continue;
            }
            let (lo, hi) = (lo as u64, (lo + 2) as u64);
            let cur = &mut self.cursors[c];
            while *cur < keys.len() && keys[*cur] < lo {
                *cur += 1;
            }
            let mut j = *cur;
            while j < keys.len() && keys[j] <= hi {
                self.buf[k] = j as u32;
                k += 1;
                j += 1;
            }
        }
        &self.buf[..k]
    }
}

#[cfg(test)]
mod tests {
    use std::collections::{HashMap, HashSet, VecDeque};

    use rand::{Rng, SeedableRng};

    use super::*;

    const STEP: f32 = 0.005;

    fn params() -> SceneParams {
        SceneParams {
            step: STEP,
            plane_dist: 0.003,
            plane_cos: 0.96,
            plane_min_patch: usize::MAX,
            max_planes: 0,
            min_blob: 1,
            min_blob_spread: 0.0,
            min_blob_rise: f32::NEG_INFINITY,
            part_heights: Vec::new(),
        }
    }

    /// One point at the centre of each of ~35 % of the cells of a 14³ box.
    fn sparse_scene(seed: u64) -> (Scene, Vec<[i32; 3]>) {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let mut cells = Vec::new();
        let mut pts = Vec::new();
        for x in -7..7 {
            for y in -7..7 {
                for z in -7..7 {
                    if rng.random_bool(0.35) {
                        cells.push([x, y, z]);
                        pts.push([x, y, z].map(|c| (c as f32 + 0.5) * STEP));
                    }
                }
            }
        }
        let scene = Scene::build(&pts, Point3::new(0.0, 0.0, 1.0), None, &params());
        (scene, cells)
    }

    /// Components from the 13-neighbour back walk partition the voxels as a
    /// breadth-first flood fill over all 26 neighbours does.
    #[test]
    fn components_match_a_flood_fill() {
        for seed in 0..4 {
            let (scene, _) = sparse_scene(seed);
            let mut rng = rand_pcg::Pcg64::seed_from_u64(seed + 100);
            let mask: Vec<bool> = (0..scene.pts.len()).map(|_| rng.random_bool(0.8)).collect();
            let (labels, sizes) = scene.components(&mask);
            let cell = |v: usize| cell_of(&scene.pts[v], scene.inv_step);
            let by_cell: HashMap<[i32; 3], usize> = (0..scene.pts.len())
                .filter(|&v| mask[v])
                .map(|v| (cell(v), v))
                .collect();
            let mut seen = HashSet::new();
            let mut components = 0;
            for start in (0..scene.pts.len()).filter(|&v| mask[v]) {
                if !seen.insert(start) {
                    continue;
                }
                components += 1;
                let mut members = vec![start];
                let mut queue = VecDeque::from([start]);
                while let Some(v) = queue.pop_front() {
                    let c = cell(v);
                    for d in 0..27 {
                        let n = [c[0] + d / 9 - 1, c[1] + d / 3 % 3 - 1, c[2] + d % 3 - 1];
                        if let Some(&j) = by_cell.get(&n)
                            && seen.insert(j)
                        {
                            members.push(j);
                            queue.push_back(j);
                        }
                    }
                }
                let label = labels[start];
                assert!(members.iter().all(|&j| labels[j] == label), "seed {seed}");
                assert_eq!(sizes[label as usize] as usize, members.len(), "seed {seed}");
            }
            assert_eq!(sizes.len(), components, "seed {seed}");
            assert!(
                (0..scene.pts.len()).all(|v| mask[v] || labels[v] == NO_BLOB),
                "unmasked voxels carry no label"
            );
        }
    }

    /// A level rectangle of points on a 2 mm grid, x in x0..x1, y in y0..y1.
    fn grid(x0: f32, x1: f32, y0: f32, y1: f32, z: f32, pts: &mut Vec<[f32; 3]>) {
        let (nx, ny) = (((x1 - x0) / 0.002) as usize, ((y1 - y0) / 0.002) as usize);
        for i in 0..nx {
            for j in 0..ny {
                pts.push([x0 + 0.002 * i as f32, y0 + 0.002 * j as f32, z]);
            }
        }
    }

    /// A table with two large flat patches on it, 7 and 17 mm up: the tops
    /// of a row of plates and a box's top, 600 voxels each, and one 7 mm
    /// below it (a floor seen past the table's edge). All are removed as
    /// planes except the one level with the part's height above the table,
    /// which stays to be searched.
    #[test]
    fn a_plane_patch_at_the_parts_height_is_kept() {
        let mut pts = Vec::new();
        grid(-0.3, 0.3, -0.3, 0.3, 0.0, &mut pts);
        // The camera sees no table under the tops.
        pts.retain(|p| !(p[0].abs() < 0.15 && p[1].abs() > 0.05 && p[1].abs() < 0.1));
        grid(-0.15, 0.15, 0.05, 0.1, 0.007, &mut pts);
        grid(-0.15, 0.15, -0.1, -0.05, 0.017, &mut pts);
        grid(-0.15, 0.15, 0.35, 0.4, -0.007, &mut pts);
        // Voxels left in blobs on the row's top and on the box's.
        let kept = |heights: Vec<f32>| {
            let p = SceneParams {
                plane_dist: 0.0015,
                plane_min_patch: 100,
                max_planes: 4,
                part_heights: heights,
                ..params()
            };
            let scene = Scene::build(&pts, Point3::new(0.0, 0.0, 1.0), None, &p);
            let on = |lo: f32, hi: f32| {
                (0..scene.pts.len())
                    .filter(|&v| scene.blob[v] != NO_BLOB)
                    .filter(|&v| (lo..hi).contains(&scene.pts[v][2]))
                    .count()
            };
            (on(0.005, 0.010), on(0.015, 0.020), on(-0.010, -0.005))
        };
        let (row, top, below) = kept(Vec::new());
        assert!(row < 150 && top < 150 && below < 150, "{row} {top} {below}");
        let (row, top, below) = kept(vec![0.0071]);
        assert!(row > 400 && top < 150 && below < 150, "{row} {top} {below}");
        let (row, top, below) = kept(vec![0.0165]);
        assert!(row < 150 && top > 400 && below < 150, "{row} {top} {below}");
    }

    /// A belt 30 mm above the floor, a row of plates on it (their tops one
    /// flat patch 3 mm up, 100 × 30 mm) and a box 60 mm tall with a 3 mm
    /// slab on its top. The floor is the largest plane, but the row rests
    /// on the belt: its tops stand the part's height off the belt, so they
    /// stay to be searched. The box top is no support, so the slab, as
    /// high off it, is removed with the other planes.
    #[test]
    fn a_row_on_a_belt_above_the_floor_keeps_its_tops() {
        let inside = |p: &[f32; 3], x0: f32, x1: f32, y0: f32, y1: f32| {
            (x0..x1).contains(&p[0]) && (y0..y1).contains(&p[1])
        };
        let mut pts = Vec::new();
        grid(-0.3, 0.3, -0.3, 0.3, 0.0, &mut pts);
        pts.retain(|p| !inside(p, -0.3, 0.3, -0.05, 0.05) && !inside(p, 0.1, 0.2, 0.1, 0.2));
        grid(-0.3, 0.3, -0.05, 0.05, 0.03, &mut pts);
        pts.retain(|p| !inside(p, -0.05, 0.05, -0.015, 0.015));
        grid(-0.05, 0.05, -0.015, 0.015, 0.033, &mut pts);
        grid(0.1, 0.2, 0.1, 0.2, 0.06, &mut pts);
        pts.retain(|p| !inside(p, 0.12, 0.18, 0.12, 0.18));
        grid(0.12, 0.18, 0.12, 0.18, 0.063, &mut pts);
        let p = SceneParams {
            plane_dist: 0.0015,
            plane_min_patch: 100,
            max_planes: 6,
            part_heights: vec![0.003],
            ..params()
        };
        let scene = Scene::build(&pts, Point3::new(0.0, 0.0, 1.0), None, &p);
        // Voxels (5 mm) at a height, and those of them left in blobs.
        let at = |lo: f32, hi: f32| {
            let v: Vec<usize> = (0..scene.pts.len())
                .filter(|&v| (lo..hi).contains(&scene.pts[v][2]))
                .collect();
            let kept = v.iter().filter(|&&v| scene.blob[v] != NO_BLOB).count();
            (kept, v.len())
        };
        let (row, slab) = (at(0.032, 0.034), at(0.062, 0.064));
        assert!(row.1 >= 100 && slab.1 >= 100, "row {row:?}, slab {slab:?}");
        assert!(
            row.0 * 10 >= row.1 * 9 && slab.0 * 10 <= slab.1,
            "row {row:?}, slab {slab:?} (kept, voxels)"
        );
        let n = scene.support_normal.expect("a support");
        let at = scene.support_point.expect("a support");
        assert!(
            n[2] > 0.999 && at[2].abs() < 0.001,
            "the floor is the support: {n:?} {at:?}"
        );
    }

    /// A washer, ⌀24 / ⌀13 × 2.5 mm, on a 0.4 m table seen from 0.7 m with a
    /// structured-light sensor's noise (σ 0.6 mm, about 4 σ under the
    /// washer's top; 1 mm points), nothing known of the support. The table
    /// is one plane, however its seeds' noisy normals tilt the first guess,
    /// so the washer's top survives the removal; and the table's noise left
    /// beyond the plane distance makes no blob of its own.
    #[test]
    fn a_washer_survives_a_noisy_tables_removal() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let sigma = rand_distr::Normal::new(0.0f32, 0.0006).expect("a valid σ");
        let mut noise = || rand_distr::Distribution::sample(&sigma, &mut rng);
        let centre = [0.05f32, -0.03];
        let mut pts = Vec::new();
        for i in 0..400 {
            for j in 0..400 {
                let (x, y) = (-0.2 + 0.001 * i as f32, -0.2 + 0.001 * j as f32);
                let r = ((x - centre[0]).powi(2) + (y - centre[1]).powi(2)).sqrt();
                let z = if (0.0065..0.012).contains(&r) {
                    0.0025
                } else {
                    0.0
                };
                pts.push([x, y, z + noise()]);
            }
        }
        let p = SceneParams {
            step: 0.0012,
            plane_dist: 0.001,
            plane_cos: 15f32.to_radians().cos(),
            plane_min_patch: 628,
            max_planes: 10,
            min_blob: 20,
            min_blob_spread: 0.002,
            min_blob_rise: 0.00125,
            part_heights: Vec::new(),
        };
        let scene = Scene::build(&pts, Point3::new(0.0, 0.0, 0.7), None, &p);
        let off_centre = |v: usize| {
            let q = scene.pts[v];
            ((q[0] - centre[0]).powi(2) + (q[1] - centre[1]).powi(2)).sqrt()
        };
        let top: Vec<usize> = (0..scene.pts.len())
            .filter(|&v| (0.007..0.0115).contains(&off_centre(v)) && scene.pts[v][2] > 0.0018)
            .collect();
        let kept = top.iter().filter(|&&v| scene.blob[v] != NO_BLOB).count();
        assert!(
            kept * 10 >= top.len() * 8,
            "{kept} of the washer top's {} voxels in a blob",
            top.len()
        );
        // Every blob holds some of the washer (with the noise beside it).
        let noise_blobs = scene
            .blobs
            .iter()
            .filter(|b| b.iter().all(|&v| off_centre(v as usize) > 0.015))
            .map(Vec::len)
            .collect::<Vec<_>>();
        assert!(
            noise_blobs.is_empty(),
            "blobs of the table's noise: {noise_blobs:?}"
        );
    }

    /// The dense box answers every query as the hash does, inside it, at its
    /// faces and beyond them.
    #[test]
    fn a_local_grid_answers_as_the_hash_does() {
        let (scene, _) = sparse_scene(7);
        let grid = scene.local_grid(&[-0.02, -0.015, -0.01], &[0.01, 0.02, 0.025]);
        let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
        for _ in 0..20_000 {
            let q: [f32; 3] = std::array::from_fn(|_| rng.random_range(-0.04f32..0.04));
            assert_eq!(grid.nearest(&q), scene.nearest(&q), "query {q:?}");
        }
        // A box too large to index densely still answers, from the hash.
        let huge = scene.local_grid(&[-10.0; 3], &[10.0; 3]);
        assert!(huge.cells.is_empty());
        assert_eq!(huge.nearest(&[0.001; 3]), scene.nearest(&[0.001; 3]));
    }
}
