//! The CAD models of the object types: parsed, prepared once for the
//! estimator, kept in memory and in the store so a restart needs no re-upload.

use std::collections::BTreeMap;
use std::sync::{Arc, RwLock};
use std::time::Instant;

use nalgebra::Unit;
use serde::{Deserialize, Serialize};

use crate::events::{ObjectType, Timestamp};
use crate::locate::{ModelError, ModelParams, PreparedModel};
use crate::mesh::symmetry::{self, PartSymmetry, SymmetryParams};
use crate::mesh::{self, Mesh, MeshError, MeshFormat, Units};
use crate::stable_pose::predicted::{PredictedStablePoses, PredictionParams};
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
/// The stable poses predicted from the mesh, beside the model: a model
/// stored by a build that did not predict them has none here, and they are
/// predicted from its source when it loads.
const STABLE_PREFIX: &str = "model-stable/";
/// Bumped when [`StoredStablePoses`]' encoding changes (they are then
/// predicted again from the source).
const STABLE_VERSION: u32 = 1;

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
    /// Not stored with the info (older models have none): filled in from
    /// the predicted stable poses when the model is registered or loaded.
    #[serde(skip)]
    pub stable_poses: StablePoseSummary,
}

/// What RegisterModel and ListModels report of the predicted stable poses.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StablePoseSummary {
    pub predicted: usize,
    pub symmetry: PartSymmetry,
    /// Wall time to predict them (symmetry, hull, facets), milliseconds.
    pub prediction_ms: f64,
    /// Why there are none, or a caveat.
    pub note: Option<String>,
}

impl StablePoseSummary {
    fn of(poses: &PredictedStablePoses, prediction_ms: f64) -> Self {
        Self {
            predicted: poses.poses().len(),
            symmetry: poses.symmetry().clone(),
            prediction_ms,
            note: poses.note().map(str::to_owned),
        }
    }
}

#[derive(Serialize, Deserialize)]
pub struct StoredModel {
    version: u32,
    pub info: ModelInfo,
    pub prepared: PreparedModel,
    /// Stored under [`STABLE_PREFIX`], not with the model.
    #[serde(skip, default = "not_loaded")]
    pub predicted: PredictedStablePoses,
}

fn not_loaded() -> PredictedStablePoses {
    PredictedStablePoses::absent("not loaded")
}

#[derive(Serialize, Deserialize)]
struct StoredStablePoses {
    version: u32,
    prediction_ms: f64,
    poses: PredictedStablePoses,
}

/// Predicts a model's stable poses from its mesh, with the symmetry tried
/// first about the estimator's axis (as RegisterModel does); returns them
/// and the time taken, ms.
pub fn predict(mesh: &Mesh, prepared: &PreparedModel) -> (PredictedStablePoses, f64) {
    let started = Instant::now();
    let diameter = f64::from(prepared.diameter());
    let hint = prepared
        .symmetry_axis_point()
        .zip(prepared.symmetry_axis())
        .map(|(p, a)| {
            (
                p.cast::<f64>(),
                Unit::new_normalize(a.into_inner().cast::<f64>()),
            )
        });
    let symmetry = symmetry::detect(mesh, diameter, hint, &SymmetryParams::default());
    let poses =
        PredictedStablePoses::predict(mesh, diameter, symmetry, &PredictionParams::default());
    (poses, started.elapsed().as_secs_f64() * 1e3)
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
                Ok(mut m) if m.version == MODEL_VERSION => {
                    load_stable_poses(store.as_ref(), &mut m);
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
        if prepared.surface_points() == 0 || prepared.voting_points() == 0 {
            // It could never be found: refuse it rather than store it.
            return Err(MeshError::NoSurfaceSamples {
                triangles: mesh.triangles.len(),
            }
            .into());
        }
        let preparation_ms = started.elapsed().as_secs_f64() * 1e3;
        let (predicted, prediction_ms) = predict(&mesh, &prepared);
        let info = ModelInfo {
            object_type: object_type.clone(),
            diameter: f64::from(prepared.diameter()),
            triangles: mesh.triangles.len(),
            surface_points: prepared.surface_points(),
            voting_points: prepared.voting_points(),
            preparation_ms,
            registered_at: Timestamp::now(),
            symmetry_axis: prepared
                .symmetry_axis()
                .map(|a| [f64::from(a.x), f64::from(a.y), f64::from(a.z)]),
            stable_poses: StablePoseSummary::of(&predicted, prediction_ms),
        };
        let stable = encode_stable_poses(&predicted, prediction_ms)?;
        let stored = StoredModel {
            version: MODEL_VERSION,
            info: info.clone(),
            prepared,
            predicted,
        };
        let encoded = postcard::to_stdvec(&stored)
            .map_err(|e| StoreError::Io(format!("cannot encode the model: {e}")))?;
        // The source first: a model in the store always has its source.
        let source = postcard::to_stdvec(&StoredSource::new(bytes, format, units))
            .map_err(|e| StoreError::Io(format!("cannot encode the model's mesh: {e}")))?;
        self.store
            .put_blob(&format!("{SOURCE_PREFIX}{object_type}"), Some(&source))?;
        self.store
            .put_blob(&format!("{STABLE_PREFIX}{object_type}"), Some(&stable))?;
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
        read_source(self.store.as_ref(), object_type)?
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
        self.store
            .put_blob(&format!("{STABLE_PREFIX}{object_type}"), None)?;
        Ok(self
            .models
            .write()
            .map(|mut m| m.remove(object_type).is_some())
            .unwrap_or(false))
    }
}

fn read_source(
    store: &dyn Store,
    object_type: &ObjectType,
) -> Result<Option<ModelSource>, StoreError> {
    Ok(store
        .get_blob(&format!("{SOURCE_PREFIX}{object_type}"))?
        .and_then(|bytes| postcard::from_bytes::<StoredSource>(&bytes).ok())
        .and_then(StoredSource::into_source))
}

fn encode_stable_poses(
    poses: &PredictedStablePoses,
    prediction_ms: f64,
) -> Result<Vec<u8>, StoreError> {
    postcard::to_stdvec(&StoredStablePoses {
        version: STABLE_VERSION,
        prediction_ms,
        poses: poses.clone(),
    })
    .map_err(|e| StoreError::Io(format!("cannot encode the predicted stable poses: {e}")))
}

/// Fills in a loaded model's predicted stable poses: stored ones, else
/// predicted from its source mesh (a model stored by an older build) and
/// stored, else none with the reason.
fn load_stable_poses(store: &dyn Store, model: &mut StoredModel) {
    let object_type = model.info.object_type.clone();
    let stored = store
        .get_blob(&format!("{STABLE_PREFIX}{object_type}"))
        .ok()
        .flatten()
        .and_then(|bytes| postcard::from_bytes::<StoredStablePoses>(&bytes).ok())
        .filter(|s| s.version == STABLE_VERSION);
    let (poses, prediction_ms) = match stored {
        Some(s) => (s.poses, s.prediction_ms),
        None => match read_source(store, &object_type) {
            Ok(Some(source)) => match mesh::parse(&source.mesh, source.format, source.units) {
                Ok(mesh) => {
                    let (poses, ms) = predict(&mesh, &model.prepared);
                    match encode_stable_poses(&poses, ms).and_then(|bytes| {
                        store.put_blob(&format!("{STABLE_PREFIX}{object_type}"), Some(&bytes))
                    }) {
                        Ok(()) => {
                            tracing::info!(%object_type, prediction_ms = ms, "predicted the stable poses of a model stored without them")
                        }
                        Err(e) => {
                            tracing::warn!(%object_type, error = %e, "predicted stable poses not stored; they are predicted again at the next start")
                        }
                    }
                    (poses, ms)
                }
                Err(e) => (
                    PredictedStablePoses::absent(format!("the stored mesh no longer parses: {e}")),
                    0.0,
                ),
            },
            Ok(None) | Err(_) => (
                PredictedStablePoses::absent(
                    "the model was stored by a build that kept neither its mesh nor its \
                     predicted stable poses; register it again",
                ),
                0.0,
            ),
        },
    };
    model.info.stable_poses = StablePoseSummary::of(&poses, prediction_ms);
    model.predicted = poses;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::shapes;
    use crate::store::SledStore;

    fn box_stl() -> Vec<u8> {
        mesh::write_binary_stl(&shapes::cuboid(0.02, 0.03, 0.05))
    }

    fn open(dir: &std::path::Path) -> (Arc<dyn Store>, ModelRegistry) {
        let store: Arc<dyn Store> = Arc::new(SledStore::open(dir).unwrap());
        let registry = ModelRegistry::open(store.clone()).unwrap();
        (store, registry)
    }

    #[test]
    fn registering_predicts_stable_poses_and_a_restart_keeps_them() {
        let dir = tempfile::tempdir().unwrap();
        let t = ObjectType::try_new("box").unwrap();
        let stored = {
            let (_, registry) = open(dir.path());
            let info = registry
                .register(
                    t.clone(),
                    &box_stl(),
                    MeshFormat::Stl,
                    Units::Metres,
                    10_000,
                )
                .unwrap();
            // 20 × 30 × 50 mm: six faces, pairs merged under a 2-fold
            // symmetry about the principal axis found.
            assert!((3..=6).contains(&info.stable_poses.predicted), "{info:?}");
            assert!(info.stable_poses.note.is_none());
            assert!(info.stable_poses.prediction_ms < info.preparation_ms);
            registry.get(&t).unwrap().predicted.clone()
        };
        let (_, registry) = open(dir.path());
        let model = registry.get(&t).unwrap();
        assert_eq!(model.predicted, stored);
        assert_eq!(
            registry.list()[0].stable_poses.predicted,
            stored.poses().len()
        );
    }

    #[test]
    fn a_model_stored_without_stable_poses_gets_them_from_its_mesh_on_load() {
        let dir = tempfile::tempdir().unwrap();
        let t = ObjectType::try_new("box").unwrap();
        let expected = {
            let (store, registry) = open(dir.path());
            registry
                .register(
                    t.clone(),
                    &box_stl(),
                    MeshFormat::Stl,
                    Units::Metres,
                    10_000,
                )
                .unwrap();
            // What an older build left: the model and its mesh only.
            store
                .put_blob(&format!("{STABLE_PREFIX}box"), None)
                .unwrap();
            registry.get(&t).unwrap().predicted.clone()
        };
        {
            let (store, registry) = open(dir.path());
            assert_eq!(registry.get(&t).unwrap().predicted, expected);
            // … and stored them for the next start.
            assert!(
                store
                    .get_blob(&format!("{STABLE_PREFIX}box"))
                    .unwrap()
                    .is_some()
            );
            // Older still: no mesh kept either.
            store
                .put_blob(&format!("{STABLE_PREFIX}box"), None)
                .unwrap();
            store
                .put_blob(&format!("{SOURCE_PREFIX}box"), None)
                .unwrap();
        }
        let (_, registry) = open(dir.path());
        let model = registry.get(&t).unwrap();
        assert!(model.predicted.poses().is_empty());
        assert!(
            model
                .predicted
                .note()
                .unwrap()
                .contains("register it again")
        );
        assert_eq!(model.info.stable_poses.predicted, 0);
    }
}
