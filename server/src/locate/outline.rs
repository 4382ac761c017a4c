//! Depth evidence along a pose's outline: a flat face is not a part.
//!
//! A part seen against what surrounds it shows a depth step all round its
//! silhouette: the table, or whatever lies behind, is farther than the
//! part's rim. A flat face matched onto a larger flat surface (a flange
//! upside down on a box top, a plate on a table) has none: just outside its
//! silhouette the surface goes on flush. When the support of a pose is one
//! plane, this is what tells the two apart; the plane itself cannot
//! (Gelfand et al. 2003: a plane leaves its two in-plane translations and the
//! rotation about its normal free). A part sunk into a larger surface (a
//! nut's top flush with a table, matched within a noisy sensor's
//! tolerance) shows the same: no step round it.
//!
//! A thin curved part's support is judged as one plane, and a plane fitted
//! through a pin's visible arc falls away from both faces of a box's convex
//! edge (which a 12 mm cylinder fits within a noisy sensor's tolerance):
//! the outline reads a step all round. So the scene's own surface is
//! continued too, in along its slope from just outside: where it runs on
//! into the part's rim, the silhouette is no edge of anything seen. This
//! is read only where the continuation above is (a pixel whose tangent
//! plane runs along its ray is skipped by both), and with `rims` as without.

use super::PreparedModel;
use super::sensor::median;
use super::verify::{DepthMap, PoseView};

/// Pixels beyond the silhouette that are looked at: the first ring is
/// skipped (mixed and flying pixels sit there), the next two are read.
const SKIP_RINGS: u8 = 1;
const READ_RINGS: u8 = 2;
/// Splat radius limit, pixels (a model point covers the pixels up to half
/// its sampling step away).
const MAX_SPLAT: i32 = 6;

/// The outline is judged in this many sectors around the silhouette's
/// centre, so that one long flush edge (a plate standing against a wall)
/// is not outvoted by the rest.
pub(crate) const SECTORS: usize = 12;
/// A sector is judged on at least this many pixels.
const MIN_SECTOR_SAMPLES: usize = 3;

/// What lies just outside a pose's silhouette, by sector.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Outline {
    /// Per sector, the median of (observed range − the part's range at the
    /// nearest silhouette pixel) over the pixels that are not in front of
    /// the part (occluders say nothing about its outline), metres: about
    /// the part's height above its surroundings there, about zero where the
    /// surface goes on flush. `None`: too few pixels to judge.
    pub(crate) steps: [Option<f32>; SECTORS],
    /// How far the part's near side (its confirmed points' 10th percentile
    /// range) stands in front of its surroundings (the median range just outside the silhouette), metres:
    /// a part in a pocket rises above the pocket's rim, a pose sunk into a
    /// surface does not.
    pub(crate) rise: f32,
    /// The median step seen through the pose's holes (pixels inside the
    /// silhouette that no model point covers, enclosed by it: a nut's bore
    /// seen from above), as `steps`; `None` with no hole in view. A true
    /// part shows what lies behind it through a hole; a nut matched onto a
    /// flat box top shows the box top, flush.
    pub(crate) hole_step: Option<f32>,
    /// Per sector, the median of (the observed surface outside, continued
    /// in to the silhouette along its own slope − the part's range there):
    /// about zero where the scene's surface runs on into the part's rim
    /// (a pin matched into a box's edge, a face onto a larger one), a
    /// step where the silhouette is an edge of the observed surface.
    pub(crate) continued: [Option<f32>; SECTORS],
    /// With a [`Continuation::Plane`]: the surface round the silhouette
    /// fitted as one plane (robustly: what most of the outline rests on),
    /// against the part's face plane.
    pub(crate) surround: Option<Surround>,
}

/// The plane the surroundings of a flat face lie in, against the face's.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Surround {
    /// How far it lies from the face plane along its normal at the
    /// silhouette's centre, metres: about the part's thickness for a flat
    /// part lying on it, about zero for a face matched onto it.
    pub(crate) offset: f32,
    /// The cosine of the angle between the two planes.
    pub(crate) tilt_cos: f32,
    /// The share of the outline's pixels within the fit's band.
    pub(crate) share: f32,
}

impl Outline {
    /// Sectors judged, and those among them flush: no step of at least
    /// `step` down to the surroundings. With `rims`, a step up counts as an
    /// edge too (short of an occluder): the rim of a pocket the part sits
    /// in, a fixture's collar or a tray's wall, ends the scene's surface
    /// where the part's silhouette ends. Only a surface going on flush says
    /// the silhouette is not an edge of anything; a sector whose surface
    /// outside, continued in along its slope, meets the rim within `step`
    /// is flush too.
    pub(crate) fn flush_sectors(&self, step: f32, rims: bool) -> (usize, usize) {
        let judged = self.steps.iter().flatten().count();
        let flush = self
            .steps
            .iter()
            .zip(&self.continued)
            .filter_map(|(s, c)| s.map(|s| (s, *c)))
            .filter(|&(s, c)| {
                (if rims { s.abs() < step } else { s < step }) || c.is_some_and(|c| c.abs() < step)
            })
            .count();
        (judged, flush)
    }
}

/// What the surface would be just outside the silhouette if it went on
/// flush (world frame).
#[derive(Clone, Copy, Debug)]
pub(crate) enum Continuation {
    /// The plane the pose's support lies in (a flat face): the surface it
    /// was matched to, continued.
    Plane { point: [f32; 3], normal: [f32; 3] },
    /// Each silhouette point's own tangent plane.
    Tangent,
}

/// The outline evidence of the model at `pv`: its visible fine points are
/// splatted into `depth`'s pixels, and each pixel just outside is compared
/// with `flush` continued along the pixel's ray, so that an oblique surface
/// going on flush reads as flush. `occluder` is how far in front of that
/// an observed range must be to count as something in front of the part.
pub(crate) fn outline(
    model: &PreparedModel,
    pv: &PoseView,
    depth: &DepthMap,
    flush: Continuation,
    occluder: f32,
) -> Option<Outline> {
    let o = depth.origin();
    // (pixel x, y, range, fine point index) of each visible fine point.
    let mut proj: Vec<(f32, f32, f32, u32)> = Vec::with_capacity(model.fine_pts.len() / 2);
    // The silhouette of what is seen of the part: its points the cloud
    // confirms. A part sunk into a surface shows only its top there, and
    // its hidden sides must not widen the outline past the flush surface.
    for i in 0..model.fine_pts.len() {
        if !pv.sees(model, i, 0.1) {
            continue;
        }
        let q = pv.world(&model.fine_pts[i]);
        if let Some((x, y, r)) = depth.project(&q)
            && depth
                .lookup(&q)
                .is_some_and(|(obs, at)| (obs - at).abs() < occluder)
        {
            proj.push((x, y, r, i as u32));
        }
    }
    if proj.is_empty() {
        return None;
    }
    let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
    let mut mean_range = 0.0f64;
    for &(x, y, r, _) in &proj {
        x0 = x0.min(x);
        y0 = y0.min(y);
        x1 = x1.max(x);
        y1 = y1.max(y);
        mean_range += f64::from(r);
    }
    let mean_range = (mean_range / proj.len() as f64) as f32;
    // Neighbouring fine points are fine_step apart: in pixels, at the
    // part's range, fine_step / (range · pixel angle).
    let (map_w, map_h) = depth.size();
    let spacing_px = model.fine_step / (mean_range * depth.pixel_angle()).max(1e-9);
    let splat = ((0.75 * spacing_px).ceil() as i32).clamp(0, MAX_SPLAT);
    let margin = splat + i32::from(SKIP_RINGS + READ_RINGS) + 1;
    let ox = x0 as i32 - margin;
    let oy = y0 as i32 - margin;
    let w = (x1 as i32 + margin - ox + 1).max(1) as usize;
    let h = (y1 as i32 + margin - oy + 1).max(1) as usize;
    if w * h > 1 << 22 {
        return None;
    }
    // Per pixel: the part's nearest range there and the fine point that
    // gives it (NONE: not the part).
    const NONE: u32 = u32::MAX;
    let mut range = vec![f32::INFINITY; w * h];
    let mut source = vec![NONE; w * h];
    // Each disc row as one contiguous span (this is the outline's hot loop).
    let splat_rows = disc_rows(splat);
    for (k, &(x, y, r, _)) in proj.iter().enumerate() {
        let (cx, cy) = (x as i32 - ox, y as i32 - oy);
        for &(dy, m) in &splat_rows {
            let row = (cy + dy) as usize * w;
            let span = row + (cx - m) as usize..row + (cx + m) as usize + 1;
            for (near, src) in range[span.clone()].iter_mut().zip(&mut source[span]) {
                if r < *near {
                    *near = r;
                    *src = k as u32;
                }
            }
        }
    }
    // Rings outside the silhouette by 8-neighbour dilation; a ring pixel
    // takes the source point of its nearest-range neighbour.
    let mut ring = vec![0u8; w * h];
    for level in 1..=(SKIP_RINGS + READ_RINGS) {
        let before = range.clone();
        let before_src = source.clone();
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let c = y * w + x;
                if before_src[c] != NONE {
                    continue;
                }
                for (dx, dy) in NEIGHBOURS {
                    let n = (y as i32 + dy) as usize * w + (x as i32 + dx) as usize;
                    if before_src[n] != NONE && before[n] < range[c] {
                        range[c] = before[n];
                        source[c] = before_src[n];
                        ring[c] = level;
                    }
                }
            }
        }
    }
    // Holes are judged on the silhouette of every visible model point, so
    // that a point the noise left unconfirmed makes no hole, each splatted
    // a full sampling step wide: neighbouring samples are up to about two
    // steps apart, and a gap between them is no hole.
    let cover = (spacing_px.ceil() as i32).clamp(1, MAX_SPLAT);
    let mut covered = vec![false; w * h];
    let cover_rows = disc_rows(cover);
    for i in 0..model.fine_pts.len() {
        if !pv.sees(model, i, 0.1) {
            continue;
        }
        let Some((x, y, _)) = depth.project(&pv.world(&model.fine_pts[i])) else {
            continue;
        };
        let (cx, cy) = (x as i32 - ox, y as i32 - oy);
        for &(dy, m) in &cover_rows {
            let py = cy + dy;
            let (x0, x1) = ((cx - m).max(0), (cx + m).min(w as i32 - 1));
            if py < 0 || py as usize >= h || x0 > x1 {
                continue;
            }
            let row = py as usize * w;
            covered[row + x0 as usize..=row + x1 as usize].fill(true);
        }
    }
    let enclosed = enclosed_pixels(&covered, &ring, w, h);
    // The silhouette's centre, window pixels.
    let (cx, cy) = (0.5 * (x0 + x1) - ox as f32, 0.5 * (y0 + y1) - oy as f32);
    let mut by_sector: [Vec<f32>; SECTORS] = std::array::from_fn(|_| Vec::new());
    let mut cont_sector: [Vec<f32>; SECTORS] = std::array::from_fn(|_| Vec::new());
    // With a plane continuation: each outline pixel's observed point as
    // (u, v, h) in the face plane's frame, h its height off the plane.
    let plane_frame = match flush {
        Continuation::Plane { point, normal } => {
            let n = nalgebra::Vector3::from(normal);
            let u = n
                .cross(&if n.x.abs() < 0.9 {
                    nalgebra::Vector3::x()
                } else {
                    nalgebra::Vector3::y()
                })
                .normalize();
            Some((nalgebra::Vector3::from(point), u, n.cross(&u), n))
        }
        Continuation::Tangent => None,
    };
    let mut around_pts: Vec<[f32; 3]> = Vec::new();
    let mut around: Vec<f32> = Vec::new();
    // Steps seen through holes: on their first ring (mixed and flying
    // pixels) and deeper in.
    let mut through_holes: [Vec<f32>; 2] = [Vec::new(), Vec::new()];
    for y in 0..h {
        for x in 0..w {
            let c = y * w + x;
            let hole = enclosed[c];
            if ring[c] <= SKIP_RINGS && !(hole && ring[c] > 0) {
                continue;
            }
            let (mx, my) = (ox + x as i32, oy + y as i32);
            if mx < 0 || my < 0 || mx as usize >= map_w || my as usize >= map_h {
                continue;
            }
            let Some(obs) = depth.observed(mx as usize, my as usize) else {
                continue;
            };
            let (q, n) = match flush {
                Continuation::Plane { point, normal } => (point, nalgebra::Vector3::from(normal)),
                Continuation::Tangent => {
                    let i = proj[source[c] as usize].3 as usize;
                    (
                        pv.world(&model.fine_pts[i]),
                        pv.rot * nalgebra::Vector3::from(model.fine_nrm[i]),
                    )
                }
            };
            let ray = depth.ray(mx as usize, my as usize);
            let denom = ray[0] * n.x + ray[1] * n.y + ray[2] * n.z;
            if denom.abs() < MIN_RAY_COS {
                continue;
            }
            let level = ((q[0] - o[0]) * n.x + (q[1] - o[1]) * n.y + (q[2] - o[2]) * n.z) / denom;
            let step = obs - level;
            if level > 0.0 && step > -occluder && hole {
                through_holes[usize::from(ring[c] > SKIP_RINGS)].push(step);
            } else if level > 0.0 && step > -occluder {
                let angle = (y as f32 - cy).atan2(x as f32 - cx);
                let k = (((angle + std::f32::consts::PI) / std::f32::consts::TAU * SECTORS as f32)
                    as usize)
                    .min(SECTORS - 1);
                by_sector[k].push(step);
                around.push(obs);
                if let Some((q0, u, v, n)) = &plane_frame {
                    let p = nalgebra::Vector3::new(
                        o[0] + ray[0] * obs,
                        o[1] + ray[1] * obs,
                        o[2] + ray[2] * obs,
                    ) - q0;
                    around_pts.push([p.dot(u), p.dot(v), p.dot(n)]);
                }
                // The surface outside continued in along its own slope: a
                // second sample CONTINUE_PIXELS farther out along the ray
                // from the silhouette point that casts this pixel.
                let (sx, sy, sr, _) = proj[source[c] as usize];
                let (ux, uy) = (mx as f32 + 0.5 - sx, my as f32 + 0.5 - sy);
                let da = ux.hypot(uy);
                if da > 0.5 {
                    let (ux, uy) = (ux / da, uy / da);
                    let bx = (mx as f32 + 0.5 + CONTINUE_PIXELS * ux).floor() as i32;
                    let by = (my as f32 + 0.5 + CONTINUE_PIXELS * uy).floor() as i32;
                    let (wx, wy) = (bx - ox, by - oy);
                    let on_part = wx >= 0
                        && wy >= 0
                        && (wx as usize) < w
                        && (wy as usize) < h
                        && source[wy as usize * w + wx as usize] != NONE
                        && ring[wy as usize * w + wx as usize] == 0;
                    if !on_part
                        && bx >= 0
                        && by >= 0
                        && (bx as usize) < map_w
                        && (by as usize) < map_h
                        && let Some(obs_b) = depth.observed(bx as usize, by as usize)
                    {
                        // B's centre is within half a pixel of the point
                        // CONTINUE_PIXELS out on each axis: db − da ≥ 1.29.
                        let db = (bx as f32 + 0.5 - sx) * ux + (by as f32 + 0.5 - sy) * uy;
                        let at_rim = obs - (obs_b - obs) * da / (db - da);
                        cont_sector[k].push(at_rim - sr);
                    }
                }
            }
        }
    }
    let continued =
        cont_sector.map(|mut v| (v.len() >= MIN_CONTINUED_SAMPLES).then(|| median(&mut v)));
    let steps = by_sector.map(|mut v| (v.len() >= MIN_SECTOR_SAMPLES).then(|| median(&mut v)));
    let surround = plane_frame.and_then(|(q0, u, v, _)| {
        // The silhouette's centre in the plane's frame.
        let mut c = nalgebra::Vector3::zeros();
        for &(_, _, _, i) in &proj {
            c += nalgebra::Vector3::from(pv.world(&model.fine_pts[i as usize])) - q0;
        }
        let c = c / proj.len() as f32;
        fit_surround(&around_pts, 0.5 * occluder, [c.dot(&u), c.dot(&v)])
    });
    // The part's near side, robust to the noise: the 10th percentile of
    // its confirmed ranges (their minimum is the noise's extreme).
    let mut ranges: Vec<f32> = proj.iter().map(|p| p.2).collect();
    let k = ranges.len() / 10;
    ranges.select_nth_unstable_by(k, f32::total_cmp);
    let nearest = ranges[k];
    let rise = if around.is_empty() {
        0.0
    } else {
        median(&mut around) - nearest
    };
    let [first, deeper] = through_holes;
    let mut through = if deeper.len() >= MIN_HOLE_PIXELS {
        deeper
    } else {
        first.into_iter().chain(deeper).collect()
    };
    let hole_step = (through.len() >= MIN_HOLE_PIXELS).then(|| median(&mut through));
    Some(Outline {
        steps,
        rise,
        hole_step,
        continued,
        surround,
    })
}

/// The outline is fitted as one plane on at least this many pixels.
const MIN_SURROUND_PIXELS: usize = 24;
/// Random triples tried by [`fit_surround`]: with half the pixels in the
/// plane, one in eight triples lies in it, and 32 miss it once in 70.
const SURROUND_TRIALS: usize = 32;
/// The triples are scored on at most this many of the pixels, evenly
/// spread; the refit and its share use them all.
const SURROUND_SCORED: usize = 128;

/// The plane h = a + b·u + c·v that most of `pts` ((u, v, h) in a face
/// plane's frame) lie within `band` of: RANSAC over triples (a fixed
/// sequence, so that a pose is judged the same every time), refitted by
/// least squares on its inliers; its offset at `at` (u, v).
fn fit_surround(pts: &[[f32; 3]], band: f32, at: [f32; 2]) -> Option<Surround> {
    if pts.len() < MIN_SURROUND_PIXELS {
        return None;
    }
    let solve = |sel: &mut dyn Iterator<Item = &[f32; 3]>| -> Option<[f32; 3]> {
        // Normal equations of h = a + b u + c v, f64.
        let mut m = nalgebra::Matrix3::<f64>::zeros();
        let mut r = nalgebra::Vector3::<f64>::zeros();
        for p in sel {
            let x = nalgebra::Vector3::new(1.0, f64::from(p[0]), f64::from(p[1]));
            m += x * x.transpose();
            r += x * f64::from(p[2]);
        }
        let s = m.lu().solve(&r)?;
        Some([s[0] as f32, s[1] as f32, s[2] as f32])
    };
    let within =
        |f: &[f32; 3], p: &[f32; 3]| (f[0] + f[1] * p[0] + f[2] * p[1] - p[2]).abs() < band;
    let stride = pts.len().div_ceil(SURROUND_SCORED);
    let scored = |f: &[f32; 3]| pts.iter().step_by(stride).filter(|p| within(f, p)).count();
    let n = pts.len();
    let mut state: u64 = 0x9E37_79B9_7F4A_7C15 ^ n as u64;
    let mut next = || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (state >> 33) as usize % n
    };
    let mut best: Option<([f32; 3], usize)> = None;
    for _ in 0..SURROUND_TRIALS {
        let (i, j, k) = (next(), next(), next());
        if i == j || j == k || i == k {
            continue;
        }
        let Some(f) = solve(&mut [&pts[i], &pts[j], &pts[k]].into_iter()) else {
            continue;
        };
        let c = scored(&f);
        if best.is_none_or(|(_, b)| c > b) {
            best = Some((f, c));
        }
    }
    let (f, _) = best?;
    let f = solve(&mut pts.iter().filter(|p| within(&f, p))).unwrap_or(f);
    Some(Surround {
        offset: f[0] + f[1] * at[0] + f[2] * at[1],
        tilt_cos: 1.0 / (1.0 + f[1] * f[1] + f[2] * f[2]).sqrt(),
        share: pts.iter().filter(|p| within(&f, p)).count() as f32 / n as f32,
    })
}

/// The rows of the pixel disc of radius `r` (the offsets with
/// dx² + dy² ≤ r²): (dy, m) for dy in −r..=r, its row spanning dx in
/// −m..=m.
fn disc_rows(r: i32) -> Vec<(i32, i32)> {
    (-r..=r)
        .map(|dy| {
            let mut m = 0;
            while (m + 1) * (m + 1) + dy * dy <= r * r {
                m += 1;
            }
            (dy, m)
        })
        .collect()
}

/// A hole is judged on at least this many pixels: fewer are a gap
/// between splats or a pixel the sensor dropped.
const MIN_HOLE_PIXELS: usize = 6;

/// The ring pixels (`ring` > 0) that no model point covers and that the
/// `covered` silhouette encloses: not reachable from the window's border
/// without crossing a pixel of the part (4-connected).
fn enclosed_pixels(covered: &[bool], ring: &[u8], w: usize, h: usize) -> Vec<bool> {
    let part = |c: usize| covered[c];
    let mut outside = vec![false; w * h];
    let mut stack: Vec<usize> = Vec::new();
    for x in 0..w {
        stack.push(x);
        stack.push((h - 1) * w + x);
    }
    for y in 0..h {
        stack.push(y * w);
        stack.push(y * w + w - 1);
    }
    while let Some(c) = stack.pop() {
        if outside[c] || part(c) {
            continue;
        }
        outside[c] = true;
        let (x, y) = (c % w, c / w);
        if x > 0 {
            stack.push(c - 1);
        }
        if x + 1 < w {
            stack.push(c + 1);
        }
        if y > 0 {
            stack.push(c - w);
        }
        if y + 1 < h {
            stack.push(c + w);
        }
    }
    (0..w * h)
        .map(|c| !outside[c] && !part(c) && ring[c] > 0)
        .collect()
}

const NEIGHBOURS: [(i32, i32); 8] = [
    (-1, -1),
    (0, -1),
    (1, -1),
    (-1, 0),
    (1, 0),
    (-1, 1),
    (0, 1),
    (1, 1),
];

/// A tangent plane within acos(this) of parallel to a ray cannot be
/// continued along it.
const MIN_RAY_COS: f32 = 0.2;

/// How much farther out than an outline pixel the surface outside is
/// sampled again, to continue it in along its slope (pixels).
const CONTINUE_PIXELS: f32 = 2.0;
/// A sector's continuation is judged on at least this many pixels: each
/// carries several times the sensor's noise (the slope, taken over
/// `CONTINUE_PIXELS`, is extrapolated back to the silhouette point that
/// casts the pixel, up to a splat and the rings away), and a flying pixel
/// left on the second ring bends it onto the part's rim.
const MIN_CONTINUED_SAMPLES: usize = 6;
