//! Point pair features (Drost et al. 2010): quantisation into one dense key,
//! the model's CSR table, and voting for one scene reference point.
//!
//! For oriented points (p₁, n₁), (p₂, n₂) with d = p₂ − p₁ the feature is
//! F = (‖d‖, ∠(n₁, d), ∠(n₂, d), ∠(n₁, n₂)). With T the rigid frame that sends
//! p₁ to the origin and n₁ to +x, α = atan2(z, y) of T·p₂. A scene pair that
//! matches a model pair gives world_from_object = T_s⁻¹ · Rₓ(α_s − α_m) · T_m.

use serde::{Deserialize, Serialize};

use crate::maths::{dot, norm2, sub};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

/// Bins of α over [0, 2π) (12°).
pub(crate) const ALPHA_BINS: usize = 30;
const ALPHA_BIN: f32 = std::f32::consts::TAU / ALPHA_BINS as f32;
const LUT_SIZE: usize = 1024;
/// A model feature within this fraction of a bin edge also goes into the
/// neighbouring bin.
const SPREAD: f32 = 0.0;

/// Maps a pair feature to a dense key in `0..n_keys()`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(crate) struct Quantizer {
    pub(crate) dist_step: f32,
    pub(crate) n_dist: u32,
    pub(crate) n_angle: u32,
    /// cos(k·π/n_angle), k = 0..=n_angle, decreasing.
    edges: Vec<f32>,
    /// Angle bin guessed from the cosine, corrected against `edges`.
    lut: Vec<u8>,
}

impl Quantizer {
    pub(crate) fn new(dist_step: f32, max_dist: f32, n_angle: u32) -> Self {
        let n_dist = (max_dist / dist_step).ceil() as u32 + 1;
        let step = std::f32::consts::PI / n_angle as f32;
        let edges = (0..=n_angle).map(|k| (k as f32 * step).cos()).collect();
        let lut = (0..LUT_SIZE)
            .map(|j| {
                let c = -1.0 + (j as f32 + 0.5) * 2.0 / LUT_SIZE as f32;
                ((c.clamp(-1.0, 1.0).acos() / step) as u32).min(n_angle - 1) as u8
            })
            .collect();
        Self {
            dist_step,
            n_dist,
            n_angle,
            edges,
            lut,
        }
    }

    pub(crate) fn n_keys(&self) -> usize {
        (self.n_dist * self.n_angle * self.n_angle * self.n_angle) as usize
    }

    /// Angle bin of θ = acos(c) without calling `acos`.
    #[inline]
    pub(crate) fn angle_bin(&self, c: f32) -> u32 {
        let j = (((c + 1.0) * 0.5 * LUT_SIZE as f32) as usize).min(LUT_SIZE - 1);
        let mut b = self.lut[j] as u32;
        while b + 1 < self.n_angle && c <= self.edges[b as usize + 1] {
            b += 1;
        }
        while b > 0 && c > self.edges[b as usize] {
            b -= 1;
        }
        b
    }

    #[inline]
    fn coplanar(&self, b1: u32, b2: u32, b3: u32) -> bool {
        let b90 = self.n_angle / 2;
        b1 == b90 && b2 == b90 && b3 == 0
    }

    #[inline]
    fn pack(&self, bd: u32, b1: u32, b2: u32, b3: u32) -> u32 {
        ((bd * self.n_angle + b1) * self.n_angle + b2) * self.n_angle + b3
    }

    /// The key of a feature given by its length and three cosines; `None`
    /// when the pair is too short, too long, or coplanar.
    #[inline]
    pub(crate) fn key(&self, len: f32, c1: f32, c2: f32, c3: f32) -> Option<u32> {
        let bd = (len / self.dist_step) as u32;
        if bd >= self.n_dist || len < 0.5 * self.dist_step {
            return None;
        }
        let (b1, b2, b3) = (self.angle_bin(c1), self.angle_bin(c2), self.angle_bin(c3));
        if self.coplanar(b1, b2, b3) {
            return None;
        }
        Some(self.pack(bd, b1, b2, b3))
    }

    /// Keys of the bins a model feature is spread into: its own bin and, on
    /// each axis, the neighbour whose edge lies within a quarter bin.
    fn spread_keys(&self, len: f32, c1: f32, c2: f32, c3: f32, out: &mut Vec<u32>) {
        out.clear();
        if len < 0.5 * self.dist_step {
            return;
        }
        let astep = std::f32::consts::PI / self.n_angle as f32;
        let axis = |pos: f32, n: u32| -> ([u32; 2], usize) {
            let b = (pos as u32).min(n - 1);
            let frac = pos - b as f32;
            if frac < SPREAD && b > 0 {
                ([b, b - 1], 2)
            } else if frac > 1.0 - SPREAD && b + 1 < n {
                ([b, b + 1], 2)
            } else {
                ([b, b], 1)
            }
        };
        let (dd, nd) = axis(len / self.dist_step, self.n_dist);
        if len / self.dist_step >= self.n_dist as f32 {
            return;
        }
        let (a1, n1) = axis(c1.clamp(-1.0, 1.0).acos() / astep, self.n_angle);
        let (a2, n2) = axis(c2.clamp(-1.0, 1.0).acos() / astep, self.n_angle);
        let (a3, n3) = axis(c3.clamp(-1.0, 1.0).acos() / astep, self.n_angle);
        for &bd in &dd[..nd] {
            for &b1 in &a1[..n1] {
                for &b2 in &a2[..n2] {
                    for &b3 in &a3[..n3] {
                        if !self.coplanar(b1, b2, b3) {
                            out.push(self.pack(bd, b1, b2, b3));
                        }
                    }
                }
            }
        }
    }
}

/// The bin of an angle in (−π, π] over [0, 2π).
#[inline]
pub(crate) fn alpha_bin(a: f32) -> u32 {
    let a = if a < 0.0 {
        a + std::f32::consts::TAU
    } else {
        a
    };
    ((a * (1.0 / ALPHA_BIN)) as u32).min(ALPHA_BINS as u32 - 1)
}

/// The feature of an oriented pair: (‖d‖, cos∠(n₁,d), cos∠(n₂,d), cos∠(n₁,n₂)).
#[inline]
pub(crate) fn feature(p1: &[f32; 3], n1: &[f32; 3], p2: &[f32; 3], n2: &[f32; 3]) -> [f32; 4] {
    let d = sub(p2, p1);
    let len = norm2(&d).sqrt();
    let inv = if len > 0.0 { 1.0 / len } else { 0.0 };
    [len, dot(n1, &d) * inv, dot(n2, &d) * inv, dot(n1, n2)]
}

/// α of p₂ in the frame of (p₁, n₁), in (−π, π].
#[cfg(test)]
pub(crate) fn alpha(p1: &[f32; 3], n1: &[f32; 3], p2: &[f32; 3]) -> f32 {
    let t = frame_to_x(&Point3::from(*p1), &Vector3::from(*n1));
    let w = t * Point3::from(*p2);
    w.z.atan2(w.y)
}

/// The model's pair table in CSR layout: for each key, the entries
/// (model reference point, α_m).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(crate) struct PpfTable {
    pub(crate) quant: Quantizer,
    offsets: Vec<u32>,
    /// (model reference × ALPHA_BINS) << 5 | α_m bin.
    entries: Vec<u32>,
}

impl PpfTable {
    /// Pairs every reference point with every voting point.
    pub(crate) fn build(
        refs: &[[f32; 3]],
        ref_nrm: &[[f32; 3]],
        pts: &[[f32; 3]],
        nrm: &[[f32; 3]],
        quant: Quantizer,
        keep: impl Fn(usize, usize) -> bool,
    ) -> Self {
        let mut raw: Vec<(u32, u32)> = Vec::new();
        let mut keys = Vec::with_capacity(16);
        for (r, (pr, nr)) in refs.iter().zip(ref_nrm).enumerate() {
            let t = frame_to_x(&Point3::from(*pr), &Vector3::from(*nr));
            for (i, (pi, ni)) in pts.iter().zip(nrm).enumerate() {
                if !keep(r, i) {
                    continue;
                }
                let f = feature(pr, nr, pi, ni);
                quant.spread_keys(f[0], f[1], f[2], f[3], &mut keys);
                if keys.is_empty() {
                    continue;
                }
                let w = t * Point3::from(*pi);
                let abin = alpha_bin(w.z.atan2(w.y));
                let e = ((r * ALPHA_BINS) as u32) << 5 | abin;
                for &k in &keys {
                    raw.push((k, e));
                }
            }
        }
        let n_keys = quant.n_keys();
        let mut offsets = vec![0u32; n_keys + 1];
        for &(k, _) in &raw {
            offsets[k as usize + 1] += 1;
        }
        for i in 0..n_keys {
            offsets[i + 1] += offsets[i];
        }
        let mut fill = offsets.clone();
        let mut entries = vec![0u32; raw.len()];
        for &(k, e) in &raw {
            let slot = fill[k as usize] as usize;
            entries[slot] = e;
            fill[k as usize] += 1;
        }
        Self {
            quant,
            offsets,
            entries,
        }
    }

    pub(crate) fn entries(&self) -> usize {
        self.entries.len()
    }

    #[inline]
    fn bucket(&self, key: u32) -> &[u32] {
        let a = self.offsets[key as usize] as usize;
        let b = self.offsets[key as usize + 1] as usize;
        &self.entries[a..b]
    }
}

/// Per-thread voting scratch: accumulator, duplicate flags, touched keys.
pub(crate) struct VoteScratch {
    acc: Vec<u16>,
    flags: Vec<u32>,
    touched: Vec<u32>,
    /// Scene pairs looked up and votes cast, for statistics.
    pub(crate) pairs: u64,
    pub(crate) votes: u64,
}

thread_local! {
    /// Each thread's scratch, kept between calls: the flags are sized by the
    /// table's key space (283 kB for the rotorcap), and allocating them per
    /// rayon split cost ~20 fresh zeroed allocations per `locate`.
    static SCRATCH: std::cell::Cell<Option<VoteScratch>> = const { std::cell::Cell::new(None) };
}

impl VoteScratch {
    /// Runs `f` with this thread's scratch for `table`, reusing it when the
    /// sizes match. `vote` leaves the flags clear, and a panic inside `f`
    /// drops the scratch rather than returning stale flags to the cell.
    pub(crate) fn with<R>(
        table: &PpfTable,
        n_model_refs: usize,
        f: impl FnOnce(&mut VoteScratch) -> R,
    ) -> R {
        let mut scratch = SCRATCH
            .take()
            .filter(|s| {
                s.acc.len() == n_model_refs * ALPHA_BINS && s.flags.len() == table.quant.n_keys()
            })
            .unwrap_or_else(|| Self::new(table, n_model_refs));
        let r = f(&mut scratch);
        SCRATCH.set(Some(scratch));
        r
    }

    pub(crate) fn new(table: &PpfTable, n_model_refs: usize) -> Self {
        Self {
            acc: vec![0; n_model_refs * ALPHA_BINS],
            flags: vec![0; table.quant.n_keys()],
            touched: Vec::with_capacity(4096),
            pairs: 0,
            votes: 0,
        }
    }
}

/// A peak of one reference point's accumulator.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Peak {
    pub(crate) model_ref: u16,
    pub(crate) alpha: f32,
    pub(crate) votes: f32,
}

/// The scene side of one reference point: its frame rows for α_s.
pub(crate) struct SceneRef {
    pub(crate) p: [f32; 3],
    pub(crate) n: [f32; 3],
    row_y: [f32; 3],
    row_z: [f32; 3],
}

impl SceneRef {
    pub(crate) fn new(p: [f32; 3], n: [f32; 3]) -> Self {
        let t = frame_to_x(&Point3::from(p), &Vector3::from(n));
        let m = t.rotation.to_rotation_matrix();
        let m = m.matrix();
        Self {
            p,
            n,
            row_y: [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
            row_z: [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
        }
    }
}

/// Votes with every `pair_stride`-th scene point in `ranges` (the caller
/// restricts them to the reference's blob and neighbourhood) and returns up
/// to three peaks ≥ `peak_ratio` × the best, best first.
#[allow(clippy::too_many_arguments)]
pub(crate) fn vote(
    table: &PpfTable,
    sref: &SceneRef,
    pts: &[[f32; 3]],
    nrm: &[[f32; 3]],
    ranges: &[std::ops::Range<usize>],
    max_dist2: f32,
    pair_stride: usize,
    peak_ratio: f32,
    stable: Option<&StableRows>,
    scratch: &mut VoteScratch,
    out: &mut [Peak; 3],
) -> usize {
    let q = &table.quant;
    scratch.acc.fill(0);
    for range in ranges {
        for j in range.clone().step_by(pair_stride) {
            let d = sub(&pts[j], &sref.p);
            let l2 = norm2(&d);
            if l2 > max_dist2 {
                continue;
            }
            let len = l2.sqrt();
            let inv = 1.0 / len.max(1e-12);
            let nj = &nrm[j];
            let Some(key) = q.key(
                len,
                dot(&sref.n, &d) * inv,
                dot(nj, &d) * inv,
                dot(&sref.n, nj),
            ) else {
                continue;
            };
            let sbin = alpha_bin(dot(&sref.row_z, &d).atan2(dot(&sref.row_y, &d)));
            let flag = &mut scratch.flags[key as usize];
            let bit = 1u32 << sbin;
            if *flag & bit != 0 {
                continue;
            }
            if *flag == 0 {
                scratch.touched.push(key);
            }
            *flag |= bit;
            let bucket = table.bucket(key);
            scratch.pairs += 1;
            scratch.votes += bucket.len() as u64;
            // α = α_s − α_m, in bins: (sbin − abin) mod ALPHA_BINS.
            let shifted = sbin + ALPHA_BINS as u32;
            for &e in bucket {
                let mut b = shifted - (e & 31);
                if b >= ALPHA_BINS as u32 {
                    b -= ALPHA_BINS as u32;
                }
                let cell = &mut scratch.acc[((e >> 5) + b) as usize];
                *cell = cell.saturating_add(1);
            }
        }
    }
    for &k in &scratch.touched {
        scratch.flags[k as usize] = 0;
    }
    scratch.touched.clear();
    peaks(&scratch.acc, peak_ratio, stable, out)
}

/// The peaks of the accumulator [`vote`] left in `scratch`, read again in
/// other rows (another stable pose): one vote, several readings.
pub(crate) fn reread(
    scratch: &VoteScratch,
    peak_ratio: f32,
    stable: Option<&StableRows>,
    out: &mut [Peak; 3],
) -> usize {
    peaks(&scratch.acc, peak_ratio, stable, out)
}

/// The model reference points a scene reference can match in a known stable
/// pose. A pose R maps the model normal n_m onto the scene normal n_s, so
/// ∠(n_m, u) = ∠(n_s, R·u); with R·u within `tolerance` of the support normal
/// n, ∠(n_m, u) is within `tolerance` of ∠(n_s, n). Rows that fail this give
/// hypotheses the stable-pose test would drop, so their peaks are not taken.
pub(crate) struct StableRows<'a> {
    /// ∠(n_m, u) of each model reference point, radians.
    pub(crate) model_angles: &'a [f32],
    /// ∠(n_s, n) of the scene reference point, radians.
    pub(crate) scene_angle: f32,
    pub(crate) tolerance: f32,
}

impl StableRows<'_> {
    #[inline]
    fn allows(&self, row: usize) -> bool {
        (self.model_angles[row] - self.scene_angle).abs() <= self.tolerance
    }
}

/// Up to three local maxima of the α-smoothed accumulator, in the rows
/// `stable` allows.
fn peaks(acc: &[u16], ratio: f32, stable: Option<&StableRows>, out: &mut [Peak; 3]) -> usize {
    let n_refs = acc.len() / ALPHA_BINS;
    let mut best: [(u32, usize, usize); 3] = [(0, 0, 0); 3];
    for r in 0..n_refs {
        if stable.is_some_and(|s| !s.allows(r)) {
            continue;
        }
        let row = &acc[r * ALPHA_BINS..(r + 1) * ALPHA_BINS];
        for b in 0..ALPHA_BINS {
            let c = row[b] as u32;
            if c == 0 {
                continue;
            }
            let lo = row[(b + ALPHA_BINS - 1) % ALPHA_BINS] as u32;
            let hi = row[(b + 1) % ALPHA_BINS] as u32;
            if c < lo || c < hi {
                continue;
            }
            let s = c + lo + hi;
            if s > best[2].0 {
                best[2] = (s, r, b);
                if best[2].0 > best[1].0 {
                    best.swap(1, 2);
                    if best[1].0 > best[0].0 {
                        best.swap(0, 1);
                    }
                }
            }
        }
    }
    let max = best[0].0;
    if max == 0 {
        return 0;
    }
    let mut k = 0;
    for &(s, r, b) in &best {
        if s == 0 || (s as f32) < ratio * max as f32 {
            break;
        }
        let row = &acc[r * ALPHA_BINS..(r + 1) * ALPHA_BINS];
        let lo = row[(b + ALPHA_BINS - 1) % ALPHA_BINS] as f32;
        let c = row[b] as f32;
        let hi = row[(b + 1) % ALPHA_BINS] as f32;
        let off = (hi - lo) / (lo + c + hi);
        out[k] = Peak {
            model_ref: r as u16,
            // Bins of α_s and α_m both truncate, so bin k centres on k·w.
            alpha: (b as f32 + off) * ALPHA_BIN,
            votes: s as f32,
        };
        k += 1;
    }
    k
}

/// The rigid transform T with T·p = 0 and T·n = +x (Drost et al. 2010, Fig. 3).
pub(crate) fn frame_to_x(p: &Point3<f32>, n: &Vector3<f32>) -> Isometry3<f32> {
    let rot = UnitQuaternion::rotation_between(n, &Vector3::x()).unwrap_or_else(|| {
        // n = −x: any half turn about an axis ⟂ x.
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f32::consts::PI)
    });
    let t = -(rot * p.coords);
    Isometry3::from_parts(Translation3::from(t), rot)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion};

    #[test]
    fn frame_to_x_maps_point_and_normal() {
        let p = Point3::new(0.1, -0.2, 0.3);
        for n in [
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(-1.0, 0.0, 0.0),
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.3, -0.4, 0.5).normalize(),
        ] {
            let t = frame_to_x(&p, &n);
            assert!((t * p).coords.norm() < 1e-6);
            assert!((t * n - Vector3::x()).norm() < 1e-5);
        }
    }

    #[test]
    fn angle_bins_match_acos() {
        let q = Quantizer::new(0.005, 0.1, 15);
        for i in 0..=2000 {
            let c = -1.0 + i as f32 * 0.001;
            let expect =
                ((c.clamp(-1.0, 1.0).acos() / (std::f32::consts::PI / 15.0)) as u32).min(14);
            let got = q.angle_bin(c);
            // Agree except within float noise of an edge.
            if got != expect {
                let e = q.edges[got.max(expect) as usize];
                assert!((c - e).abs() < 1e-5, "c={c} got={got} expect={expect}");
            }
        }
    }

    /// The row test is necessary for the stable pose: every model normal
    /// under a pose whose R·u is within the tolerance of n passes it, and a
    /// pose 40° off fails it for some normals.
    #[test]
    fn stable_rows_keep_every_pose_in_the_stable_pose() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let tol = 15f32.to_radians();
        let u = Vector3::new(0.1f32, -0.2, 0.97).normalize();
        let n = Vector3::z();
        let unit = |rng: &mut rand_pcg::Pcg64| {
            Vector3::new(
                rng.random_range(-1.0f32..1.0),
                rng.random_range(-1.0f32..1.0),
                rng.random_range(-1.0f32..1.0),
            )
            .normalize()
        };
        let angle = |a: &Vector3<f32>, b: &Vector3<f32>| a.dot(b).clamp(-1.0, 1.0).acos();
        let mut failed_off_pose = 0;
        for _ in 0..2000 {
            // A rotation taking u to within `tol` of n, then any yaw about n.
            let tilt = rng.random_range(0.0..0.98 * tol);
            let target = UnitQuaternion::from_axis_angle(
                &nalgebra::Unit::new_normalize(unit(&mut rng).cross(&n)),
                tilt,
            ) * n;
            let align = UnitQuaternion::rotation_between(&u, &target).expect("not opposite");
            let yaw = UnitQuaternion::from_axis_angle(
                &Vector3::z_axis(),
                rng.random_range(0.0..std::f32::consts::TAU),
            );
            let r = yaw * align;
            assert!(angle(&(r * u), &n) <= tol + 1e-4);
            let n_m = unit(&mut rng);
            let rows = StableRows {
                model_angles: &[angle(&n_m, &u)],
                scene_angle: angle(&(r * n_m), &n),
                tolerance: tol,
            };
            assert!(rows.allows(0), "tilt {tilt} n_m {n_m:?}");
            // 40° off the stable pose.
            let off = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 40f32.to_radians()) * r;
            let rows = StableRows {
                scene_angle: angle(&(off * n_m), &n),
                ..rows
            };
            failed_off_pose += usize::from(!rows.allows(0));
        }
        assert!(failed_off_pose > 200, "{failed_off_pose} of 2000");
    }

    /// The sign convention: world_from_object = T_s⁻¹ · Rₓ(α_s − α_m) · T_m.
    #[test]
    fn alpha_sign_recovers_a_known_pose() {
        let m1 = [0.01f32, 0.02, 0.0];
        let n1 = Vector3::new(0.2f32, -0.3, 0.9).normalize();
        let m2 = [0.05f32, -0.01, 0.03];
        let truth = Isometry3::from_parts(
            Translation3::new(0.4, -0.2, 0.7),
            UnitQuaternion::from_euler_angles(0.4, -1.1, 2.3),
        );
        let s1 = truth * Point3::from(m1);
        let s2 = truth * Point3::from(m2);
        let sn1 = truth * n1;
        let n1a: [f32; 3] = n1.into();
        let sn1a: [f32; 3] = sn1.into();
        let a_m = alpha(&m1, &n1a, &m2);
        let a_s = alpha(&s1.coords.into(), &sn1a, &s2.coords.into());
        let t_m = frame_to_x(&Point3::from(m1), &n1);
        let t_s = frame_to_x(&s1, &sn1);
        let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), a_s - a_m);
        let est = t_s.inverse() * Isometry3::from_parts(Translation3::identity(), rx.into()) * t_m;
        let dt = (est.translation.vector - truth.translation.vector).norm();
        let dr = est.rotation.angle_to(&truth.rotation);
        assert!(dt < 1e-5 && dr < 1e-4, "dt={dt} dr={dr}");
        // And the opposite sign would not.
        let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), a_m - a_s);
        let wrong =
            t_s.inverse() * Isometry3::from_parts(Translation3::identity(), rx.into()) * t_m;
        assert!(wrong.rotation.angle_to(&truth.rotation) > 0.1);
    }
}
