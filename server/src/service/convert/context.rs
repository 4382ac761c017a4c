//! `locus.v1.Context` at the door: each request becomes its domain query by
//! `TryFrom`, destructuring every field, so a field added to the proto
//! breaks the build here until it is handled; and each answer goes back to
//! proto.
//!
//! `ListObjectConfigsRequest` and `PingRequest` have no fields: their
//! handlers destructure them (`{}`) and have nothing to convert.

use locus_proto::v1 as pb;

use crate::constraints::{ConstraintKind, Role};
use crate::engine::{Forgotten, ListedConstraint};
use crate::events::{Compact, EventId, ObjectType, PoseEvent, Timestamp};
use crate::stable_pose::StablePose;
use crate::stable_pose::predicted::PredictedStablePoses;
use crate::store::{EventPage, EventQuery};

use super::{Checked, Declaration, FieldViolation, field};

/// Events a ListEvents returns when `page_size` is 0.
const DEFAULT_PAGE_SIZE: u32 = 100;
/// The most events a ListEvents may ask for.
const MAX_PAGE_SIZE: u32 = 1000;
/// The largest per-type ε a ConfigureObject may set, metres.
const MAX_CONFIGURED_EPSILON: f64 = 10.0;

// ---- RecordEvent, RecordEvents --------------------------------------------------

/// A recorded event, validated; an event without a time is stamped now.
impl TryFrom<pb::RecordEventRequest> for PoseEvent {
    type Error = FieldViolation;

    fn try_from(request: pb::RecordEventRequest) -> Checked<Self> {
        let pb::RecordEventRequest { event } = request;
        let parent = || field::<pb::RecordEventRequest>("event");
        let event = event.ok_or_else(|| FieldViolation::new(parent(), "is required"))?;
        super::pose_event_at(event, &parent, Timestamp::now())
    }
}

// ---- ListEvents -----------------------------------------------------------------

impl TryFrom<pb::ListEventsRequest> for EventQuery {
    type Error = FieldViolation;

    fn try_from(request: pb::ListEventsRequest) -> Checked<Self> {
        let pb::ListEventsRequest {
            object_type,
            page_size,
            page_token,
            since,
            until,
        } = request;
        let f = field::<pb::ListEventsRequest>;
        let object_type = super::optional_object_type(&object_type, &f("object_type"))?;
        let limit = match page_size {
            0 => DEFAULT_PAGE_SIZE,
            n if n <= MAX_PAGE_SIZE => n,
            n => {
                return Err(FieldViolation::new(
                    f("page_size"),
                    format!("{n} is above the limit of {MAX_PAGE_SIZE}"),
                ));
            }
        };
        let since = since
            .map(|t| super::timestamp(&t, &f("since")))
            .transpose()?;
        let until = until
            .map(|t| super::timestamp(&t, &f("until")))
            .transpose()?;
        Ok(Self {
            object_type,
            after: decode_page_token(&page_token)?,
            since,
            until,
            limit: limit as usize,
        })
    }
}

/// The opaque page token is the last listed id, prefixed to keep clients from
/// treating it as a number.
fn encode_page_token(after: EventId) -> String {
    format!("after-{}", after.0)
}

fn decode_page_token(token: &str) -> Checked<Option<EventId>> {
    if token.is_empty() {
        return Ok(None);
    }
    token
        .strip_prefix("after-")
        .and_then(|n| n.parse::<u64>().ok())
        .map(|n| Some(EventId(n)))
        .ok_or_else(|| {
            FieldViolation::new(
                field::<pb::ListEventsRequest>("page_token"),
                "is not a token from a previous ListEventsResponse",
            )
        })
}

pub fn list_events_response(page: &EventPage) -> pb::ListEventsResponse {
    let EventPage { events, next_after } = page;
    pb::ListEventsResponse {
        events: events
            .iter()
            .map(|e| pb::StoredEvent {
                event_id: e.id.0,
                event: Some(super::pose_event_to_proto(&e.event)),
            })
            .collect(),
        next_page_token: next_after.map(encode_page_token).unwrap_or_default(),
    }
}

// ---- ListConstraints, WatchConstraints ------------------------------------------

/// Which constraints a ListConstraints shows.
pub struct ConstraintFilter {
    /// `None`: every object type.
    pub object_type: Option<ObjectType>,
    /// `None`: every kind.
    pub kind: Option<ConstraintKind>,
    /// `None`: every role.
    pub role: Option<Role>,
    pub include_retired: bool,
}

impl TryFrom<pb::ListConstraintsRequest> for ConstraintFilter {
    type Error = FieldViolation;

    fn try_from(request: pb::ListConstraintsRequest) -> Checked<Self> {
        let pb::ListConstraintsRequest {
            object_type,
            kind,
            include_retired,
            role,
        } = request;
        let f = field::<pb::ListConstraintsRequest>;
        Ok(Self {
            object_type: super::optional_object_type(&object_type, &f("object_type"))?,
            kind: super::kind_filter(kind, &f("kind"))?,
            role: super::role_filter(role, &f("role"))?,
            include_retired,
        })
    }
}

impl ConstraintFilter {
    /// Whether a listed constraint (already of the object type and
    /// retirement asked for) is of the kind and role asked for.
    #[must_use]
    pub fn admits(&self, listed: &ListedConstraint) -> bool {
        self.kind.is_none_or(|k| listed.constraint.kind() == k)
            && self.role.is_none_or(|r| listed.constraint.role == r)
    }
}

/// A listed constraint with what only the engine knows: the crop's ε and
/// whether its region is provisional.
pub fn listed_constraint_to_proto(listed: &ListedConstraint) -> pb::Constraint {
    pb::Constraint {
        crop_epsilon: listed.crop_epsilon.unwrap_or(0.0),
        provisional: listed.provisional,
        ..super::constraint_to_proto(&listed.constraint)
    }
}

/// What a WatchConstraints asks for.
pub struct ConstraintWatch {
    /// `None`: every object type.
    pub object_type: Option<ObjectType>,
    /// Send every live constraint as CREATED before the changes.
    pub send_initial: bool,
}

impl TryFrom<pb::WatchConstraintsRequest> for ConstraintWatch {
    type Error = FieldViolation;

    fn try_from(request: pb::WatchConstraintsRequest) -> Checked<Self> {
        let pb::WatchConstraintsRequest {
            object_type,
            send_initial,
        } = request;
        Ok(Self {
            object_type: super::optional_object_type(
                &object_type,
                &field::<pb::WatchConstraintsRequest>("object_type"),
            )?,
            send_initial,
        })
    }
}

// ---- DeclareConstraint ----------------------------------------------------------

impl TryFrom<pb::DeclareConstraintRequest> for Declaration {
    type Error = FieldViolation;

    fn try_from(request: pb::DeclareConstraintRequest) -> Checked<Self> {
        let pb::DeclareConstraintRequest { constraint } = request;
        let parent = field::<pb::DeclareConstraintRequest>("constraint");
        super::declaration(super::required(&constraint, &parent)?, &parent)
    }
}

// ---- GetStablePoses -------------------------------------------------------------

/// What a GetStablePoses asks for: the stable poses of one type.
pub struct StablePosesQuery {
    pub object_type: ObjectType,
}

impl TryFrom<pb::GetStablePosesRequest> for StablePosesQuery {
    type Error = FieldViolation;

    fn try_from(request: pb::GetStablePosesRequest) -> Checked<Self> {
        let pb::GetStablePosesRequest { object_type } = request;
        Ok(Self {
            object_type: super::object_type(
                &object_type,
                &field::<pb::GetStablePosesRequest>("object_type"),
            )?,
        })
    }
}

/// The learned stable poses of `object_type`, each matched against the
/// predicted ones within `tolerance` rad.
pub fn learned_stable_poses_to_proto(
    object_type: &ObjectType,
    learned: &[StablePose],
    predicted: Option<&PredictedStablePoses>,
    tolerance: f64,
) -> Vec<pb::StablePose> {
    learned
        .iter()
        .map(|p| {
            let matched = predicted.and_then(|m| m.matches_axis(&p.axis_in_object, tolerance));
            super::stable_pose_to_proto(object_type.as_str(), p, matched)
        })
        .collect()
}

/// The learned stable poses (from [`learned_stable_poses_to_proto`]) and
/// the predicted ones, with the part's symmetry, when a model is registered.
pub fn stable_poses_response(
    object_type: &ObjectType,
    stable_poses: Vec<pb::StablePose>,
    predicted: Option<&PredictedStablePoses>,
) -> pb::GetStablePosesResponse {
    let label = object_type.as_str();
    let (predicted_stable_poses, symmetry, prediction_note) = match predicted {
        Some(m) => (
            (0..m.poses().len())
                .filter_map(|i| super::predicted_stable_pose_to_proto(label, m, i))
                .collect(),
            Some(super::symmetry_to_proto(m.symmetry())),
            m.note().unwrap_or_default().to_owned(),
        ),
        None => (
            Vec::new(),
            None,
            format!("no model is registered for object type {object_type:?}"),
        ),
    };
    pb::GetStablePosesResponse {
        stable_poses,
        predicted_stable_poses,
        symmetry,
        prediction_note,
    }
}

// ---- ForgetObject ---------------------------------------------------------------

/// What a ForgetObject asks for: every trace of one type.
pub struct ObjectForget {
    pub object_type: ObjectType,
}

impl TryFrom<pb::ForgetObjectRequest> for ObjectForget {
    type Error = FieldViolation;

    fn try_from(request: pb::ForgetObjectRequest) -> Checked<Self> {
        let pb::ForgetObjectRequest { object_type } = request;
        Ok(Self {
            object_type: super::object_type(
                &object_type,
                &field::<pb::ForgetObjectRequest>("object_type"),
            )?,
        })
    }
}

pub fn forgotten_to_proto(forgotten: Forgotten) -> pb::ForgetObjectResponse {
    let Forgotten {
        events,
        constraints,
        blacklist_entries,
    } = forgotten;
    pb::ForgetObjectResponse {
        events_removed: events,
        constraints_removed: constraints,
        blacklist_entries_removed: blacklist_entries,
    }
}

// ---- ConfigureObject ------------------------------------------------------------

/// What a ConfigureObject asks for: a type's ε, or (`None`) back to the
/// default.
pub struct ObjectConfiguration {
    pub object_type: ObjectType,
    pub epsilon: Option<f64>,
}

impl TryFrom<pb::ConfigureObjectRequest> for ObjectConfiguration {
    type Error = FieldViolation;

    fn try_from(request: pb::ConfigureObjectRequest) -> Checked<Self> {
        let pb::ConfigureObjectRequest {
            object_type,
            epsilon,
        } = request;
        let f = field::<pb::ConfigureObjectRequest>;
        let object_type = super::object_type(&object_type, &f("object_type"))?;
        let epsilon = match epsilon {
            0.0 => None,
            e if e.is_finite() && e > 0.0 && e <= MAX_CONFIGURED_EPSILON => Some(e),
            e => {
                return Err(FieldViolation::new(
                    f("epsilon"),
                    format!("{} is not in (0, 10] m", Compact(e)),
                ));
            }
        };
        Ok(Self {
            object_type,
            epsilon,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn page_tokens_round_trip_and_garbage_is_rejected() {
        assert_eq!(
            decode_page_token(&encode_page_token(EventId(42))).unwrap(),
            Some(EventId(42))
        );
        assert_eq!(decode_page_token("").unwrap(), None);
        let err = decode_page_token("42").unwrap_err();
        assert_eq!(err.field, "locus.v1.ListEventsRequest.page_token");
    }

    #[test]
    fn a_listing_takes_defaults_and_names_the_field_it_breaks() {
        let q = EventQuery::try_from(pb::ListEventsRequest::default()).unwrap();
        assert_eq!(q.limit, DEFAULT_PAGE_SIZE as usize);
        assert!(q.object_type.is_none() && q.after.is_none());
        let e = EventQuery::try_from(pb::ListEventsRequest {
            page_size: MAX_PAGE_SIZE + 1,
            ..Default::default()
        })
        .err()
        .unwrap();
        assert_eq!(e.field, "locus.v1.ListEventsRequest.page_size");
        let e = ConstraintFilter::try_from(pb::ListConstraintsRequest {
            kind: 42,
            ..Default::default()
        })
        .err()
        .unwrap();
        assert_eq!(e.field, "locus.v1.ListConstraintsRequest.kind");
    }

    #[test]
    fn a_configured_epsilon_is_zero_for_the_default_or_in_range() {
        let configure = |epsilon: f64| {
            ObjectConfiguration::try_from(pb::ConfigureObjectRequest {
                object_type: "cube".into(),
                epsilon,
            })
        };
        assert_eq!(configure(0.0).unwrap().epsilon, None);
        assert_eq!(configure(0.05).unwrap().epsilon, Some(0.05));
        for bad in [-0.1, 10.5, f64::NAN, f64::INFINITY] {
            let e = configure(bad).err().unwrap();
            assert_eq!(e.field, "locus.v1.ConfigureObjectRequest.epsilon", "{bad}");
        }
    }

    #[test]
    fn a_request_without_its_message_names_it() {
        let e = PoseEvent::try_from(pb::RecordEventRequest { event: None })
            .err()
            .unwrap();
        assert_eq!(e.field, "locus.v1.RecordEventRequest.event");
        let e = Declaration::try_from(pb::DeclareConstraintRequest { constraint: None })
            .err()
            .unwrap();
        assert_eq!(e.field, "locus.v1.DeclareConstraintRequest.constraint");
    }
}
