//! A value per constraint kind, in place of a `[T; 4]` indexed by hand.

use std::ops::{Index, IndexMut};

use serde::{Deserialize, Serialize};

use crate::constraints::ConstraintKind;

/// One `T` per [`ConstraintKind`], stored (and serialised) as an array in
/// the kinds' order, most specific first.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(transparent)]
pub(super) struct PerKind<T>([T; 4]);

fn slot(kind: ConstraintKind) -> usize {
    match kind {
        ConstraintKind::Point => 0,
        ConstraintKind::Fixture => 1,
        ConstraintKind::Belt => 2,
        ConstraintKind::Table => 3,
    }
}

impl<T> Index<ConstraintKind> for PerKind<T> {
    type Output = T;

    fn index(&self, kind: ConstraintKind) -> &T {
        &self.0[slot(kind)]
    }
}

impl<T> IndexMut<ConstraintKind> for PerKind<T> {
    fn index_mut(&mut self, kind: ConstraintKind) -> &mut T {
        &mut self.0[slot(kind)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_kind_has_its_own_value_and_the_form_is_an_array() {
        let mut counts = PerKind::<u64>::default();
        counts[ConstraintKind::Belt] += 2;
        counts[ConstraintKind::Fixture] += 1;
        assert_eq!(counts[ConstraintKind::Point], 0);
        assert_eq!(counts[ConstraintKind::Table], 0);
        assert_eq!(serde_json::to_string(&counts).unwrap(), "[0,1,2,0]");
        let back: PerKind<u64> = serde_json::from_str("[0,1,2,0]").unwrap();
        assert_eq!(back, counts);
    }
}
