//! The CAD models of the object types: parsed, prepared once for the
//! estimator, kept in memory and in the store so a restart needs no re-upload.

use std::collections::BTreeMap;
use std::sync::{Arc, RwLock};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::events::{ObjectType, Timestamp};
use crate::locate::{ModelError, ModelParams, PreparedModel};
use crate::mesh::{self, MeshError, MeshFormat, Units};
use crate::store::{Store, StoreError};

const PREFIX: &str = "model/";
/// The mesh as uploaded, kept beside the prepared model so it can be
/// exported (backups) and prepared again by a newer build.
const SOURCE_PREFIX: &str = "model-source/";
/// Bumped when [`StoredSource`]'s encoding changes.
const SOURCE_VERSION: u32 = 1;
/// Bumped when [`StoredModel`]'s encoding changes; older models must be
/// registered again.
const MODEL_VERSION: u32 = 1;

/// Why a model was refused.
#[derive(Debug, thiserror::Error)]
pub enum ModelRegistryError {
    #[error("mesh: {0}")]
    Mesh(#[from] MeshError),
    #[error("model: {0}")]
    Model(#[from] ModelError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("no model is registered for object type {0:?}; RegisterModel first")]
    Unknown(String),
    #[error(
        "the model of object type {0:?} was registered before meshes were kept, so it cannot be exported; register it again"
    )]
    NoSource(String),
}

/// The mesh an object type's model was prepared from, as uploaded.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelSource {
    pub mesh: Vec<u8>,
    pub format: MeshFormat,
    pub units: Units,
}

#[derive(Serialize, Deserialize)]
struct StoredSource {
    version: u32,
    /// 0 detect, 1 STL, 2 PLY.
    format: u8,
    /// 0 metres, 1 millimetres.
    units: u8,
    mesh: Vec<u8>,
}

impl StoredSource {
    fn new(mesh: &[u8], format: MeshFormat, units: Units) -> Self {
        Self {
            version: SOURCE_VERSION,
            format: match format {
                MeshFormat::Detect => 0,
                MeshFormat::Stl => 1,
                MeshFormat::Ply => 2,
            },
            units: match units {
                Units::Metres => 0,
                Units::Millimetres => 1,
            },
            mesh: mesh.to_vec(),
        }
    }

    fn into_source(self) -> Option<ModelSource> {
        let format = match self.format {
            0 => MeshFormat::Detect,
            1 => MeshFormat::Stl,
            2 => MeshFormat::Ply,
            _ => return None,
        };
        let units = match self.units {
            0 => Units::Metres,
            1 => Units::Millimetres,
            _ => return None,
        };
        (self.version == SOURCE_VERSION).then_some(ModelSource {
            mesh: self.mesh,
            format,
            units,
        })
    }
}

/// What ListModels shows of a model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    pub object_type: ObjectType,
    pub diameter: f64,
    pub triangles: usize,
    pub surface_points: usize,
    pub voting_points: usize,
    pub preparation_ms: f64,
    pub registered_at: Timestamp,
    pub symmetry_axis: Option<[f64; 3]>,
}

#[derive(Serialize, Deserialize)]
pub struct StoredModel {
    version: u32,
    pub info: ModelInfo,
    pub prepared: PreparedModel,
}

/// Models by object type.
pub struct ModelRegistry {
    store: Arc<dyn Store>,
    models: RwLock<BTreeMap<ObjectType, Arc<StoredModel>>>,
}

impl ModelRegistry {
    /// Loads every stored model. A model of another encoding version is
    /// skipped with a warning (register it again).
    pub fn open(store: Arc<dyn Store>) -> Result<Self, StoreError> {
        let mut models = BTreeMap::new();
        for (key, bytes) in store.blobs_with_prefix(PREFIX)? {
            match postcard::from_bytes::<StoredModel>(&bytes) {
                Ok(m) if m.version == MODEL_VERSION => {
                    models.insert(m.info.object_type.clone(), Arc::new(m));
                }
                Ok(_) | Err(_) => {
                    tracing::warn!(%key, "stored model unreadable by this build; register it again")
                }
            }
        }
        Ok(Self {
            store,
            models: RwLock::new(models),
        })
    }

    /// Parses, validates and prepares a mesh, stores it and makes it current.
    pub fn register(
        &self,
        object_type: ObjectType,
        bytes: &[u8],
        format: MeshFormat,
        units: Units,
        max_triangles: usize,
    ) -> Result<ModelInfo, ModelRegistryError> {
        let started = Instant::now();
        let mesh = mesh::parse(bytes, format, units)?;
        if mesh.triangles.len() > max_triangles {
            return Err(MeshError::TooManyTriangles {
                count: mesh.triangles.len() as u64,
                limit: max_triangles,
            }
            .into());
        }
        let prepared =
            PreparedModel::prepare(&mesh.vertices, &mesh.triangles, &ModelParams::default())?;
        let info = ModelInfo {
            object_type: object_type.clone(),
            diameter: f64::from(prepared.diameter()),
            triangles: mesh.triangles.len(),
            surface_points: prepared.surface_points(),
            voting_points: prepared.voting_points(),
            preparation_ms: started.elapsed().as_secs_f64() * 1e3,
            registered_at: Timestamp::now(),
            symmetry_axis: prepared
                .symmetry_axis()
                .map(|a| [f64::from(a.x), f64::from(a.y), f64::from(a.z)]),
        };
        let stored = StoredModel {
            version: MODEL_VERSION,
            info: info.clone(),
            prepared,
        };
        let encoded = postcard::to_stdvec(&stored)
            .map_err(|e| StoreError::Io(format!("cannot encode the model: {e}")))?;
        // The source first: a model in the store always has its source.
        let source = postcard::to_stdvec(&StoredSource::new(bytes, format, units))
            .map_err(|e| StoreError::Io(format!("cannot encode the model's mesh: {e}")))?;
        self.store
            .put_blob(&format!("{SOURCE_PREFIX}{object_type}"), Some(&source))?;
        self.store
            .put_blob(&format!("{PREFIX}{object_type}"), Some(&encoded))?;
        if let Ok(mut models) = self.models.write() {
            models.insert(object_type, Arc::new(stored));
        }
        Ok(info)
    }

    pub fn get(&self, object_type: &ObjectType) -> Result<Arc<StoredModel>, ModelRegistryError> {
        self.models
            .read()
            .ok()
            .and_then(|m| m.get(object_type).cloned())
            .ok_or_else(|| ModelRegistryError::Unknown(object_type.as_str().to_owned()))
    }

    /// The mesh the object type's model was prepared from, read from the
    /// store.
    pub fn source(&self, object_type: &ObjectType) -> Result<ModelSource, ModelRegistryError> {
        self.get(object_type)?;
        let bytes = self
            .store
            .get_blob(&format!("{SOURCE_PREFIX}{object_type}"))?
            .ok_or_else(|| ModelRegistryError::NoSource(object_type.as_str().to_owned()))?;
        postcard::from_bytes::<StoredSource>(&bytes)
            .ok()
            .and_then(StoredSource::into_source)
            .ok_or_else(|| ModelRegistryError::NoSource(object_type.as_str().to_owned()))
    }

    /// Whether the object type has a model.
    #[must_use]
    pub fn contains(&self, object_type: &ObjectType) -> bool {
        self.models
            .read()
            .is_ok_and(|m| m.contains_key(object_type))
    }

    /// The object types that have a model, in order.
    #[must_use]
    pub fn object_types(&self) -> Vec<ObjectType> {
        self.models
            .read()
            .map(|m| m.keys().cloned().collect())
            .unwrap_or_default()
    }

    #[must_use]
    pub fn list(&self) -> Vec<ModelInfo> {
        self.models
            .read()
            .map(|m| m.values().map(|s| s.info.clone()).collect())
            .unwrap_or_default()
    }

    /// Removes an object type's model (ForgetObject).
    pub fn remove(&self, object_type: &ObjectType) -> Result<bool, StoreError> {
        self.store
            .put_blob(&format!("{PREFIX}{object_type}"), None)?;
        self.store
            .put_blob(&format!("{SOURCE_PREFIX}{object_type}"), None)?;
        Ok(self
            .models
            .write()
            .map(|mut m| m.remove(object_type).is_some())
            .unwrap_or(false))
    }
}
