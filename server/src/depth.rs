//! Depth images on the wire: a ROS `sensor_msgs/Image` (`16UC1` in
//! millimetres or `32FC1` in metres) with the pinhole intrinsics of its
//! `sensor_msgs/CameraInfo`, validated and unprojected into the organised
//! sensor-frame cloud the rest of the server reads ([`CloudView`]).
//!
//! 2 or 4 bytes a pixel instead of 12–16 for a cloud. The optical frame is
//! x right, y down, z forward, and pixel (u, v) at depth z is
//!
//! x = (u − cx)·z / fx,  y = (v − cy)·z / fy,  z = z,
//!
//! in metres. A depth of 0, a negative, NaN or infinite one is no return:
//! the point is NaN (counted as non-finite, like a cloud's NaN points).
//! Lens distortion is not applied: an image with non-zero distortion
//! coefficients is refused (rectify it first, as ROS's `image_proc` does).
//!
//! [`CloudView`]: crate::cloud::CloudView

use rayon::prelude::*;

use crate::cloud::{CloudError, CloudView, MIN_POINT_STEP};

/// How a pixel's depth is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DepthEncoding {
    /// `16UC1` (or `mono16`): unsigned millimetres.
    U16Millimetres,
    /// `32FC1`: float metres.
    F32Metres,
}

impl DepthEncoding {
    /// The encoding of a ROS encoding string, case-insensitive.
    #[must_use]
    pub fn parse(encoding: &str) -> Option<Self> {
        match encoding.to_ascii_uppercase().as_str() {
            "16UC1" | "MONO16" => Some(Self::U16Millimetres),
            "32FC1" => Some(Self::F32Metres),
            _ => None,
        }
    }

    /// Bytes a pixel.
    #[must_use]
    pub fn bytes(self) -> usize {
        match self {
            Self::U16Millimetres => 2,
            Self::F32Metres => 4,
        }
    }
}

/// The pinhole intrinsics, pixels (`CameraInfo.k`: fx = k[0], cx = k[2],
/// fy = k[4], cy = k[5]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// Why a depth image cannot be read. [`DepthError::field`] names the part of
/// the message at fault.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DepthError {
    #[error("encoding {0:?} is not 16UC1 (millimetres) or 32FC1 (metres)")]
    UnknownEncoding(String),
    #[error("width × height is {width} × {height}: an image needs at least one pixel")]
    Empty { width: u32, height: u32 },
    #[error("step is {step} bytes, less than width {width} × {bytes} bytes a pixel")]
    StepTooSmall { step: u32, width: u32, bytes: usize },
    #[error("data is {len} bytes; height {height} × step {step} needs {needed}")]
    DataSize {
        len: usize,
        height: u32,
        step: u32,
        needed: u64,
    },
    #[error("{name} is {value}; it must be finite{}", if *.positive { " and positive" } else { "" })]
    BadIntrinsic {
        name: &'static str,
        value: f64,
        positive: bool,
    },
    #[error(
        "has {model} distortion {coefficients:?}, which the server does not apply: rectify the \
         image first (zero coefficients are accepted)"
    )]
    Distorted {
        model: String,
        coefficients: Vec<f64>,
    },
    #[error("the image has {pixels} pixels, more than the limit of {limit}")]
    TooManyPixels { pixels: u64, limit: usize },
}

impl DepthError {
    /// The field of the depth message at fault: `encoding`, `width`, `step`,
    /// `data`, `intrinsics.fx` … or `intrinsics.d`.
    #[must_use]
    pub fn field(&self) -> &'static str {
        match self {
            Self::UnknownEncoding(_) => "encoding",
            Self::Empty { .. } => "width",
            Self::StepTooSmall { .. } => "step",
            Self::DataSize { .. } | Self::TooManyPixels { .. } => "data",
            Self::BadIntrinsic { name, .. } => match *name {
                "fx" => "intrinsics.fx",
                "fy" => "intrinsics.fy",
                "cx" => "intrinsics.cx",
                _ => "intrinsics.cy",
            },
            Self::Distorted { .. } => "intrinsics.d",
        }
    }
}

/// A validated depth image, borrowing the request's bytes.
#[derive(Clone, Copy, Debug)]
pub struct DepthImage<'a> {
    width: u32,
    height: u32,
    encoding: DepthEncoding,
    big_endian: bool,
    step: usize,
    data: &'a [u8],
    k: Intrinsics,
}

/// What the caller gives: the fields of `sensor_msgs/Image` and
/// `sensor_msgs/CameraInfo` that matter.
#[derive(Clone, Copy, Debug)]
pub struct DepthInput<'a> {
    pub width: u32,
    pub height: u32,
    pub encoding: &'a str,
    pub big_endian: bool,
    pub step: u32,
    pub data: &'a [u8],
    pub intrinsics: Intrinsics,
    pub distortion_model: &'a str,
    pub distortion: &'a [f64],
}

impl<'a> DepthImage<'a> {
    /// Validates an image: a known encoding, at least one pixel, rows of
    /// at least `width` pixels, `height × step` bytes (a shorter last row is
    /// accepted, as `width` pixels), finite intrinsics with positive focal
    /// lengths, no distortion, and at most `max_pixels` pixels.
    pub fn try_new(input: DepthInput<'a>, max_pixels: usize) -> Result<Self, DepthError> {
        let DepthInput {
            width,
            height,
            encoding,
            big_endian,
            step,
            data,
            intrinsics,
            distortion_model,
            distortion,
        } = input;
        let encoding_kind = DepthEncoding::parse(encoding)
            .ok_or_else(|| DepthError::UnknownEncoding(encoding.to_owned()))?;
        if width == 0 || height == 0 {
            return Err(DepthError::Empty { width, height });
        }
        let bytes = encoding_kind.bytes();
        let row = u64::from(width) * bytes as u64;
        if u64::from(step) < row {
            return Err(DepthError::StepTooSmall { step, width, bytes });
        }
        let pixels = u64::from(width) * u64::from(height);
        if pixels > max_pixels as u64 {
            return Err(DepthError::TooManyPixels {
                pixels,
                limit: max_pixels,
            });
        }
        // The last row needs only its pixels, not its padding.
        let needed = u64::from(height - 1) * u64::from(step) + row;
        let full = u64::from(height) * u64::from(step);
        let len = data.len() as u64;
        if len != full && len != needed {
            return Err(DepthError::DataSize {
                len: data.len(),
                height,
                step,
                needed: full,
            });
        }
        let Intrinsics { fx, fy, cx, cy } = intrinsics;
        for (name, value, positive) in [
            ("fx", fx, true),
            ("fy", fy, true),
            ("cx", cx, false),
            ("cy", cy, false),
        ] {
            if !value.is_finite() || (positive && value <= 0.0) {
                return Err(DepthError::BadIntrinsic {
                    name,
                    value,
                    positive,
                });
            }
        }
        if distortion.iter().any(|d| *d != 0.0) {
            return Err(DepthError::Distorted {
                model: if distortion_model.is_empty() {
                    "unnamed".to_owned()
                } else {
                    distortion_model.to_owned()
                },
                coefficients: distortion.to_vec(),
            });
        }
        Ok(Self {
            width,
            height,
            encoding: encoding_kind,
            big_endian,
            step: step as usize,
            data,
            k: intrinsics,
        })
    }

    /// Pixels, `width × height`.
    #[must_use]
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    #[must_use]
    pub fn shape(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// Depth of pixel `u` in `row`, metres (possibly 0 or not finite).
    #[inline]
    fn depth(&self, row: &[u8], u: usize) -> f32 {
        match self.encoding {
            DepthEncoding::U16Millimetres => {
                let b = [row[2 * u], row[2 * u + 1]];
                let mm = if self.big_endian {
                    u16::from_be_bytes(b)
                } else {
                    u16::from_le_bytes(b)
                };
                f32::from(mm) * 1e-3
            }
            DepthEncoding::F32Metres => {
                let b = [row[4 * u], row[4 * u + 1], row[4 * u + 2], row[4 * u + 3]];
                if self.big_endian {
                    f32::from_be_bytes(b)
                } else {
                    f32::from_le_bytes(b)
                }
            }
        }
    }

    /// The organised sensor-frame cloud: `width × height` records of x, y, z
    /// as little-endian f32 ([`MIN_POINT_STEP`] bytes each), row-major; NaN
    /// where there is no return. Rows are unprojected in parallel.
    #[must_use]
    pub fn to_cloud_bytes(&self) -> Vec<u8> {
        let (w, h) = (self.width as usize, self.height as usize);
        let k = self.k;
        // (u − cx)/fx per column, once.
        let xs: Vec<f32> = (0..w).map(|u| ((u as f64 - k.cx) / k.fx) as f32).collect();
        let mut out = vec![0u8; w * h * MIN_POINT_STEP];
        out.par_chunks_mut(w * MIN_POINT_STEP)
            .enumerate()
            .for_each(|(v, dst)| {
                let start = v * self.step;
                let row = &self.data[start..start + w * self.encoding.bytes()];
                let ry = ((v as f64 - k.cy) / k.fy) as f32;
                for (u, record) in dst.chunks_exact_mut(MIN_POINT_STEP).enumerate() {
                    let z = self.depth(row, u);
                    let p = if z > 0.0 && z.is_finite() {
                        [xs[u] * z, ry * z, z]
                    } else {
                        [f32::NAN; 3]
                    };
                    record[0..4].copy_from_slice(&p[0].to_le_bytes());
                    record[4..8].copy_from_slice(&p[1].to_le_bytes());
                    record[8..12].copy_from_slice(&p[2].to_le_bytes());
                }
            });
        out
    }
}

/// A cloud unprojected from a depth image, owning its bytes.
#[derive(Clone, Debug)]
pub struct DepthCloud {
    bytes: Vec<u8>,
    width: u32,
    height: u32,
}

impl DepthCloud {
    /// Unprojects `image` ([`DepthImage::to_cloud_bytes`]).
    #[must_use]
    pub fn new(image: &DepthImage<'_>) -> Self {
        let (width, height) = image.shape();
        Self {
            bytes: image.to_cloud_bytes(),
            width,
            height,
        }
    }

    /// The organised view the segmenter and locator read.
    pub fn view(&self, max_points: usize) -> Result<CloudView<'_>, CloudError> {
        CloudView::try_new(
            &self.bytes,
            MIN_POINT_STEP as u32,
            self.width,
            self.height,
            max_points,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const K: Intrinsics = Intrinsics {
        fx: 500.0,
        fy: 400.0,
        cx: 1.5,
        cy: 0.5,
    };

    fn input<'a>(encoding: &'a str, step: u32, data: &'a [u8]) -> DepthInput<'a> {
        DepthInput {
            width: 4,
            height: 2,
            encoding,
            big_endian: false,
            step,
            data,
            intrinsics: K,
            distortion_model: "plumb_bob",
            distortion: &[0.0; 5],
        }
    }

    fn points(bytes: &[u8]) -> Vec<[f32; 3]> {
        bytes
            .chunks_exact(12)
            .map(|r| {
                let f = |i: usize| f32::from_le_bytes([r[i], r[i + 1], r[i + 2], r[i + 3]]);
                [f(0), f(4), f(8)]
            })
            .collect()
    }

    #[test]
    fn millimetres_unproject_with_the_pinhole_model_and_zero_is_no_return() {
        // Rows padded to 10 bytes; pixel (3, 1) is 0 (no return).
        let mut data = Vec::new();
        for (v, row) in [[1000u16, 1000, 2000, 1500], [1000, 1000, 1000, 0]]
            .iter()
            .enumerate()
        {
            for d in row {
                data.extend_from_slice(&d.to_le_bytes());
            }
            if v == 0 {
                data.extend_from_slice(&[0xAA, 0xBB]);
            }
        }
        // The last row's padding may be left off.
        let image = DepthImage::try_new(input("16UC1", 10, &data), 8).unwrap();
        let p = points(&image.to_cloud_bytes());
        assert_eq!(p.len(), 8);
        // u = 2, v = 0, z = 2 m: x = (2 − 1.5)·2/500, y = (0 − 0.5)·2/400.
        let [x, y, z] = p[2];
        assert!(
            (x - 0.002).abs() < 1e-7 && (y + 0.0025).abs() < 1e-7 && z == 2.0,
            "{:?}",
            p[2]
        );
        assert!(p[7].iter().all(|c| c.is_nan()));
        assert!(p[..7].iter().all(|q| q[2] > 0.0));
    }

    #[test]
    fn metres_in_either_byte_order() {
        let depths = [0.5f32, f32::NAN, -1.0, 1.25, 1.0, 1.0, f32::INFINITY, 2.0];
        let le: Vec<u8> = depths.iter().flat_map(|d| d.to_le_bytes()).collect();
        let be: Vec<u8> = depths.iter().flat_map(|d| d.to_be_bytes()).collect();
        let a = DepthImage::try_new(input("32FC1", 16, &le), 8).unwrap();
        let b = DepthImage::try_new(
            DepthInput {
                big_endian: true,
                ..input("32fc1", 16, &be)
            },
            8,
        )
        .unwrap();
        let (pa, pb) = (points(&a.to_cloud_bytes()), points(&b.to_cloud_bytes()));
        for (i, (qa, qb)) in pa.iter().zip(&pb).enumerate() {
            let finite = depths[i].is_finite() && depths[i] > 0.0;
            assert_eq!(qa[2].is_finite(), finite, "pixel {i}");
            if finite {
                assert_eq!(qa, qb);
                assert_eq!(qa[2], depths[i]);
            }
        }
        let cloud = DepthCloud::new(&a);
        let view = cloud.view(8).unwrap();
        assert_eq!(view.shape(), Some((4, 2)));
        assert!(cloud.view(7).is_err(), "the points limit still holds");
    }

    #[test]
    fn bad_images_name_their_field() {
        let data = vec![0u8; 16];
        let cases: Vec<(DepthInput<'_>, &str)> = vec![
            (input("16UC3", 8, &data), "encoding"),
            (input("rgb8", 8, &data), "encoding"),
            (
                DepthInput {
                    width: 0,
                    ..input("16UC1", 8, &data)
                },
                "width",
            ),
            (input("16UC1", 7, &data), "step"),
            (input("16UC1", 8, &data[..15]), "data"),
            (input("32FC1", 16, &data), "data"),
            (
                DepthInput {
                    intrinsics: Intrinsics { fx: f64::NAN, ..K },
                    ..input("16UC1", 8, &data)
                },
                "intrinsics.fx",
            ),
            (
                DepthInput {
                    intrinsics: Intrinsics { fy: 0.0, ..K },
                    ..input("16UC1", 8, &data)
                },
                "intrinsics.fy",
            ),
            (
                DepthInput {
                    intrinsics: Intrinsics {
                        cy: f64::INFINITY,
                        ..K
                    },
                    ..input("16UC1", 8, &data)
                },
                "intrinsics.cy",
            ),
            (
                DepthInput {
                    distortion: &[0.1, 0.0, 0.0, 0.0, 0.0],
                    ..input("16UC1", 8, &data)
                },
                "intrinsics.d",
            ),
        ];
        for (input, field) in cases {
            let e = DepthImage::try_new(input, 100).unwrap_err();
            assert_eq!(e.field(), field, "{e}");
        }
        let e = DepthImage::try_new(input("16UC1", 8, &data), 7).unwrap_err();
        assert!(
            matches!(
                e,
                DepthError::TooManyPixels {
                    pixels: 8,
                    limit: 7
                }
            ),
            "{e}"
        );
        let e = DepthImage::try_new(
            DepthInput {
                distortion: &[0.1],
                distortion_model: "",
                ..input("16UC1", 8, &data)
            },
            100,
        )
        .unwrap_err();
        assert!(e.to_string().contains("rectify"), "{e}");
    }
}
