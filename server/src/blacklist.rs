//! Poses that failed (paper IV: "false-positives are blacklisted in order to
//! avoid repeated detections of the same false positive"). Each entry drops
//! detections of its object type near its *pose* — position and orientation,
//! modulo the part's symmetry — until it expires.
//!
//! Entries persist one key each in the store's blacklist keyspace, keyed
//! `object type · 0x00 · sequence number (u64, big-endian)`, so a failure
//! report writes one small value and a type's entries are one prefix.
//! Expired entries are purged when an entry is added, when a lookup meets
//! them, and at open; each type keeps at most `max_per_type` entries, the
//! oldest going first.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::events::{ObjectType, Timestamp};
use crate::locate::PreparedModel;
use crate::store::{Store, StoreError};

/// Entries kept per object type unless configured (`--max-blacklist-entries`):
/// a failed pick every second for the default 10-minute TTL is 600.
pub const DEFAULT_MAX_PER_TYPE: usize = 1000;
/// Detections closer than this to a failed pose are dropped unless the
/// request says otherwise, metres.
pub const DEFAULT_RADIUS: f64 = 0.02;
/// … and whose orientation differs from it by less than this, radians (15°).
pub const DEFAULT_ANGLE: f64 = 15.0 * std::f64::consts::PI / 180.0;
/// How long an entry lasts unless the request says otherwise, seconds.
pub const DEFAULT_TTL_S: f64 = 600.0;
/// The single JSON value that held the whole blacklist before entries had
/// their own keys; converted and deleted at open.
const OLD_BLOB_KEY: &str = "blacklist";

/// A failed action's pose and how much around it is blacklisted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BlacklistEntry {
    pub object_type: ObjectType,
    /// The pose that failed, as detected.
    pub world_from_object: Isometry3<f64>,
    /// Metres, > 0.
    pub radius: f64,
    /// Radians, in (0, π]; π matches every orientation (a position-only
    /// entry).
    pub angle: f64,
    pub expires: Timestamp,
}

/// How a part's poses repeat, for the orientation test of an entry.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PoseSymmetry {
    /// Every rotation is a different pose: compare whole rotations.
    None,
    /// Continuous rotational symmetry about `axis` through `point` (object
    /// frame): poses that differ by a turn about it are the same pose, so
    /// compare the axis direction in the world and the position of `point`.
    Axis {
        axis: Unit<Vector3<f64>>,
        point: Point3<f64>,
    },
}

impl PoseSymmetry {
    /// The symmetry the estimator itself uses: a model with a symmetry axis
    /// and no points that break it (a plain cylinder) is `Axis`. A model
    /// that is only nearly symmetric (its yaw is fixed by distinctive points,
    /// like the rotorcap's boss) is `None`: its yaw is part of the pose. A
    /// discrete symmetry (a square, a hexagon) is not detected, so it counts
    /// as none: an entry then matches only the yaw it was reported at.
    #[must_use]
    pub fn of(model: &PreparedModel) -> Self {
        match (model.symmetry_axis(), model.symmetry_axis_point()) {
            (Some(axis), Some(point)) if model.distinctive_points() == 0 => Self::Axis {
                axis: Unit::new_normalize(axis.into_inner().cast::<f64>()),
                point: point.cast::<f64>(),
            },
            _ => Self::None,
        }
    }

    /// (distance in metres, angle in radians) between two poses of the part,
    /// world frame: `None` compares the origins and the rotation angle of
    /// R_a⁻¹ R_b; `Axis` compares the axis points and the angle between the
    /// world axis directions R_a·a and R_b·a.
    #[must_use]
    pub fn difference(&self, a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
        match self {
            Self::None => (
                (a.translation.vector - b.translation.vector).norm(),
                a.rotation.angle_to(&b.rotation),
            ),
            Self::Axis { axis, point } => (
                (a * point - b * point).norm(),
                (a.rotation * axis.into_inner()).angle(&(b.rotation * axis.into_inner())),
            ),
        }
    }
}

impl BlacklistEntry {
    /// A position-only entry (as stored before entries had orientations).
    #[must_use]
    pub fn at_position(
        object_type: ObjectType,
        position: Point3<f64>,
        radius: f64,
        expires: Timestamp,
    ) -> Self {
        Self {
            object_type,
            world_from_object: Isometry3::from_parts(
                Translation3::from(position.coords),
                UnitQuaternion::identity(),
            ),
            radius,
            angle: std::f64::consts::PI,
            expires,
        }
    }

    /// Whether `pose` (world_from_object) is this entry's pose, within its
    /// radius and angle, for a part of this symmetry.
    #[must_use]
    pub fn matches(&self, pose: &Isometry3<f64>, symmetry: &PoseSymmetry) -> bool {
        let (distance, angle) = symmetry.difference(&self.world_from_object, pose);
        distance < self.radius && angle <= self.angle
    }
}

/// The blacklist as stored before per-entry keys: position only.
#[derive(Deserialize)]
struct OldEntry {
    object_type: ObjectType,
    position: Point3<f64>,
    radius: f64,
    expires: Timestamp,
}

struct Stored {
    seq: u64,
    entry: BlacklistEntry,
}

#[derive(Default)]
struct Live {
    /// Each type's entries, oldest (lowest sequence number) first.
    by_type: HashMap<ObjectType, VecDeque<Stored>>,
    next_seq: u64,
    /// Keys dropped from memory by a lookup, deleted from the store with the
    /// next write.
    stale: Vec<Vec<u8>>,
}

pub struct Blacklist {
    store: Arc<dyn Store>,
    max_per_type: usize,
    live: Mutex<Live>,
}

fn key(object_type: &ObjectType, seq: u64) -> Vec<u8> {
    // Object types hold no control characters, so 0x00 ends the prefix.
    let mut k = Vec::with_capacity(object_type.as_str().len() + 9);
    k.extend_from_slice(object_type.as_str().as_bytes());
    k.push(0);
    k.extend_from_slice(&seq.to_be_bytes());
    k
}

/// The sequence number at the end of a key (whose prefix [`Blacklist::open`]
/// checks against the entry).
fn seq_of(key: &[u8]) -> Option<u64> {
    let tail = key.len().checked_sub(8)?;
    <[u8; 8]>::try_from(&key[tail..])
        .ok()
        .map(u64::from_be_bytes)
}

fn encode(entry: &BlacklistEntry) -> Result<Vec<u8>, StoreError> {
    serde_json::to_vec(entry).map_err(|e| StoreError::Io(format!("cannot encode an entry: {e}")))
}

impl Blacklist {
    /// Loads the live entries and purges expired ones; at most
    /// `max_per_type` (≥ 1) per type are kept, the newest. A store written
    /// before entries had their own keys holds the whole list as one value:
    /// its live entries are converted (position only, as they were) and the
    /// value deleted.
    pub fn open(
        store: Arc<dyn Store>,
        max_per_type: usize,
        now: Timestamp,
    ) -> Result<Self, StoreError> {
        let max_per_type = max_per_type.max(1);
        let (mut live, mut remove) = read_entries(store.as_ref(), now)?;
        // Keys iterate in order, so each type's entries are oldest first.
        let old_blob = store.get_blob(OLD_BLOB_KEY)?;
        let mut insert = match &old_blob {
            Some(bytes) => convert_old_blob(bytes, now, &mut live)?,
            None => Vec::new(),
        };
        for q in live.by_type.values_mut() {
            while q.len() > max_per_type {
                if let Some(s) = q.pop_front() {
                    let k = key(&s.entry.object_type, s.seq);
                    // A converted entry is not stored yet.
                    insert.retain(|(ik, _)| ik != &k);
                    remove.push(k);
                }
            }
        }
        if !insert.is_empty() || !remove.is_empty() {
            store.update_blacklist(&insert, &remove)?;
        }
        // Deleted once its entries are stored: a stop in between converts
        // it again, which only duplicates short-lived entries.
        if old_blob.is_some() {
            store.put_blob(OLD_BLOB_KEY, None)?;
        }
        Ok(Self {
            store,
            max_per_type,
            live: Mutex::new(live),
        })
    }

    /// Adds an entry durably. On the way, expired entries of every type are
    /// purged and, past `max_per_type`, the type's oldest entries dropped.
    pub fn add(&self, entry: BlacklistEntry, now: Timestamp) -> Result<(), StoreError> {
        let mut live = self.live.lock().map_err(|_| StoreError::Closed)?;
        let Live {
            by_type,
            next_seq,
            stale,
        } = &mut *live;
        // Expired entries are ignored already: dropping them from memory
        // before the write is safe, and their keys wait in `stale` if it
        // fails.
        by_type.retain(|t, q| {
            q.retain(|s| {
                let keep = s.entry.expires > now;
                if !keep {
                    stale.push(key(t, s.seq));
                }
                keep
            });
            !q.is_empty()
        });
        let queue_len = by_type.get(&entry.object_type).map_or(0, VecDeque::len);
        let evict = (queue_len + 1).saturating_sub(self.max_per_type);
        let mut remove = stale.clone();
        if let Some(q) = by_type.get(&entry.object_type) {
            remove.extend(q.iter().take(evict).map(|s| key(&entry.object_type, s.seq)));
        }
        let seq = *next_seq;
        self.store
            .update_blacklist(&[(key(&entry.object_type, seq), encode(&entry)?)], &remove)?;
        stale.clear();
        *next_seq += 1;
        let q = by_type.entry(entry.object_type.clone()).or_default();
        q.drain(..evict.min(q.len()));
        q.push_back(Stored { seq, entry });
        Ok(())
    }

    /// True when `pose` (world_from_object) falls in a live entry of
    /// `object_type`. Expired entries met on the way are dropped.
    #[must_use]
    pub fn contains(
        &self,
        object_type: &ObjectType,
        pose: &Isometry3<f64>,
        symmetry: &PoseSymmetry,
        now: Timestamp,
    ) -> bool {
        let Ok(mut live) = self.live.lock() else {
            return false;
        };
        let Live { by_type, stale, .. } = &mut *live;
        let Some(q) = by_type.get_mut(object_type) else {
            return false;
        };
        let mut hit = false;
        q.retain(|s| {
            if s.entry.expires <= now {
                stale.push(key(object_type, s.seq));
                return false;
            }
            hit = hit || s.entry.matches(pose, symmetry);
            true
        });
        if q.is_empty() {
            by_type.remove(object_type);
        }
        hit
    }

    /// Deletes an object type's entries (ForgetObject), durably; returns how
    /// many were live.
    pub fn forget(&self, object_type: &ObjectType) -> Result<u32, StoreError> {
        let mut live = self.live.lock().map_err(|_| StoreError::Closed)?;
        let Live { by_type, stale, .. } = &mut *live;
        let mut remove = stale.clone();
        let n = by_type.get(object_type).map_or(0, |q| {
            remove.extend(q.iter().map(|s| key(object_type, s.seq)));
            q.len()
        });
        if !remove.is_empty() {
            self.store.update_blacklist(&[], &remove)?;
        }
        stale.clear();
        by_type.remove(object_type);
        Ok(u32::try_from(n).unwrap_or(u32::MAX))
    }

    /// Whether `object_type` has a live entry.
    #[must_use]
    pub fn has_type(&self, object_type: &ObjectType, now: Timestamp) -> bool {
        self.live.lock().is_ok_and(|live| {
            live.by_type
                .get(object_type)
                .is_some_and(|q| q.iter().any(|s| s.entry.expires > now))
        })
    }

    /// The object types with a live entry.
    #[must_use]
    pub fn object_types(&self, now: Timestamp) -> Vec<ObjectType> {
        self.live.lock().map_or_else(
            |_| Vec::new(),
            |live| {
                live.by_type
                    .iter()
                    .filter(|(_, q)| q.iter().any(|s| s.entry.expires > now))
                    .map(|(t, _)| t.clone())
                    .collect()
            },
        )
    }

    /// Entries held in memory (live, or expired and not yet met).
    #[must_use]
    pub fn len(&self) -> usize {
        self.live
            .lock()
            .map_or(0, |live| live.by_type.values().map(VecDeque::len).sum())
    }

    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The stored entries still live at `now`, and the keys of the others
/// (expired, unreadable, or under a key that does not match).
fn read_entries(store: &dyn Store, now: Timestamp) -> Result<(Live, Vec<Vec<u8>>), StoreError> {
    let mut live = Live::default();
    let mut remove: Vec<Vec<u8>> = Vec::new();
    let mut unreadable = 0usize;
    for (k, v) in store.blacklist_entries()? {
        let entry = serde_json::from_slice::<BlacklistEntry>(&v);
        match (seq_of(&k), entry) {
            (Some(seq), Ok(entry)) => {
                live.next_seq = live.next_seq.max(seq + 1);
                if entry.expires > now && key(&entry.object_type, seq) == k {
                    live.by_type
                        .entry(entry.object_type.clone())
                        .or_default()
                        .push_back(Stored { seq, entry });
                    continue;
                }
            }
            _ => unreadable += 1,
        }
        remove.push(k);
    }
    if unreadable > 0 {
        tracing::warn!(unreadable, "dropped unreadable blacklist entries");
    }
    Ok((live, remove))
}

/// A stored entry's key and value.
type KeyValue = (Vec<u8>, Vec<u8>);

/// The single-value blacklist of older stores: its live entries join
/// `live` and are returned as (key, value) pairs to store. An unreadable
/// one is dropped.
fn convert_old_blob(
    bytes: &[u8],
    now: Timestamp,
    live: &mut Live,
) -> Result<Vec<KeyValue>, StoreError> {
    let mut insert: Vec<KeyValue> = Vec::new();
    match serde_json::from_slice::<Vec<OldEntry>>(bytes) {
        Ok(old) => {
            let total = old.len();
            let mut kept = 0usize;
            for o in old.into_iter().filter(|o| o.expires > now) {
                let entry =
                    BlacklistEntry::at_position(o.object_type, o.position, o.radius, o.expires);
                let seq = live.next_seq;
                live.next_seq += 1;
                insert.push((key(&entry.object_type, seq), encode(&entry)?));
                live.by_type
                    .entry(entry.object_type.clone())
                    .or_default()
                    .push_back(Stored { seq, entry });
                kept += 1;
            }
            tracing::info!(
                total,
                kept,
                bytes = bytes.len(),
                "converted the single-value blacklist to one key per entry \
                 (expired entries dropped)"
            );
        }
        Err(e) => tracing::warn!(error = %e, bytes = bytes.len(),
            "the single-value blacklist is unreadable; dropped it"),
    }
    Ok(insert)
}

#[cfg(test)]
mod tests {
    use std::f64::consts::{FRAC_PI_2, PI};

    use super::*;
    use crate::store::SledStore;

    fn open(dir: &std::path::Path, max: usize) -> (Arc<dyn Store>, Blacklist) {
        let store: Arc<dyn Store> = Arc::new(SledStore::open(dir).unwrap());
        let b = Blacklist::open(store.clone(), max, Timestamp(0)).unwrap();
        (store, b)
    }

    fn pose(x: f64, axis: Vector3<f64>, angle: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(x, 0.0, 0.8),
            UnitQuaternion::from_axis_angle(&Unit::new_normalize(axis), angle),
        )
    }

    fn entry(t: &ObjectType, pose: Isometry3<f64>, expires: i64) -> BlacklistEntry {
        BlacklistEntry {
            object_type: t.clone(),
            world_from_object: pose,
            radius: 0.02,
            angle: DEFAULT_ANGLE,
            expires: Timestamp(expires),
        }
    }

    #[test]
    fn entries_match_by_type_radius_angle_and_expiry_and_persist() {
        let dir = tempfile::tempdir().unwrap();
        let cap = ObjectType::try_new("cap").unwrap();
        let z = Vector3::z();
        let none = PoseSymmetry::None;
        {
            let (_, b) = open(dir.path(), 10);
            b.add(entry(&cap, pose(1.0, z, 0.0), 100), Timestamp(0))
                .unwrap();
        }
        let (_, b) = open(dir.path(), 10);
        let at = |x, angle| pose(x, z, angle);
        assert!(b.contains(&cap, &at(1.01, 0.1), &none, Timestamp(50)));
        assert!(
            !b.contains(&cap, &at(1.03, 0.0), &none, Timestamp(50)),
            "outside the radius"
        );
        assert!(
            !b.contains(&cap, &at(1.0, FRAC_PI_2), &none, Timestamp(50)),
            "the same place at another yaw"
        );
        let other = ObjectType::try_new("gear").unwrap();
        assert!(
            !b.contains(&other, &at(1.0, 0.0), &none, Timestamp(50)),
            "another type"
        );
        assert!(b.has_type(&cap, Timestamp(50)));
        assert!(
            !b.contains(&cap, &at(1.0, 0.0), &none, Timestamp(100)),
            "expired"
        );
        assert!(b.is_empty(), "the lookup dropped the expired entry");
    }

    #[test]
    fn an_axis_symmetric_part_matches_any_turn_about_its_axis_only() {
        // Symmetric about the object's z through (0, 0.01, 0): a turn about
        // that axis moves the origin, not the part.
        let point = Point3::new(0.0, 0.01, 0.0);
        let sym = PoseSymmetry::Axis {
            axis: Vector3::z_axis(),
            point,
        };
        let failed = pose(0.5, Vector3::x(), 0.3);
        let e = BlacklistEntry {
            angle: DEFAULT_ANGLE,
            ..entry(&ObjectType::try_new("cyl").unwrap(), failed, 10)
        };
        let about_axis = |angle: f64| {
            let turn = Translation3::from(point.coords)
                * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), angle)
                * Translation3::from(-point.coords);
            failed * turn
        };
        for yaw in [0.5, 2.0, PI] {
            assert!(e.matches(&about_axis(yaw), &sym), "yaw {yaw}");
            assert!(
                !e.matches(&about_axis(yaw), &PoseSymmetry::None),
                "yaw {yaw} is another pose of an asymmetric part"
            );
        }
        // Tilting the axis by 30° is another pose even of a symmetric part.
        let tilted =
            failed * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 30f64.to_radians());
        assert!(!e.matches(&tilted, &sym));
        // An angle of π is position only.
        let anywhere = BlacklistEntry { angle: PI, ..e };
        assert!(anywhere.matches(&tilted, &PoseSymmetry::None));
    }

    #[test]
    fn each_type_keeps_its_newest_entries_and_forget_deletes_them() {
        let dir = tempfile::tempdir().unwrap();
        let cap = ObjectType::try_new("cap").unwrap();
        let gear = ObjectType::try_new("gear").unwrap();
        let none = PoseSymmetry::None;
        let z = Vector3::z();
        {
            let (store, b) = open(dir.path(), 3);
            for i in 0..5 {
                b.add(entry(&cap, pose(f64::from(i), z, 0.0), 100), Timestamp(0))
                    .unwrap();
            }
            b.add(entry(&gear, pose(0.0, z, 0.0), 100), Timestamp(0))
                .unwrap();
            assert_eq!(b.len(), 4);
            assert_eq!(store.blacklist_entries().unwrap().len(), 4, "one key each");
        }
        {
            let (_, b) = open(dir.path(), 3);
            let has = |x: f64| b.contains(&cap, &pose(x, z, 0.0), &none, Timestamp(1));
            assert!(!has(0.0) && !has(1.0), "the oldest went first");
            assert!(has(2.0) && has(3.0) && has(4.0));
        }
        // Lowering the cap at open trims what is there, oldest first.
        let (store, b) = open(dir.path(), 1);
        assert_eq!(
            store.blacklist_entries().unwrap().len(),
            2,
            "one of each type"
        );
        let has = |x: f64| b.contains(&cap, &pose(x, z, 0.0), &none, Timestamp(1));
        assert!(!has(3.0) && has(4.0));
        assert_eq!(b.forget(&cap).unwrap(), 1);
        assert!(!has(4.0));
        assert!(b.contains(&gear, &pose(0.0, z, 0.0), &none, Timestamp(1)));
        assert_eq!(store.blacklist_entries().unwrap().len(), 1);
    }

    #[test]
    fn expired_entries_are_purged_on_add_and_at_open() {
        let dir = tempfile::tempdir().unwrap();
        let cap = ObjectType::try_new("cap").unwrap();
        let z = Vector3::z();
        let store: Arc<dyn Store> = Arc::new(SledStore::open(dir.path()).unwrap());
        let b = Blacklist::open(store.clone(), 10, Timestamp(0)).unwrap();
        b.add(entry(&cap, pose(0.0, z, 0.0), 10), Timestamp(0))
            .unwrap();
        b.add(entry(&cap, pose(1.0, z, 0.0), 30), Timestamp(0))
            .unwrap();
        b.add(entry(&cap, pose(2.0, z, 0.0), 30), Timestamp(20))
            .unwrap();
        assert_eq!(store.blacklist_entries().unwrap().len(), 2);
        drop(b);
        let b = Blacklist::open(store.clone(), 10, Timestamp(40)).unwrap();
        assert!(b.is_empty());
        assert!(store.blacklist_entries().unwrap().is_empty());
    }

    #[test]
    fn the_single_value_blacklist_of_older_stores_is_converted() {
        let dir = tempfile::tempdir().unwrap();
        let store: Arc<dyn Store> = Arc::new(SledStore::open(dir.path()).unwrap());
        let old = r#"[
            {"object_type":"cap","position":[1.0,0.0,0.0],"radius":0.02,"expires":100},
            {"object_type":"cap","position":[2.0,0.0,0.0],"radius":0.02,"expires":5}
        ]"#;
        store.put_blob(OLD_BLOB_KEY, Some(old.as_bytes())).unwrap();
        let b = Blacklist::open(store.clone(), 10, Timestamp(10)).unwrap();
        assert_eq!(store.get_blob(OLD_BLOB_KEY).unwrap(), None, "deleted");
        assert_eq!(store.blacklist_entries().unwrap().len(), 1, "the live one");
        let cap = ObjectType::try_new("cap").unwrap();
        // Position only, as before: any orientation at that spot.
        let turned = pose(1.0, Vector3::x(), 2.0);
        let turned = Isometry3::from_parts(Translation3::new(1.0, 0.0, 0.0), turned.rotation);
        assert!(b.contains(&cap, &turned, &PoseSymmetry::None, Timestamp(50)));

        // An unreadable old value is dropped.
        store.put_blob(OLD_BLOB_KEY, Some(b"not json")).unwrap();
        drop(b);
        let b = Blacklist::open(store.clone(), 10, Timestamp(10)).unwrap();
        assert_eq!(store.get_blob(OLD_BLOB_KEY).unwrap(), None);
        assert_eq!(b.len(), 1);
    }
}
