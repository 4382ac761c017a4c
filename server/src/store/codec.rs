//! The on-disk encoding of a pose event: fixed-width little-endian fields,
//! versioned by the store's schema version.
//!
//! | bytes | field |
//! |---|---|
//! | 1 | action code |
//! | 8 | time, ns since the Unix epoch (i64) |
//! | 56 | x y z qx qy qz qw (f64) |
//! | 2 + n | object type (u16 length, UTF-8) |
//! | 2 + n | source (u16 length, UTF-8) |

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use crate::events::{Action, EventId, ObjectType, PoseEvent, StoredEvent, Timestamp};

use super::StoreError;

/// The big-endian key of an event id, so sled's order is id order.
#[must_use]
pub fn event_key(id: EventId) -> [u8; 8] {
    id.0.to_be_bytes()
}

/// The key of an event in the per-type index: `type ‖ 0x00 ‖ id` (id
/// big-endian). A type holds no control characters, so the zero ends it: one
/// type's keys never fall inside another's prefix, and within a type they are
/// in id order.
#[must_use]
pub fn type_index_key(object_type: &[u8], id: EventId) -> Vec<u8> {
    let mut key = type_index_prefix(object_type);
    key.extend_from_slice(&event_key(id));
    key
}

/// The prefix every index key of `object_type` starts with.
#[must_use]
pub fn type_index_prefix(object_type: &[u8]) -> Vec<u8> {
    let mut key = Vec::with_capacity(object_type.len() + 9);
    key.extend_from_slice(object_type);
    key.push(0);
    key
}

/// The event id at the end of a per-type index key.
pub fn decode_type_index_key(key: &[u8]) -> Result<EventId, StoreError> {
    let at = key
        .len()
        .checked_sub(8)
        .ok_or_else(|| StoreError::Corrupt(format!("type index key of {} bytes", key.len())))?;
    decode_key(&key[at..])
}

pub fn decode_key(key: &[u8]) -> Result<EventId, StoreError> {
    let bytes: [u8; 8] = key.try_into().map_err(|_| {
        StoreError::Corrupt(format!("event key of {} bytes, expected 8", key.len()))
    })?;
    Ok(EventId(u64::from_be_bytes(bytes)))
}

pub fn encode_event(event: &PoseEvent, out: &mut Vec<u8>) {
    out.clear();
    out.push(event.action.code());
    out.extend_from_slice(&event.time.0.to_le_bytes());
    let t = event.world_from_object.translation.vector;
    let q = event.world_from_object.rotation.quaternion().coords; // (x, y, z, w)
    for v in [t.x, t.y, t.z, q.x, q.y, q.z, q.w] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    for s in [event.object_type.as_str(), event.source.as_str()] {
        // Both are validated to be far below u16::MAX bytes.
        let len = u16::try_from(s.len()).unwrap_or(u16::MAX);
        out.extend_from_slice(&len.to_le_bytes());
        out.extend_from_slice(&s.as_bytes()[..usize::from(len)]);
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    id: EventId,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], StoreError> {
        if self.bytes.len() < n {
            return Err(StoreError::Corrupt(format!(
                "event {} is truncated",
                self.id.0
            )));
        }
        let (head, tail) = self.bytes.split_at(n);
        self.bytes = tail;
        Ok(head)
    }
    fn array<const N: usize>(&mut self) -> Result<[u8; N], StoreError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }
    fn f64(&mut self) -> Result<f64, StoreError> {
        Ok(f64::from_le_bytes(self.array()?))
    }
    fn string(&mut self) -> Result<String, StoreError> {
        let len = usize::from(u16::from_le_bytes(self.array()?));
        let bytes = self.take(len)?;
        String::from_utf8(bytes.to_vec())
            .map_err(|_| StoreError::Corrupt(format!("event {} holds invalid UTF-8", self.id.0)))
    }
}

pub fn decode_event(id: EventId, bytes: &[u8]) -> Result<StoredEvent, StoreError> {
    let mut r = Reader { bytes, id };
    let [code] = r.array::<1>()?;
    let action = Action::from_code(code).ok_or_else(|| {
        StoreError::Corrupt(format!("event {} has unknown action code {code}", id.0))
    })?;
    let time = Timestamp(i64::from_le_bytes(r.array()?));
    let mut v = [0.0; 7];
    for slot in &mut v {
        *slot = r.f64()?;
    }
    let object_type = ObjectType::try_new(r.string()?)
        .map_err(|e| StoreError::Corrupt(format!("event {} object type {e}", id.0)))?;
    let source = r.string()?;
    let world_from_object = Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::new_unchecked(Quaternion::new(v[6], v[3], v[4], v[5])),
    );
    Ok(StoredEvent {
        id,
        event: PoseEvent {
            object_type,
            world_from_object,
            action,
            time,
            source,
        },
    })
}

/// Reads only the object type and time of an encoded event, for filtering
/// scans without decoding the rest.
pub fn peek_type_and_time(bytes: &[u8]) -> Option<(&[u8], Timestamp)> {
    let time = Timestamp(i64::from_le_bytes(bytes.get(1..9)?.try_into().ok()?));
    let len = usize::from(u16::from_le_bytes(bytes.get(65..67)?.try_into().ok()?));
    Some((bytes.get(67..67 + len)?, time))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::events::try_pose;

    #[test]
    fn event_round_trips_bit_for_bit() {
        let event = PoseEvent {
            object_type: ObjectType::try_new("rotorcap").unwrap(),
            world_from_object: try_pose([0.1, -2.5, 0.75], [0.0, 0.0, 0.3826834, 0.9238795])
                .unwrap(),
            action: Action::Place,
            time: Timestamp(1_700_000_000_123_456_789),
            source: "cell-1".into(),
        };
        let mut buf = Vec::new();
        encode_event(&event, &mut buf);
        let back = decode_event(EventId(7), &buf).unwrap();
        assert_eq!(back.id, EventId(7));
        assert_eq!(back.event, event);
        let (ty, time) = peek_type_and_time(&buf).unwrap();
        assert_eq!(ty, b"rotorcap");
        assert_eq!(time, event.time);
    }

    #[test]
    fn truncated_bytes_are_corrupt_not_a_panic() {
        let event = PoseEvent {
            object_type: ObjectType::try_new("a").unwrap(),
            world_from_object: Isometry3::identity(),
            action: Action::Pick,
            time: Timestamp(0),
            source: String::new(),
        };
        let mut buf = Vec::new();
        encode_event(&event, &mut buf);
        for n in 0..buf.len() {
            assert!(decode_event(EventId(1), &buf[..n]).is_err());
        }
        assert_eq!(decode_key(&event_key(EventId(42))).unwrap(), EventId(42));
    }

    #[test]
    fn type_index_keys_sort_by_type_then_id_and_never_overlap() {
        let a1 = type_index_key(b"a", EventId(1));
        let a300 = type_index_key(b"a", EventId(300));
        let ab0 = type_index_key(b"ab", EventId(0));
        assert!(a1 < a300, "id order within a type");
        assert!(a300 < ab0, "every key of \"a\" sorts before \"ab\"");
        assert!(a300.starts_with(&type_index_prefix(b"a")));
        assert!(!ab0.starts_with(&type_index_prefix(b"a")));
        assert_eq!(decode_type_index_key(&a300).unwrap(), EventId(300));
        assert!(decode_type_index_key(b"short").is_err());
    }
}
