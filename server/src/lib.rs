//! The Locus context service: it stores the pose events of a robot cell, learns
//! stable poses and spatial constraints from them (paper Section III), and
//! locates parts in point clouds cropped to those constraints (Section IV).
//!
//! Data flows one way: event → store → learner → constraints; cloud → segment
//! → locate → detections → outcome → event. Only [`service`] knows gRPC.

pub mod app;
pub mod blacklist;
pub mod cloud;
pub mod config;
pub mod constraints;
pub mod depth;
pub mod engine;
pub mod events;
pub mod http1;
pub mod learner;
pub mod locate;
pub mod malloc;
pub(crate) mod maths;
pub mod mesh;
pub mod model_registry;
pub mod place;
pub mod segment;
pub mod segment_and_locate;
pub mod service;
pub mod stable_pose;
pub mod store;
pub mod web;
