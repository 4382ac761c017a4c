//! Event validation at the gRPC door: arbitrary bytes decoded with prost as a
//! `RecordEventRequest` (or, failing that, a bare `PoseEvent`), then
//! `convert::pose_event`. Never panics; an accepted event has a finite pose
//! within the cell, a unit quaternion, a valid object type, a short source
//! and a sane time, and it round-trips through the proto.
#![no_main]

use libfuzzer_sys::fuzz_target;
use locus_proto::v1 as pb;
use locus_server::events::{MAX_ABS_COORDINATE, MAX_SOURCE_BYTES, ObjectType, Timestamp};
use locus_server::service::convert;
use prost::Message;

/// A fixed "now" (2025-12-06), so runs are reproducible.
const NOW: Timestamp = Timestamp(1_765_000_000_000_000_000);
const P: &str = "locus.v1.RecordEventRequest.event";

fuzz_target!(|data: &[u8]| {
    let event = match pb::RecordEventRequest::decode(data) {
        Ok(request) => match request.event {
            Some(e) => e,
            None => return,
        },
        Err(_) => match pb::PoseEvent::decode(data) {
            Ok(e) => e,
            Err(_) => return,
        },
    };
    let Ok(valid) = convert::pose_event(&event, P, NOW) else {
        return;
    };
    let pose = &valid.world_from_object;
    let t = pose.translation.vector;
    assert!(
        t.iter()
            .all(|c| c.is_finite() && c.abs() <= MAX_ABS_COORDINATE),
        "{t:?}"
    );
    let q = pose.rotation.quaternion();
    assert!(q.coords.iter().all(|c| c.is_finite()), "{q:?}");
    assert!((q.norm() - 1.0).abs() <= 1e-6, "|q| = {}", q.norm());
    assert_eq!(
        ObjectType::try_new(valid.object_type.as_str()).as_ref(),
        Ok(&valid.object_type)
    );
    assert_eq!(valid.object_type.as_str(), event.object_type);
    assert!(valid.source.len() <= MAX_SOURCE_BYTES);
    assert!(valid.time.0 >= 0);
    assert!(valid.time.seconds_since(NOW) <= 24.0 * 3600.0);
    if event.time.is_none() {
        assert_eq!(valid.time, NOW);
    }

    // Back to the wire and in again: the same event (the quaternion is
    // renormalised, so the pose within rounding).
    let wire = convert::pose_event_to_proto(&valid);
    let bytes = pb::RecordEventRequest {
        event: Some(wire.clone()),
    }
    .encode_to_vec();
    let decoded = pb::RecordEventRequest::decode(bytes.as_slice())
        .expect("our own encoding decodes")
        .event
        .expect("event set");
    assert_eq!(decoded, wire);
    let again = convert::pose_event(&decoded, P, NOW)
        .unwrap_or_else(|e| panic!("a converted event is rejected on the way back: {e}"));
    assert_eq!(again.object_type, valid.object_type);
    assert_eq!(again.action, valid.action);
    assert_eq!(again.time, valid.time);
    assert_eq!(again.source, valid.source);
    let moved = (again.world_from_object.translation.vector - t).norm();
    let turned = again.world_from_object.rotation.angle_to(&pose.rotation);
    assert!(
        moved == 0.0 && turned <= 1e-9,
        "moved {moved}, turned {turned}"
    );
});
