//! The one mapping from domain errors to gRPC status codes.

use locus_proto::v1 as pb;
use tonic::Status;

use crate::depth::DepthError;
use crate::engine::{EngineError, Limited};
use crate::learner::LearnerError;
use crate::mesh::MeshError;
use crate::model_registry::ModelRegistryError;
use crate::place::PlaceError;
use crate::store::StoreError;

use super::convert::field;

impl From<EngineError> for Status {
    fn from(e: EngineError) -> Self {
        match e {
            EngineError::Learner(l @ LearnerError::UnknownStablePose(..)) => {
                Status::invalid_argument(format!(
                    "{}: {l}",
                    field::<pb::DeclareConstraintRequest>("constraint.stable_pose_id")
                ))
            }
            EngineError::Learner(l) => Status::invalid_argument(l.to_string()),
            EngineError::UnknownObjectType(_) => Status::not_found(e.to_string()),
            EngineError::Poisoned => Status::internal(e.to_string()),
            EngineError::NoConstraints(_) => Status::failed_precondition(e.to_string()),
            EngineError::Cancelled(_) => Status::cancelled(e.to_string()),
            EngineError::Limit { what, current, max } => {
                Status::resource_exhausted(limit_message(&what, current, max))
            }
            EngineError::Place(p) => match p {
                PlaceError::NoTarget(_) => Status::not_found(p.to_string()),
                PlaceError::NoFreeSlot { .. } => Status::failed_precondition(p.to_string()),
            },
            EngineError::Model(m) => match m {
                ModelRegistryError::Unknown(_) => Status::not_found(m.to_string()),
                ModelRegistryError::Mesh(MeshError::TooManyTriangles { .. }) => {
                    Status::resource_exhausted(format!(
                        "{}: {m}",
                        field::<pb::RegisterModelRequest>("mesh")
                    ))
                }
                ModelRegistryError::NoSource(_) => Status::failed_precondition(m.to_string()),
                ModelRegistryError::Mesh(_) | ModelRegistryError::Model(_) => {
                    Status::invalid_argument(format!(
                        "{}: {m}",
                        field::<pb::RegisterModelRequest>("mesh")
                    ))
                }
                ModelRegistryError::Store(s) => Status::from(EngineError::Store(s)),
            },
            EngineError::Store(s) => match s {
                StoreError::Closed => Status::unavailable(s.to_string()),
                StoreError::Corrupt(_) => Status::data_loss(s.to_string()),
                StoreError::Io(_) => Status::unavailable(s.to_string()),
                StoreError::Open { .. } | StoreError::SchemaVersion { .. } => {
                    Status::failed_precondition(s.to_string())
                }
            },
        }
    }
}

/// A depth image that cannot be read: INVALID_ARGUMENT naming the field
/// under `field` (`locus.v1.LocateRequest.depth`), or RESOURCE_EXHAUSTED
/// past `--max-points`.
pub(super) fn depth_status(e: &DepthError, field: &str) -> Status {
    match e {
        DepthError::TooManyPixels { .. } => {
            Status::resource_exhausted(format!("{field}.{}: {e}", e.field()))
        }
        DepthError::UnknownEncoding(_)
        | DepthError::Empty { .. }
        | DepthError::StepTooSmall { .. }
        | DepthError::DataSize { .. }
        | DepthError::BadIntrinsic { .. }
        | DepthError::Distorted { .. } => {
            Status::invalid_argument(format!("{field}.{}: {e}", e.field()))
        }
    }
}

/// A store limit in the words of the server's flags and RPCs.
fn limit_message(what: &Limited, current: usize, max: usize) -> String {
    match what {
        Limited::Models => format!(
            "the store holds {current} models, the most --max-models allows ({max}); \
             ForgetObject one first"
        ),
        Limited::ObjectTypes { new } => format!(
            "object type {new:?} would be type {} of a store limited to {max} \
             (--max-object-types); ForgetObject unused types first",
            current + 1
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_store_limit_is_resource_exhausted_in_the_words_of_the_flags() {
        let s = Status::from(EngineError::Limit {
            what: Limited::Models,
            current: 64,
            max: 64,
        });
        assert_eq!(s.code(), tonic::Code::ResourceExhausted);
        assert!(s.message().contains("holds 64 models"), "{}", s.message());
        assert!(
            s.message().contains("--max-models allows (64)"),
            "{}",
            s.message()
        );
        let s = Status::from(EngineError::Limit {
            what: Limited::ObjectTypes { new: "gear".into() },
            current: 3,
            max: 3,
        });
        assert_eq!(s.code(), tonic::Code::ResourceExhausted);
        assert!(
            s.message()
                .starts_with("object type \"gear\" would be type 4 of a store limited to 3"),
            "{}",
            s.message()
        );
        assert!(
            s.message().contains("--max-object-types"),
            "{}",
            s.message()
        );
    }
}
