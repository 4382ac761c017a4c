//! The simulated robot cell of paper Section V: CAD meshes, scene geometry and
//! a ray-cast depth camera, driving Locus through its client as a real cell
//! controller would.

pub mod camera;
pub mod cell;
pub mod experiment;
pub mod load;
pub mod mesh;
pub mod output;
pub mod parts;
pub mod plots;
pub mod rotorcap;
pub mod scenario;
pub mod scene;
pub mod scenes;
pub mod sim;
