//! The service's domain core: owns the store, the writer and the learner, and
//! answers the domain questions the gRPC layer asks. It knows nothing of gRPC.
//!
//! The learner is fed on the writer thread, in id order, right after each
//! group commit, so what it knows is always a prefix of the durable log. Every
//! `snapshot_every` events (and at shutdown, and after every declared change)
//! its state is written to the store with the last event id it has seen; a
//! restart loads that snapshot and replays only the events after it.

use std::sync::{Arc, Mutex, RwLock, RwLockReadGuard};
use std::thread::JoinHandle;

use tokio::sync::broadcast;

use crate::blacklist::{Blacklist, BlacklistEntry, PoseSymmetry};
use crate::cloud::CloudView;
use crate::constraints::{Constraint, Geometry, Provenance, Role};
use crate::events::{EventId, ObjectType, PoseEvent, StoredEvent, Timestamp};
use crate::learner::snapshot::{load_learner, write_snapshot};
use crate::learner::{ConstraintChange, Learner, LearnerConfig, LearnerError};
use crate::locate::Prior;
use crate::mesh::{MeshFormat, Units};
use crate::model_registry::{ModelInfo, ModelRegistry, ModelRegistryError, ModelSource};
use crate::place::{self, PartExtent, PlaceError, PlaceSuggestion};
use crate::segment::{Segmentation, SegmenterCache};
use crate::segment_and_locate::{self, LocateAsk, LocateOutcome, Verdict};
use crate::stable_pose::{StablePose, StablePoseId};
use crate::store::writer::EventWriter;
use crate::store::{EventPage, EventQuery, SledStore, Store, StoreError};

/// A constraint as ListConstraints shows it ([`Engine::listed_constraints`]).
#[derive(Clone, Debug, PartialEq)]
pub struct ListedConstraint {
    pub constraint: Constraint,
    /// The ε its crop uses; `None` when it does not crop (retired).
    pub crop_epsilon: Option<f64>,
    /// A provisional region, not a stored constraint.
    pub provisional: bool,
}

/// The ε a type's stored constraint crops with: a learned one's is learned
/// from its members and the part ([`segment_and_locate::learned_epsilon`])
/// unless `ConfigureObject` set the type's ε, which then holds; without a
/// model (no part radius), and for a declared one, it is as stored.
#[derive(Clone, Copy, Debug)]
struct CropRule {
    configured: bool,
    part_radius: Option<f64>,
}

impl CropRule {
    fn epsilon(&self, c: &Constraint) -> f64 {
        match self.part_radius {
            Some(radius) if !self.configured && c.origin == Provenance::Learned => {
                segment_and_locate::learned_epsilon(c, radius)
            }
            _ => c.epsilon,
        }
    }

    /// A stored constraint as ListConstraints shows it: with the ε its crop
    /// uses, `None` once retired (it no longer crops).
    fn listed(&self, constraint: Constraint) -> ListedConstraint {
        ListedConstraint {
            crop_epsilon: (!constraint.retired).then(|| self.epsilon(&constraint)),
            constraint,
            provisional: false,
        }
    }
}

/// What a type's crop is made of ([`Engine::crop_regions`]).
struct CropRegions {
    /// The active constraints, then the provisional regions.
    constraints: Vec<Constraint>,
    /// Where the provisional regions start.
    stored: usize,
    /// How the active constraints' ε was set.
    rule: CropRule,
}

/// Changes buffered per watcher before it is told it fell behind.
const WATCH_BUFFER: usize = 4096;

/// Why a domain request failed. The gRPC layer maps each to one status code.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Learner(#[from] LearnerError),
    #[error("object type {0:?} has no events, constraints or settings")]
    UnknownObjectType(String),
    #[error("the learner's state is unavailable after a panic")]
    Poisoned,
    #[error(transparent)]
    Model(#[from] ModelRegistryError),
    #[error("object type {0:?} has no constraints yet: record pose events or declare one")]
    NoConstraints(String),
    #[error(transparent)]
    Cancelled(#[from] segment_and_locate::Cancelled),
    #[error(transparent)]
    Place(#[from] PlaceError),
    /// A bound of [`StoreLimits`] would be crossed: the store holds
    /// `current` of `what`, and `max` is the most it may.
    #[error("the store holds {current} {what}, at most {max}")]
    Limit {
        what: Limited,
        current: usize,
        max: usize,
    },
}

/// Which bound of [`StoreLimits`] an [`EngineError::Limit`] is about.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Limited {
    /// [`StoreLimits::max_models`].
    Models,
    /// [`StoreLimits::max_object_types`]; `new` is the first object type
    /// that would cross it.
    ObjectTypes { new: String },
}

impl std::fmt::Display for Limited {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Limited::Models => f.write_str("models"),
            Limited::ObjectTypes { new } => write!(f, "object types (adding {new:?})"),
        }
    }
}

/// Bounds on what one store holds (flags `--max-models`,
/// `--max-object-types`, `--max-mesh-triangles`, `--max-blacklist-entries`),
/// so a buggy client cannot grow it without end.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StoreLimits {
    pub max_models: usize,
    pub max_object_types: usize,
    pub max_mesh_triangles: usize,
    /// Blacklist entries kept per object type; the oldest go first.
    pub max_blacklist_entries: usize,
}

impl Default for StoreLimits {
    fn default() -> Self {
        Self {
            max_models: 64,
            max_object_types: 1024,
            max_mesh_triangles: crate::mesh::MAX_TRIANGLES,
            max_blacklist_entries: crate::blacklist::DEFAULT_MAX_PER_TYPE,
        }
    }
}

/// What ForgetObject removed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Forgotten {
    pub events: u64,
    pub constraints: u32,
    pub blacklist_entries: u32,
}

/// What the engine needs at start.
#[derive(Clone, Debug)]
pub struct EngineConfig {
    pub data_dir: std::path::PathBuf,
    /// Snapshot the learner every this many events.
    pub snapshot_every: u64,
    /// sled's page cache, in MiB.
    pub sled_cache_mb: u64,
    pub learner: LearnerConfig,
    pub limits: StoreLimits,
}

/// How the engine came up, for the start-up log line.
#[derive(Clone, Copy, Debug, Default)]
pub struct StartupReport {
    pub events_stored: u64,
    pub snapshot_event_id: Option<EventId>,
    pub replayed: u64,
    pub seconds: f64,
}

pub struct Engine {
    store: Arc<dyn Store>,
    models: ModelRegistry,
    blacklist: Blacklist,
    learner: Arc<RwLock<Learner>>,
    changes: broadcast::Sender<ConstraintChange>,
    writer: Mutex<Option<EventWriter>>,
    writer_thread: Mutex<Option<JoinHandle<()>>>,
    startup: StartupReport,
    limits: StoreLimits,
    /// Each type's prepared segmenter, rebuilt when its regions change.
    segmenters: SegmenterCache,
    /// Cancelled when the server starts shutting down, so long-lived streams
    /// (WatchConstraints) end and the graceful drain can finish.
    shutdown: tokio_util::sync::CancellationToken,
    /// The last Locate calls, for the web view.
    recent_locates: crate::web::recent::RecentLocates,
}

impl Engine {
    /// Opens the store, restores the learner and starts the writer.
    pub fn open(config: &EngineConfig) -> Result<Self, EngineError> {
        Self::open_with_shutdown(config, tokio_util::sync::CancellationToken::new())
    }

    /// [`Engine::open`], with `shutdown` as the [`Engine::shutdown_token`]:
    /// the server makes it before the store is open, so streams served
    /// during the replay end on the same token.
    pub fn open_with_shutdown(
        config: &EngineConfig,
        shutdown: tokio_util::sync::CancellationToken,
    ) -> Result<Self, EngineError> {
        let started = std::time::Instant::now();
        let store: Arc<dyn Store> = Arc::new(SledStore::open_with_cache(
            &config.data_dir,
            config.sled_cache_mb,
        )?);
        let (learner, replayed, snapshot_event_id) = load_learner(store.as_ref(), &config.learner)?;
        if replayed > 0 {
            write_snapshot(store.as_ref(), &learner)?;
        }
        let learner = Arc::new(RwLock::new(learner));
        let (changes, _) = broadcast::channel(WATCH_BUFFER);

        let sink_store = store.clone();
        let sink_learner = learner.clone();
        let sink_changes = changes.clone();
        let snapshot_every = config.snapshot_every.max(1);
        let mut since_snapshot = 0u64;
        let (writer, thread) = EventWriter::spawn(
            store.clone(),
            move |events: &[StoredEvent]| {
                let Ok(mut learner) = sink_learner.write() else {
                    return;
                };
                let mut changed = Vec::new();
                for e in events {
                    changed.extend(learner.observe(e));
                }
                since_snapshot += events.len() as u64;
                if since_snapshot >= snapshot_every {
                    since_snapshot = 0;
                    if let Err(e) = write_snapshot(sink_store.as_ref(), &learner) {
                        tracing::error!(error = %e, "learner snapshot failed; a restart replays more events");
                    }
                }
                drop(learner);
                for c in changed {
                    let _ = sink_changes.send(c);
                }
            },
        );
        let startup = StartupReport {
            events_stored: store.event_count(),
            snapshot_event_id,
            replayed,
            seconds: started.elapsed().as_secs_f64(),
        };
        let models = ModelRegistry::open(store.clone())?;
        let blacklist = Blacklist::open(
            store.clone(),
            config.limits.max_blacklist_entries,
            Timestamp::now(),
        )?;
        Ok(Self {
            models,
            blacklist,
            store,
            learner,
            changes,
            writer: Mutex::new(Some(writer)),
            writer_thread: Mutex::new(Some(thread)),
            startup,
            limits: config.limits,
            segmenters: SegmenterCache::default(),
            shutdown,
            recent_locates: crate::web::recent::RecentLocates::default(),
        })
    }

    /// The last Locate calls ([`crate::web::recent`]); the Locate handler
    /// records each one.
    #[must_use]
    pub fn recent_locates(&self) -> &crate::web::recent::RecentLocates {
        &self.recent_locates
    }

    /// Cancelled once shutdown begins.
    #[must_use]
    pub fn shutdown_token(&self) -> tokio_util::sync::CancellationToken {
        self.shutdown.clone()
    }

    #[must_use]
    pub fn startup(&self) -> StartupReport {
        self.startup
    }

    fn writer(&self) -> Result<EventWriter, EngineError> {
        self.writer
            .lock()
            .ok()
            .and_then(|w| w.clone())
            .ok_or(EngineError::Store(StoreError::Closed))
    }

    /// Read access to the learned state.
    pub fn learner(&self) -> Result<RwLockReadGuard<'_, Learner>, EngineError> {
        self.learner.read().map_err(|_| EngineError::Poisoned)
    }

    /// A mutation of the learner outside the event stream (declare, forget,
    /// configure): applied under the lock, snapshotted at once so it is
    /// durable, and its changes broadcast.
    fn mutate_learner<T>(
        &self,
        f: impl FnOnce(&mut Learner) -> Result<(T, Vec<ConstraintChange>), EngineError>,
    ) -> Result<T, EngineError> {
        let mut learner = self.learner.write().map_err(|_| EngineError::Poisoned)?;
        let before = learner.clone();
        let (value, changes) = f(&mut learner)?;
        if let Err(e) = write_snapshot(self.store.as_ref(), &learner) {
            // Not durable: undo, so memory never runs ahead of the store.
            *learner = before;
            return Err(e.into());
        }
        drop(learner);
        for c in changes {
            let _ = self.changes.send(c);
        }
        Ok(value)
    }

    /// Records events durably, in order; answers with their ids once they
    /// are fsynced and the learner has seen them.
    pub async fn record(&self, events: Vec<PoseEvent>) -> Result<Vec<EventId>, EngineError> {
        self.check_object_types(events.iter().map(|e| &e.object_type))?;
        Ok(self.writer()?.append(events).await?)
    }

    pub fn list_events(&self, query: &EventQuery) -> Result<EventPage, EngineError> {
        Ok(self.store.list(query)?)
    }

    /// The newest `limit` events of `object_type`, oldest first
    /// ([`Store::latest_of_type`]: `limit` reads, whatever the store holds).
    pub fn latest_events(
        &self,
        object_type: &ObjectType,
        limit: usize,
    ) -> Result<Vec<StoredEvent>, EngineError> {
        Ok(self.store.latest_of_type(object_type, limit)?)
    }

    /// A receiver of every constraint change from now on.
    #[must_use]
    pub fn watch(&self) -> broadcast::Receiver<ConstraintChange> {
        self.changes.subscribe()
    }

    /// Adds a hand-drawn constraint.
    pub fn declare(
        &self,
        object_type: ObjectType,
        geometry: Geometry,
        epsilon: Option<f64>,
        stable_pose: Option<StablePoseId>,
        role: Role,
    ) -> Result<Constraint, EngineError> {
        self.check_object_types([&object_type])?;
        self.mutate_learner(|l| {
            let c = l.declare_with_role(
                object_type,
                geometry,
                epsilon,
                stable_pose,
                role,
                Timestamp::now(),
            )?;
            Ok((c.clone(), vec![ConstraintChange::Created(c)]))
        })
    }

    /// Sets ε for an object type; returns the value in force.
    pub fn configure(
        &self,
        object_type: &ObjectType,
        epsilon: Option<f64>,
    ) -> Result<f64, EngineError> {
        match epsilon {
            None => Ok(self.learner()?.epsilon(object_type)),
            Some(e) => {
                // A setting makes the type known: it counts like an event.
                self.check_object_types([object_type])?;
                self.mutate_learner(|l| {
                    let changes = l.set_epsilon(object_type, e)?;
                    Ok((l.epsilon(object_type), changes))
                })
            }
        }
    }

    /// Deletes an object type's events, model, blacklist entries and
    /// everything learned or declared about it. Unknown when it has none of
    /// these.
    pub fn forget(&self, object_type: &ObjectType) -> Result<Forgotten, EngineError> {
        let known = {
            let l = self.learner()?;
            l.knows(object_type)
                || l.constraints().any(|c| &c.object_type == object_type)
                || !l.stable_poses(object_type).is_empty()
        } || self.models.contains(object_type)
            || self.blacklist.has_type(object_type, Timestamp::now());
        let events = self.store.delete_object_type(object_type)?;
        if events == 0 && !known {
            return Err(EngineError::UnknownObjectType(
                object_type.as_str().to_owned(),
            ));
        }
        self.segmenters.forget(object_type);
        let removed = self.mutate_learner(|l| {
            let changes = l.forget(object_type);
            Ok((changes.len() as u32, changes))
        })?;
        self.models.remove(object_type)?;
        let blacklist_entries = self.blacklist.forget(object_type)?;
        Ok(Forgotten {
            events,
            constraints: removed,
            blacklist_entries,
        })
    }

    /// Parses, prepares and stores an object type's CAD model.
    pub fn register_model(
        &self,
        object_type: ObjectType,
        mesh: &[u8],
        format: MeshFormat,
        units: Units,
    ) -> Result<ModelInfo, EngineError> {
        let max = self.limits.max_models;
        if !self.models.contains(&object_type) {
            let count = self.models.object_types().len();
            if count >= max {
                return Err(EngineError::Limit {
                    what: Limited::Models,
                    current: count,
                    max,
                });
            }
        }
        self.check_object_types([&object_type])?;
        Ok(self.models.register(
            object_type,
            mesh,
            format,
            units,
            self.limits.max_mesh_triangles,
        )?)
    }

    /// Refuses object types beyond `--max-object-types` (those the learner,
    /// the model registry or the blacklist already knows always pass).
    /// Concurrent calls may overshoot the bound by their own new types, no
    /// more.
    fn check_object_types<'a>(
        &self,
        types: impl IntoIterator<Item = &'a ObjectType>,
    ) -> Result<(), EngineError> {
        let learner = self.learner()?;
        let now = Timestamp::now();
        let mut new: Vec<&ObjectType> = Vec::new();
        for t in types {
            if !learner.knows(t)
                && !self.models.contains(t)
                && !new.contains(&t)
                && !self.blacklist.has_type(t, now)
            {
                new.push(t);
            }
        }
        // Every type known: the usual case, one lookup per event.
        let Some(first) = new.first() else {
            return Ok(());
        };
        let models = self.models.object_types();
        let count = learner.object_type_count()
            + models.iter().filter(|t| !learner.knows(t)).count()
            + self
                .blacklist
                .object_types(now)
                .iter()
                .filter(|t| !learner.knows(t) && !self.models.contains(t))
                .count();
        let max = self.limits.max_object_types;
        if count + new.len() > max {
            return Err(EngineError::Limit {
                what: Limited::ObjectTypes {
                    new: first.as_str().to_owned(),
                },
                current: count,
                max,
            });
        }
        Ok(())
    }

    /// The mesh a model was registered from (ExportModel).
    pub fn model_source(&self, t: &ObjectType) -> Result<ModelSource, EngineError> {
        Ok(self.models.source(t)?)
    }

    /// The object type's model, whose `predicted` stable poses come from its
    /// mesh; `None` without a model.
    #[must_use]
    pub fn predicted_stable_poses(
        &self,
        object_type: &ObjectType,
    ) -> Option<Arc<crate::model_registry::StoredModel>> {
        self.models.get(object_type).ok()
    }

    #[must_use]
    pub fn list_models(&self) -> Vec<ModelInfo> {
        self.models.list()
    }

    fn active_constraints(&self, object_type: &ObjectType) -> Result<Vec<Constraint>, EngineError> {
        Ok(self
            .learner()?
            .constraints_of(object_type)
            .cloned()
            .collect())
    }

    /// The active constraints with the ε they crop with: a learned one's
    /// is learned from its members and the part ([`segment_and_locate::learned_epsilon`])
    /// unless `ConfigureObject` set the type's ε, which then holds. Without
    /// a model (no part radius) every ε is as stored. Then the type's
    /// provisional regions ([`Engine::crop_regions`]).
    pub fn crop_constraints(
        &self,
        object_type: &ObjectType,
    ) -> Result<Vec<Constraint>, EngineError> {
        Ok(self.crop_regions(object_type)?.0)
    }

    /// [`Engine::crop_constraints`], and where its provisional regions
    /// start: the active constraints come first, then a provisional region
    /// ([`segment_and_locate::provisional_region`]) per member of a group that is no
    /// constraint yet, for the roles (source, observed) the type has no
    /// active constraint of. A single pick thus crops the next locate to
    /// the ball of the type's ε about it (paper IV: a point constraint from
    /// one execution); once a kind is fitted for the role, the regions are
    /// gone. Places serve none: a pick skips recent places already
    /// ([`segment_and_locate::provisional_target`]), and a ball of ε about a slot
    /// would also drop parts on a belt beside the fixture.
    pub fn crop_regions(
        &self,
        object_type: &ObjectType,
    ) -> Result<(Vec<Constraint>, usize), EngineError> {
        let CropRegions {
            constraints,
            stored,
            rule: _,
        } = self.crop_regions_by_rule(object_type)?;
        Ok((constraints, stored))
    }

    /// [`Engine::crop_regions`], with the rule the active constraints'
    /// ε came from. The learner is read under one lock; the models after
    /// it is released.
    fn crop_regions_by_rule(&self, object_type: &ObjectType) -> Result<CropRegions, EngineError> {
        let learner = self.learner()?;
        let configured = learner.epsilon_configured(object_type);
        let mut constraints: Vec<Constraint> =
            learner.constraints_of(object_type).cloned().collect();
        let epsilon = learner.epsilon(object_type);
        let roles: Vec<Role> = constraints.iter().map(|c| c.role).collect();
        let mut counts = [0usize; 4];
        let provisional: Vec<Constraint> = learner
            .unfitted_members(object_type)
            .filter(|(action, ..)| *action != crate::events::Action::Place)
            .filter(|(action, ..)| !roles.contains(&Role::of_action(*action)))
            .map(|(action, at, stable_pose, time)| {
                let role = Role::of_action(action);
                let k = &mut counts[role as usize];
                *k += 1;
                segment_and_locate::provisional_region(
                    object_type,
                    role,
                    *k - 1,
                    at,
                    stable_pose,
                    epsilon,
                    time,
                )
            })
            .collect();
        drop(learner);
        let stored = constraints.len();
        let rule = self.crop_rule(object_type, configured);
        for c in &mut constraints {
            c.epsilon = rule.epsilon(c);
        }
        // The crop holds whole every part that reaches into the ball of ε.
        constraints.extend(provisional.into_iter().map(|mut c| {
            c.epsilon += 2.0 * rule.part_radius.unwrap_or(0.0);
            c
        }));
        Ok(CropRegions {
            constraints,
            stored,
            rule,
        })
    }

    /// How `object_type`'s stored constraints crop ([`CropRule`]);
    /// `configured`: `ConfigureObject` set its ε
    /// ([`Learner::epsilon_configured`]), read by the caller under its
    /// learner lock. The models are read here, with that lock released.
    fn crop_rule(&self, object_type: &ObjectType, configured: bool) -> CropRule {
        CropRule {
            configured,
            part_radius: self
                .models
                .get(object_type)
                .ok()
                .map(|m| segment_and_locate::part_radius(&m.prepared)),
        }
    }

    /// A stored constraint as ListConstraints shows it, with the ε its crop
    /// uses (`None` once retired: it no longer crops). WatchConstraints and
    /// DeclareConstraint answer with it too, so every RPC that returns a
    /// constraint gives the same `crop_epsilon`.
    pub fn listed_constraint(
        &self,
        constraint: Constraint,
    ) -> Result<ListedConstraint, EngineError> {
        let configured = self.learner()?.epsilon_configured(&constraint.object_type);
        Ok(self
            .crop_rule(&constraint.object_type, configured)
            .listed(constraint))
    }

    /// What ListConstraints shows: the constraints (of one type, or of
    /// every type; retired ones too with `include_retired`) as stored, each
    /// with the ε its crop uses (`None` for a retired one), then each type's
    /// provisional regions.
    pub fn listed_constraints(
        &self,
        object_type: Option<&ObjectType>,
        include_retired: bool,
    ) -> Result<Vec<ListedConstraint>, EngineError> {
        let types: Vec<ObjectType> = match object_type {
            Some(t) => vec![t.clone()],
            None => self.learner()?.object_types().cloned().collect(),
        };
        let mut out = Vec::new();
        for t in &types {
            let CropRegions {
                constraints: crop,
                stored,
                rule,
            } = self.crop_regions_by_rule(t)?;
            let learner = self.learner()?;
            out.extend(
                learner
                    .constraints()
                    .filter(|c| &c.object_type == t)
                    .filter(|c| include_retired || !c.retired)
                    .map(|c| rule.listed(c.clone())),
            );
            // A provisional region's ε is the type's; its crop is wider.
            let epsilon = learner.epsilon(t);
            drop(learner);
            out.extend(crop[stored..].iter().map(|c| ListedConstraint {
                constraint: Constraint {
                    epsilon,
                    ..c.clone()
                },
                crop_epsilon: Some(c.epsilon),
                provisional: true,
            }));
        }
        Ok(out)
    }

    /// Crops a cloud to the object type's constraints.
    pub fn segment(
        &self,
        object_type: &ObjectType,
        cloud: &CloudView<'_>,
        world_from_sensor: &nalgebra::Isometry3<f64>,
    ) -> Result<Segmentation, EngineError> {
        let constraints = self.crop_constraints(object_type)?;
        if constraints.is_empty() {
            return Err(EngineError::NoConstraints(object_type.as_str().to_owned()));
        }
        Ok(self
            .segmenters
            .get(object_type, &constraints)
            .segment(cloud, world_from_sensor))
    }

    /// Segment-and-locate: every instance of the object type in the cloud,
    /// outside the blacklist and in a known stable pose (when the type has
    /// any). When the parts are `resting` on supports (not in a bin), a
    /// full-scene detection resting on a support must be in a stable pose
    /// predicted from the CAD: [`segment_and_locate::RestingRule`].
    pub fn locate(
        &self,
        object_type: &ObjectType,
        cloud: &CloudView<'_>,
        world_from_sensor: &nalgebra::Isometry3<f64>,
        ask: LocateAsk,
        stop: &(dyn Fn() -> bool + Sync),
    ) -> Result<LocateOutcome, EngineError> {
        let (constraints, first_provisional) = self.crop_regions(object_type)?;
        let member_epsilon = self.learner()?.epsilon(object_type)
            + self
                .models
                .get(object_type)
                .map_or(0.0, |m| segment_and_locate::part_radius(&m.prepared));
        if ask.mode == segment_and_locate::LocateMode::ConstraintsOnly && constraints.is_empty() {
            // Nothing to crop to: a search of 0 points would answer "none".
            return Err(EngineError::NoConstraints(object_type.as_str().to_owned()));
        }
        let model = self.models.get(object_type)?;
        let now = Timestamp::now();
        let rule = DetectionRule {
            engine: self,
            object_type,
            provisional: provisional_centres(&constraints[first_provisional..]),
            member_epsilon,
            symmetry: PoseSymmetry::of(&model.prepared),
            now,
        };
        let filter = |pose: &nalgebra::Isometry3<f64>, constraint: Option<&Constraint>| {
            rule.verdict(pose, constraint)
        };
        // What a structured crop is known to hold: its stable pose and the
        // plane its parts rest on.
        let stable_poses: Vec<StablePose> = self.learner()?.stable_poses(object_type).to_vec();
        // Without one, the orientations the part may rest in (its CAD's).
        let resting = Prior {
            resting: segment_and_locate::resting_axes(&model.predicted),
            ..Prior::NONE
        };
        let prior = |constraint: Option<&Constraint>| -> Prior {
            constraint
                .and_then(|c| {
                    let s = stable_poses.iter().find(|s| Some(s.id) == c.stable_pose)?;
                    Some(segment_and_locate::structured_prior(&model.prepared, c, s))
                })
                .unwrap_or(resting)
        };
        let segmenter = self.segmenters.get(object_type, &constraints);
        // Picking: recent places are provisional targets, balls of half the
        // part's diameter (never cropped: the segmenter does not know them).
        let mut constraints = constraints;
        if ask.purpose == segment_and_locate::LocatePurpose::Pick {
            let radius = 0.5 * f64::from(model.prepared.diameter());
            let learner = self.learner()?;
            constraints.extend(
                learner
                    .recent_places(object_type)
                    .map(|p| segment_and_locate::provisional_target(object_type, p, radius, now)),
            );
        }
        Ok(segment_and_locate::segment_and_locate(
            &model.prepared,
            &constraints,
            &segmenter,
            cloud,
            world_from_sensor,
            ask,
            &prior,
            &filter,
            ask.resting.then_some(segment_and_locate::RestingRule {
                poses: &model.predicted,
                up: nalgebra::Vector3::z_axis(),
                tolerance: segment_and_locate::RESTING_TOLERANCE_DEG.to_radians(),
            }),
            stop,
        )?)
    }

    /// Where to place the next part of a type ([`place::suggest`]). With a
    /// frame, vision decides the occupancy of the slots it shows; it needs
    /// the type's model (the part's height band and radius).
    pub fn suggest_place(
        &self,
        object_type: &ObjectType,
        frame: Option<(&CloudView<'_>, &nalgebra::Isometry3<f64>)>,
    ) -> Result<PlaceSuggestion, EngineError> {
        let constraints = self.active_constraints(object_type)?;
        let stable_poses: Vec<StablePose> = self.learner()?.stable_poses(object_type).to_vec();
        let Some((target, _)) = place::target_fixture(&constraints) else {
            return Err(PlaceError::NoTarget(object_type.as_str().to_owned()).into());
        };
        let Some((cloud, world_from_sensor)) = frame else {
            return Ok(place::suggest(
                object_type.as_str(),
                &constraints,
                &stable_poses,
                None,
            )?);
        };
        let model = self.models.get(object_type)?;
        let stable = target
            .stable_pose
            .and_then(|id| stable_poses.iter().find(|s| s.id == id))
            .or_else(|| stable_poses.iter().max_by_key(|s| s.count));
        let (axis_in_object, support_normal) = stable.map_or(
            (nalgebra::Vector3::z_axis(), nalgebra::Vector3::z_axis()),
            |s| (s.axis_in_object, s.support_normal),
        );
        let half = f64::from(model.prepared.diameter()) / 2.0;
        let part = PartExtent::of_points(model.prepared.surface(), &axis_in_object).unwrap_or(
            PartExtent {
                low: -half,
                high: half,
                radius: half,
            },
        );
        let world = crate::cloud::to_world(cloud, world_from_sensor);
        let vision = place::Vision {
            points: &world.points,
            part,
            support_normal,
        };
        Ok(place::suggest(
            object_type.as_str(),
            &constraints,
            &stable_poses,
            Some(&vision),
        )?)
    }

    /// A failed action: detections near its pose are dropped until it
    /// expires. A new object type counts against `--max-object-types`.
    pub fn blacklist(&self, entry: BlacklistEntry) -> Result<(), EngineError> {
        self.check_object_types([&entry.object_type])?;
        Ok(self.blacklist.add(entry, Timestamp::now())?)
    }

    #[must_use]
    pub fn event_count(&self) -> u64 {
        self.store.event_count()
    }

    #[must_use]
    pub fn store_size(&self) -> u64 {
        self.store.size_on_disk()
    }

    /// Stops the writer once its queue is drained, snapshots the learner and
    /// fsyncs the store. Call after the gRPC server has stopped taking
    /// requests.
    pub fn close(&self) -> Result<(), EngineError> {
        if let Ok(mut w) = self.writer.lock() {
            w.take();
        }
        let thread = self.writer_thread.lock().ok().and_then(|mut t| t.take());
        if let Some(thread) = thread {
            // Handlers still holding a writer clone finish first; the thread
            // exits when the last clone is dropped.
            let _ = thread.join();
        }
        write_snapshot(self.store.as_ref(), &*self.learner()?)?;
        Ok(self.store.sync()?)
    }
}

/// A provisional region holds the parts that reach into the ball of ε
/// about its event (centred within ε + r, r the part's radius); it crops
/// the ball of ε + 2r, so none of them is cut. Its id and centre.
fn provisional_centres(
    provisional: &[Constraint],
) -> Vec<(crate::constraints::ConstraintId, nalgebra::Point3<f64>)> {
    provisional
        .iter()
        .filter_map(|c| match &c.geometry {
            Geometry::Point(p) => Some((c.id.clone(), p.center)),
            _ => None,
        })
        .collect()
}

/// What a Locate keeps of a detection.
struct DetectionRule<'a> {
    engine: &'a Engine,
    object_type: &'a ObjectType,
    /// The provisional regions' ids and centres ([`provisional_centres`]).
    provisional: Vec<(crate::constraints::ConstraintId, nalgebra::Point3<f64>)>,
    /// A provisional region's members are centred within this, metres.
    member_epsilon: f64,
    symmetry: PoseSymmetry,
    now: Timestamp,
}

impl DetectionRule<'_> {
    /// The stable-pose rule (paper IV: detections are filtered by the
    /// expected stable poses): in the crop of a structured constraint a
    /// detection must be in that constraint's stable pose, in an
    /// unstructured crop in any known stable pose of the type. On the full
    /// scene an unknown orientation is kept (verified by the cell's pick),
    /// so a new stable pose — a part that fell over, a bin — can be learned.
    /// Before it: a provisional region's centre and the blacklist.
    fn verdict(&self, pose: &nalgebra::Isometry3<f64>, constraint: Option<&Constraint>) -> Verdict {
        let object_type = self.object_type;
        if let Some(c) = constraint
            && let Some((_, centre)) = self.provisional.iter().find(|(id, _)| id == &c.id)
            && (pose.translation.vector - centre.coords).norm() >= self.member_epsilon
        {
            return Verdict::OutsideRegion;
        }
        if self
            .engine
            .blacklist
            .contains(object_type, pose, &self.symmetry, self.now)
        {
            return Verdict::Blacklisted;
        }
        let Ok(learner) = self.engine.learner() else {
            return Verdict::Keep(None);
        };
        let known = !learner.stable_poses(object_type).is_empty();
        let class = learner.classify_stable_pose(object_type, &pose.rotation);
        match (constraint.map(|c| c.stable_pose), class) {
            (Some(Some(expected)), Some(id)) if id == expected => Verdict::Keep(Some(id)),
            (Some(Some(_)), _) => Verdict::OutsideStablePoses,
            (Some(None), None) if known => Verdict::OutsideStablePoses,
            (_, class) => Verdict::Keep(class),
        }
    }
}
