//! What a cloud says about the sensor that took it, so that every length of
//! the search can be tied to the data rather than to one camera: the angle
//! between neighbouring pixels, the typical range and the range noise.
//!
//! A point seen at range r from a sensor of pixel pitch θ (radians) lies
//! about r·θ from its image neighbours; a voxel, a normal patch or a depth
//! map finer than that holds no more information, only holes.

use nalgebra::Point3;

use super::PreparedModel;

/// Consecutive point pairs sampled to find the pixel pitch.
const PITCH_SAMPLES: usize = 4096;
/// The pitch's mode must hold this share of the sampled pairs for the cloud
/// to count as scan-ordered (an organised cloud, or one with its invalid
/// pixels dropped, keeps each row's neighbours next to each other).
const MIN_MODE_SHARE: f32 = 0.35;
/// …and the pitch must be below this share of the angular field sampled.
const MAX_PITCH_SHARE: f32 = 0.1;
/// Points sampled for the angular density of an unordered cloud.
const DENSITY_SAMPLES: usize = 32_768;

/// The sensor's angular pixel pitch, the cloud's median range and its range
/// noise.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct SensorScale {
    /// Angle between neighbouring pixels, radians.
    pub(crate) pixel_angle: f32,
    /// Median distance of the points from the sensor, metres.
    pub(crate) median_range: f32,
    /// Standard deviation of the range noise at about the median range,
    /// metres.
    pub(crate) noise: f32,
}

impl SensorScale {
    /// The spacing of neighbouring points at range `r`, metres.
    #[inline]
    pub(crate) fn spacing_at(&self, r: f32) -> f32 {
        self.pixel_angle * r
    }

    /// Estimates both from the points (world frame) and the sensor origin.
    /// Scan-ordered clouds give the pitch from consecutive points; others
    /// from the density of their view directions. `None` when the cloud has
    /// too few finite points to say.
    pub(crate) fn estimate(points: &[[f32; 3]], sensor: &Point3<f32>) -> Option<Self> {
        let o = [sensor.x, sensor.y, sensor.z];
        let dir = |p: &[f32; 3]| -> Option<([f32; 3], f32)> {
            let d = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
            let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            (r.is_finite() && r > 1e-6).then(|| ([d[0] / r, d[1] / r, d[2] / r], r))
        };
        let stride = (points.len() / PITCH_SAMPLES).max(1);
        let mut angles: Vec<f32> = Vec::with_capacity(PITCH_SAMPLES);
        let mut ranges: Vec<f32> = Vec::with_capacity(PITCH_SAMPLES);
        let mut i = 0;
        while i + 1 < points.len() {
            if let (Some((a, ra)), Some((b, _))) = (dir(&points[i]), dir(&points[i + 1])) {
                let cos = (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).clamp(-1.0, 1.0);
                // acos loses precision near 1: the chord is the angle here.
                let chord =
                    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
                let angle = if cos > 0.99 { chord } else { cos.acos() };
                if angle > 1e-7 {
                    angles.push(angle);
                }
                ranges.push(ra);
            }
            i += stride;
        }
        if ranges.len() < 16 {
            return None;
        }
        let median_range = median(&mut ranges);
        // Scan order: most consecutive pairs one pixel apart, and a pixel a
        // small part of the field the points span (consecutive points of a
        // shuffled cloud are about half the field apart).
        let span = angular_span(points, &o, stride);
        let ordered = (angles.len() >= 16)
            .then(|| {
                let m = median(&mut angles.clone());
                let near = angles
                    .iter()
                    .filter(|&&a| a > 0.6 * m && a < 1.6 * m)
                    .count();
                (near as f32 >= MIN_MODE_SHARE * angles.len() as f32 && m < MAX_PITCH_SHARE * span)
                    .then_some(m)
            })
            .flatten();
        let (pixel_angle, noise) = match ordered {
            Some(m) => (m, row_noise(points, &o, m)),
            None => (density_pitch(points, &o)?, None),
        };
        if !(pixel_angle.is_finite() && pixel_angle > 0.0) {
            return None;
        }
        // Without scan order there are no rows to difference: half the
        // spacing is what structured-light and stereo sensors give.
        let noise = noise.unwrap_or(0.5 * pixel_angle * median_range);
        Some(Self {
            pixel_angle,
            median_range,
            noise,
        })
    }
}

impl SensorScale {
    /// What to assume of a cloud too small to measure: pixels as fine as
    /// the model's fine samples, noise at a tenth of them.
    pub(crate) fn assumed(
        model: &PreparedModel,
        points: &[[f32; 3]],
        sensor: &Point3<f32>,
    ) -> Self {
        let mut ranges: Vec<f32> = points
            .iter()
            .map(|p| (Point3::from(*p) - sensor).norm())
            .filter(|r| r.is_finite())
            .collect();
        let median_range = if ranges.is_empty() {
            1.0
        } else {
            median(&mut ranges).max(1e-3)
        };
        Self {
            pixel_angle: model.fine_step / median_range,
            median_range,
            noise: 0.1 * model.fine_step,
        }
    }
}

/// Range noise from scan rows: along three consecutive pixels of one row
/// on a smooth surface, r₀ − 2r₁ + r₂ is noise of variance 6σ² (the
/// surface's own curvature is far below the noise at one pixel), and
/// depth edges are outliers to the median: σ ≈ median|Δ²| / (0.6745·√6).
fn row_noise(points: &[[f32; 3]], o: &[f32; 3], pixel: f32) -> Option<f32> {
    let ray = |p: &[f32; 3]| -> Option<([f32; 3], f32)> {
        let d = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
        let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        (r.is_finite() && r > 1e-6).then(|| ([d[0] / r, d[1] / r, d[2] / r], r))
    };
    let adjacent = |a: &[f32; 3], b: &[f32; 3]| {
        let chord = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
        chord > 0.6 * pixel && chord < 1.6 * pixel
    };
    let stride = (points.len() / PITCH_SAMPLES).max(1);
    let mut second: Vec<f32> = Vec::with_capacity(PITCH_SAMPLES);
    let mut i = 1;
    while i + 1 < points.len() {
        if let (Some((a, ra)), Some((b, rb)), Some((c, rc))) =
            (ray(&points[i - 1]), ray(&points[i]), ray(&points[i + 1]))
            && adjacent(&a, &b)
            && adjacent(&b, &c)
        {
            second.push((ra - 2.0 * rb + rc).abs());
        }
        i += stride;
    }
    if second.len() < 32 {
        return None;
    }
    let m = median(&mut second);
    Some(m / (0.6745 * 6f32.sqrt()))
}

/// The widest angular extent (radians, about) of every `stride`-th point's
/// direction.
fn angular_span(points: &[[f32; 3]], o: &[f32; 3], stride: usize) -> f32 {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points.iter().step_by(stride) {
        let d = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
        let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if r.is_finite() && r > 1e-6 {
            for a in 0..3 {
                lo[a] = lo[a].min(d[a] / r);
                hi[a] = hi[a].max(d[a] / r);
            }
        }
    }
    (0..3).map(|a| hi[a] - lo[a]).fold(0.0f32, f32::max)
}

/// The pitch of an unordered cloud: with n points per angular cell of width
/// w, neighbours are w / √n apart. Cells along silhouettes are partly
/// filled, so the upper quartile of the counts stands for a full cell.
fn density_pitch(points: &[[f32; 3]], o: &[f32; 3]) -> Option<f32> {
    let stride = (points.len() / DENSITY_SAMPLES).max(1);
    let dirs: Vec<[f32; 3]> = points
        .iter()
        .step_by(stride)
        .filter_map(|p| {
            let d = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
            let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            (r.is_finite() && r > 1e-6).then(|| [d[0] / r, d[1] / r, d[2] / r])
        })
        .collect();
    if dirs.len() < 64 {
        return None;
    }
    // Cells on the unit sphere, by their cube coordinates: about 20 sampled
    // points a cell on average over the solid angle the cloud spans.
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for d in &dirs {
        for a in 0..3 {
            lo[a] = lo[a].min(d[a]);
            hi[a] = hi[a].max(d[a]);
        }
    }
    let span = (0..3)
        .map(|a| hi[a] - lo[a])
        .fold(0.0f32, f32::max)
        .max(1e-4);
    let mut w = span / (dirs.len() as f32 / 20.0).sqrt().max(1.0);
    for _ in 0..4 {
        let mut keys: Vec<u64> = dirs
            .iter()
            .map(|d| {
                let c = |a: usize| (((d[a] - lo[a]) / w) as u64).min(0x1f_ffff);
                (c(0) << 42) | (c(1) << 21) | c(2)
            })
            .collect();
        keys.sort_unstable();
        let mut counts: Vec<f32> = Vec::new();
        let mut run = 1u32;
        for k in 1..=keys.len() {
            if k < keys.len() && keys[k] == keys[k - 1] {
                run += 1;
            } else {
                counts.push(run as f32);
                run = 1;
            }
        }
        counts.sort_unstable_by(f32::total_cmp);
        let full = counts[(counts.len() * 3 / 4).min(counts.len() - 1)];
        if full < 8.0 {
            w *= 2.0;
            continue;
        }
        return Some(w / (full * stride as f32).sqrt());
    }
    None
}

/// The upper median, reordering `v`; `v` must not be empty.
pub(super) fn median(v: &mut [f32]) -> f32 {
    let mid = v.len() / 2;
    v.select_nth_unstable_by(mid, f32::total_cmp);
    v[mid]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An organised grid of a plane at distance `z`, `n`×`n` pixels of pitch
    /// `pitch` rad, seen from the origin along +z.
    fn plane_grid(n: usize, pitch: f32, z: f32) -> Vec<[f32; 3]> {
        let mut out = Vec::with_capacity(n * n);
        for v in 0..n {
            for u in 0..n {
                let x = (u as f32 - n as f32 / 2.0) * pitch;
                let y = (v as f32 - n as f32 / 2.0) * pitch;
                out.push([x * z, y * z, z]);
            }
        }
        out
    }

    #[test]
    fn an_organised_cloud_gives_its_pixel_pitch_and_range() {
        let pts = plane_grid(200, 0.0015, 1.2);
        let s = SensorScale::estimate(&pts, &Point3::origin()).expect("enough points");
        assert!((s.pixel_angle - 0.0015).abs() < 0.0015 * 0.05, "{s:?}");
        assert!((s.median_range - 1.2).abs() < 0.02, "{s:?}");
        assert!((s.spacing_at(1.0) - 0.0015).abs() < 1e-4);
    }

    #[test]
    fn dropped_pixels_do_not_change_the_pitch() {
        // Every third pixel missing (NaN dropped by the caller).
        let pts: Vec<[f32; 3]> = plane_grid(200, 0.001, 0.8)
            .into_iter()
            .enumerate()
            .filter(|(i, _)| i % 3 != 0)
            .map(|(_, p)| p)
            .collect();
        let s = SensorScale::estimate(&pts, &Point3::origin()).expect("enough points");
        assert!((s.pixel_angle - 0.001).abs() < 0.001 * 0.1, "{s:?}");
    }

    #[test]
    fn a_shuffled_cloud_gives_its_pitch_from_the_density() {
        let mut pts = plane_grid(300, 0.002, 1.0);
        // A deterministic shuffle.
        let n = pts.len();
        let mut state = 0x1234_5678_u64;
        for i in (1..n).rev() {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1);
            let j = (state >> 33) as usize % (i + 1);
            pts.swap(i, j);
        }
        let s = SensorScale::estimate(&pts, &Point3::origin()).expect("enough points");
        assert!(
            s.pixel_angle > 0.002 * 0.7 && s.pixel_angle < 0.002 * 1.4,
            "{s:?}"
        );
    }

    #[test]
    fn row_noise_is_the_range_noise() {
        // Range noise σ = 1 mm along each ray (a deterministic normal
        // sample by Box–Muller).
        let mut state = 0x9e37_79b9_u64;
        let mut uniform = || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1);
            ((state >> 40) as f32 + 0.5) / (1u64 << 24) as f32
        };
        let pts: Vec<[f32; 3]> = plane_grid(200, 0.0015, 1.0)
            .into_iter()
            .map(|p| {
                let n = (-2.0 * uniform().ln()).sqrt() * (std::f32::consts::TAU * uniform()).cos();
                let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                let k = (r + 0.001 * n) / r;
                [p[0] * k, p[1] * k, p[2] * k]
            })
            .collect();
        let s = SensorScale::estimate(&pts, &Point3::origin()).expect("enough points");
        assert!((s.noise - 0.001).abs() < 0.00015, "{s:?}");
        // A noiseless plane has (almost) none.
        let clean = SensorScale::estimate(&plane_grid(200, 0.0015, 1.0), &Point3::origin())
            .expect("enough points");
        assert!(clean.noise < 0.0001, "{clean:?}");
    }

    #[test]
    fn too_few_points_say_nothing() {
        assert!(SensorScale::estimate(&[[0.0, 0.0, 1.0]; 3], &Point3::origin()).is_none());
        assert!(SensorScale::estimate(&[], &Point3::origin()).is_none());
    }
}
