//! The bounds of a learned constraint: the extent of a belt or table in its
//! model's coordinates, and the node index range of a fixture.

use serde::{Deserialize, Serialize};

/// Extent in the model's coordinates: t on a line (the second coordinate
/// unused, 0), (u, w) on a plane. Serialised as the fields `lo`, `hi`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct Extent {
    pub(super) lo: [f64; 2],
    pub(super) hi: [f64; 2],
}

impl Extent {
    /// Holds nothing: the first [`Extent::include`] sets both bounds.
    pub(super) const EMPTY: Self = Self {
        lo: [f64::MAX; 2],
        hi: [f64::MIN; 2],
    };

    /// Grows the extent to hold `c`.
    pub(super) fn include(&mut self, c: [f64; 2]) {
        for ((lo, hi), c) in self.lo.iter_mut().zip(&mut self.hi).zip(c) {
            *lo = lo.min(c);
            *hi = hi.max(c);
        }
    }

    /// How far `c` lies outside the extent along each coordinate (0 inside).
    #[must_use]
    pub(super) fn outside(&self, c: [f64; 2]) -> [f64; 2] {
        [
            (self.lo[0] - c[0]).max(c[0] - self.hi[0]).max(0.0),
            (self.lo[1] - c[1]).max(c[1] - self.hi[1]).max(0.0),
        ]
    }
}

/// The index range (n, m) of a fixture's nodes, inclusive. Serialised as the
/// fields `node_lo`, `node_hi`; (0, 0)..(0, 0) for a model that is no
/// fixture.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub(super) struct NodeRange {
    #[serde(rename = "node_lo")]
    pub(super) lo: (i32, i32),
    #[serde(rename = "node_hi")]
    pub(super) hi: (i32, i32),
}

impl NodeRange {
    /// Holds no node: the first [`NodeRange::include`] sets both corners.
    pub(super) const EMPTY: Self = Self {
        lo: (i32::MAX, i32::MAX),
        hi: (i32::MIN, i32::MIN),
    };
    /// The range of a model that is no fixture.
    pub(super) const NONE: Self = Self {
        lo: (0, 0),
        hi: (0, 0),
    };

    /// Grows the range to hold node (n, m).
    pub(super) fn include(&mut self, n: i32, m: i32) {
        self.lo = (self.lo.0.min(n), self.lo.1.min(m));
        self.hi = (self.hi.0.max(n), self.hi.1.max(m));
    }

    #[must_use]
    pub(super) fn contains(&self, n: i32, m: i32) -> bool {
        n >= self.lo.0 && n <= self.hi.0 && m >= self.lo.1 && m <= self.hi.1
    }

    /// Node (n, m) is in the range or at most one row or column beyond it.
    #[must_use]
    pub(super) fn reaches(&self, n: i32, m: i32) -> bool {
        n >= self.lo.0.saturating_sub(1)
            && n <= self.hi.0.saturating_add(1)
            && m >= self.lo.1.saturating_sub(1)
            && m <= self.hi.1.saturating_add(1)
    }

    /// The node of the range nearest in index to (n, m).
    #[must_use]
    pub(super) fn clamp(&self, n: i32, m: i32) -> (i32, i32) {
        (n.clamp(self.lo.0, self.hi.0), m.clamp(self.lo.1, self.hi.1))
    }

    /// (n_min, n_max, m_min, m_max), as a fixture's geometry holds them.
    #[must_use]
    pub(super) fn bounds(&self) -> (i32, i32, i32, i32) {
        (self.lo.0, self.hi.0, self.lo.1, self.hi.1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_extent_grows_to_what_it_includes_and_measures_what_lies_outside() {
        let mut e = Extent::EMPTY;
        e.include([0.2, -1.0]);
        e.include([-0.1, 0.5]);
        assert_eq!((e.lo, e.hi), ([-0.1, -1.0], [0.2, 0.5]));
        assert_eq!(e.outside([0.0, 0.0]), [0.0, 0.0]);
        let [du, dw] = e.outside([0.7, -1.5]);
        assert!((du - 0.5).abs() < 1e-12 && (dw - 0.5).abs() < 1e-12);
    }

    #[test]
    fn a_node_range_reaches_one_row_or_column_beyond_and_clamps_into_itself() {
        let mut r = NodeRange::EMPTY;
        assert!(!r.contains(0, 0));
        r.include(1, 2);
        r.include(3, 0);
        assert_eq!(r.bounds(), (1, 3, 0, 2));
        assert!(r.contains(2, 1) && !r.contains(0, 1));
        assert!(r.reaches(0, 3) && r.reaches(4, -1) && !r.reaches(5, 0) && !r.reaches(2, 4));
        assert_eq!(r.clamp(-7, 9), (1, 2));
    }

    #[test]
    fn the_serialised_fields_keep_their_names() {
        let r = NodeRange {
            lo: (0, 1),
            hi: (2, 3),
        };
        assert_eq!(
            serde_json::to_string(&r).unwrap(),
            r#"{"node_lo":[0,1],"node_hi":[2,3]}"#
        );
    }
}
