//! The prepared [`Segmenter`] of each object type, kept between calls.
//!
//! Preparing one (f32 region tests and the cell grid) costs ~0.4 ms for 16
//! constraints, a tenth of segmenting a 300 k-point cloud, and the learner
//! changes the regions far less often than the cell asks for a crop: most
//! events move a constraint's support count and times, not its geometry or
//! ε. So the cache keeps the last segmenter per type with what it was built
//! from, and rebuilds only when a region changed.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use crate::constraints::{Constraint, ConstraintId, Geometry};
use crate::events::ObjectType;

use super::Segmenter;

/// What a segmenter depends on: the active constraints' ids, geometry and
/// ε, in order.
type RegionsKey = Vec<(ConstraintId, Geometry, f64)>;

fn regions_key(constraints: &[Constraint]) -> RegionsKey {
    constraints
        .iter()
        .filter(|c| !c.retired)
        .map(|c| (c.id.clone(), c.geometry.clone(), c.epsilon))
        .collect()
}

/// Per object type, the segmenter of its current regions.
#[derive(Debug, Default)]
pub struct SegmenterCache {
    entries: Mutex<HashMap<ObjectType, (RegionsKey, Arc<Segmenter>)>>,
}

impl SegmenterCache {
    /// The segmenter of `constraints` (the type's current set), prepared
    /// now only if the regions differ from the last call's.
    pub fn get(&self, object_type: &ObjectType, constraints: &[Constraint]) -> Arc<Segmenter> {
        let key = regions_key(constraints);
        let mut entries = self
            .entries
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some((built_from, segmenter)) = entries.get(object_type)
            && *built_from == key
        {
            return Arc::clone(segmenter);
        }
        // Preparing under the lock is fine: it is short, and a second caller
        // with the same new regions then reuses this one instead of
        // preparing its own.
        let segmenter = Arc::new(Segmenter::new(constraints));
        entries.insert(object_type.clone(), (key, Arc::clone(&segmenter)));
        segmenter
    }

    /// Drops the type's entry (it was forgotten).
    pub fn forget(&self, object_type: &ObjectType) {
        self.entries
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .remove(object_type);
    }

    #[cfg(test)]
    fn len(&self) -> usize {
        self.entries.lock().map_or(0, |e| e.len())
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Point3;

    use super::*;
    use crate::constraints::{PointConstraint, Provenance};
    use crate::events::Timestamp;

    fn feeder(id: &str, x: f64) -> Constraint {
        Constraint {
            id: ConstraintId(id.to_owned()),
            object_type: ObjectType::try_new("cap").expect("valid type"),
            geometry: Geometry::Point(PointConstraint {
                center: Point3::new(x, 0.0, 0.0),
            }),
            stable_pose: None,
            epsilon: 0.01,
            support: 3,
            first_seen: Timestamp(0),
            last_seen: Timestamp(0),
            origin: Provenance::Learned,
            rms_residual: 0.0,
            retired: false,
            role: crate::constraints::Role::Source,
        }
    }

    #[test]
    fn a_segmenter_is_reused_until_a_region_changes() {
        let cache = SegmenterCache::default();
        let cap = ObjectType::try_new("cap").expect("valid type");
        let mut set = vec![feeder("p1", 0.0)];
        let first = cache.get(&cap, &set);
        // New support and times move no region: the same segmenter.
        set[0].support += 10;
        set[0].last_seen = Timestamp(99);
        assert!(Arc::ptr_eq(&first, &cache.get(&cap, &set)));
        // A moved region, a new ε, a new constraint or a retired one do not.
        let mut moved = set.clone();
        moved[0] = feeder("p1", 0.2);
        let second = cache.get(&cap, &moved);
        assert!(!Arc::ptr_eq(&first, &second));
        moved[0].epsilon = 0.02;
        let third = cache.get(&cap, &moved);
        assert!(!Arc::ptr_eq(&second, &third));
        moved.push(feeder("p2", 0.5));
        let fourth = cache.get(&cap, &moved);
        assert_eq!(fourth.len(), 2);
        moved[1].retired = true;
        assert_eq!(cache.get(&cap, &moved).len(), 1);
        cache.forget(&cap);
        assert_eq!(cache.len(), 0);
    }

    #[test]
    fn each_type_keeps_its_own() {
        let cache = SegmenterCache::default();
        let (a, b) = (
            ObjectType::try_new("a").expect("valid"),
            ObjectType::try_new("b").expect("valid"),
        );
        let sa = cache.get(&a, &[feeder("p1", 0.0)]);
        let sb = cache.get(&b, &[feeder("p1", 0.0), feeder("p2", 1.0)]);
        assert_eq!((sa.len(), sb.len()), (1, 2));
        assert!(Arc::ptr_eq(&sa, &cache.get(&a, &[feeder("p1", 0.0)])));
    }
}
