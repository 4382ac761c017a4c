//! The one mapping from domain errors to gRPC status codes.

use tonic::Status;

use crate::engine::EngineError;
use crate::learner::LearnerError;
use crate::mesh::MeshError;
use crate::models::ModelRegistryError;
use crate::place::PlaceError;
use crate::store::StoreError;

impl From<EngineError> for Status {
    fn from(e: EngineError) -> Self {
        match e {
            EngineError::Learner(l @ LearnerError::UnknownStablePose(..)) => {
                Status::invalid_argument(format!(
                    "locus.v1.DeclareConstraintRequest.constraint.stable_pose_id: {l}"
                ))
            }
            EngineError::Learner(l) => Status::invalid_argument(l.to_string()),
            EngineError::UnknownObjectType(_) => Status::not_found(e.to_string()),
            EngineError::Poisoned => Status::internal(e.to_string()),
            EngineError::NoConstraints(_) => Status::failed_precondition(e.to_string()),
            EngineError::Cancelled(_) => Status::cancelled(e.to_string()),
            EngineError::Limit(_) => Status::resource_exhausted(e.to_string()),
            EngineError::Place(p) => match p {
                PlaceError::NoTarget(_) => Status::not_found(p.to_string()),
                PlaceError::NoFreeSlot { .. } => Status::failed_precondition(p.to_string()),
            },
            EngineError::Model(m) => match m {
                ModelRegistryError::Unknown(_) => Status::not_found(m.to_string()),
                ModelRegistryError::Mesh(MeshError::TooManyTriangles { .. }) => {
                    Status::resource_exhausted(format!("locus.v1.RegisterModelRequest.mesh: {m}"))
                }
                ModelRegistryError::NoSource(_) => Status::failed_precondition(m.to_string()),
                ModelRegistryError::Mesh(_) | ModelRegistryError::Model(_) => {
                    Status::invalid_argument(format!("locus.v1.RegisterModelRequest.mesh: {m}"))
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
