//! The scene: shapes at world poses, each with an id the renderer reports per
//! pixel, and the ground-truth poses of the parts.

use std::sync::OnceLock;

use nalgebra::Isometry3;
use parry3d::shape::SharedShape;

use crate::mesh::Mesh;
use crate::rotorcap::rotorcap_mesh;

/// Identifies one object of a [`Scene`]; never reused within a scene.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ObjectId(pub u32);

/// What an object is in the cell.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum ObjectKind {
    /// The table top the cell stands on.
    Table,
    /// The conveyor belt.
    Belt,
    /// The fixture: its plate and slot collars.
    Fixture,
    /// Clutter: boxes, the plain-cylinder look-alike.
    Distractor,
    /// A rotorcap, with a ground-truth pose.
    Part,
}

/// One shape at a world pose.
#[derive(Clone)]
pub struct SceneObject {
    /// Its id, reported per pixel by the renderer.
    pub id: ObjectId,
    /// What it is.
    pub kind: ObjectKind,
    /// A name for logs and debugging (`"belt"`, `"box 2"`).
    pub name: String,
    /// The geometry in the object frame (m).
    pub shape: SharedShape,
    /// Pose of the object frame in the world frame.
    pub world_from_object: Isometry3<f64>,
}

/// The rotorcap as a shared parry3d shape, built once per process.
#[must_use]
pub fn rotorcap_shape() -> SharedShape {
    static SHAPE: OnceLock<SharedShape> = OnceLock::new();
    SHAPE.get_or_init(|| mesh_shape(&rotorcap_mesh())).clone()
}

/// A mesh as a shared parry3d shape.
///
/// # Panics
/// When the mesh has no triangles: the cell's meshes are built in code and
/// never empty.
#[must_use]
pub fn mesh_shape(mesh: &Mesh) -> SharedShape {
    SharedShape::new(mesh.to_trimesh().expect("a procedural mesh has triangles"))
}

/// Shapes at world poses.
#[derive(Clone, Default)]
pub struct Scene {
    objects: Vec<SceneObject>,
    next_id: u32,
}

impl Scene {
    /// An empty scene.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a shape at a world pose and returns its id.
    pub fn add(
        &mut self,
        kind: ObjectKind,
        name: impl Into<String>,
        shape: SharedShape,
        world_from_object: Isometry3<f64>,
    ) -> ObjectId {
        let id = ObjectId(self.next_id);
        self.next_id += 1;
        self.objects.push(SceneObject {
            id,
            kind,
            name: name.into(),
            shape,
            world_from_object,
        });
        id
    }

    /// Adds a rotorcap at `world_from_object` and returns its id.
    pub fn add_part(&mut self, world_from_object: Isometry3<f64>) -> ObjectId {
        let name = format!("rotorcap {}", self.next_id);
        self.add(ObjectKind::Part, name, rotorcap_shape(), world_from_object)
    }

    /// Removes an object; `None` when there is none with that id.
    pub fn remove(&mut self, id: ObjectId) -> Option<SceneObject> {
        let i = self.objects.iter().position(|o| o.id == id)?;
        Some(self.objects.remove(i))
    }

    /// Removes a part (a pick) and returns the pose it had; `None` when `id`
    /// is not a part of this scene.
    pub fn remove_part(&mut self, id: ObjectId) -> Option<Isometry3<f64>> {
        if self.get(id)?.kind != ObjectKind::Part {
            return None;
        }
        self.remove(id).map(|o| o.world_from_object)
    }

    /// Moves an object (a place); `false` when there is none with that id.
    pub fn set_pose(&mut self, id: ObjectId, world_from_object: Isometry3<f64>) -> bool {
        match self.objects.iter_mut().find(|o| o.id == id) {
            Some(o) => {
                o.world_from_object = world_from_object;
                true
            }
            None => false,
        }
    }

    /// The object with this id.
    #[must_use]
    pub fn get(&self, id: ObjectId) -> Option<&SceneObject> {
        self.objects.iter().find(|o| o.id == id)
    }

    /// All objects, in insertion order.
    #[must_use]
    pub fn objects(&self) -> &[SceneObject] {
        &self.objects
    }

    /// The parts and their ground-truth poses (world from object).
    pub fn parts(&self) -> impl Iterator<Item = (ObjectId, Isometry3<f64>)> + '_ {
        self.objects
            .iter()
            .filter(|o| o.kind == ObjectKind::Part)
            .map(|o| (o.id, o.world_from_object))
    }
}
