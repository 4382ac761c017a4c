//! The `locus.v1` gRPC API: generated messages, server and client stubs, and the
//! encoded descriptor set that server reflection serves.

/// Package `locus.v1`.
pub mod v1 {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("locus.v1");
}

/// The encoded `FileDescriptorSet` of every `locus.v1` file, with comments, for
/// `tonic-reflection`.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/locus_descriptor.bin"));

pub use prost_types;

/// world_from_object → the wire pose (quaternion in x, y, z, w order). The
/// one conversion shared by the server and the client.
#[must_use]
pub fn pose_from_isometry(pose: &nalgebra::Isometry3<f64>) -> v1::Pose {
    let t = pose.translation.vector;
    let q = pose.rotation.quaternion().coords;
    v1::Pose {
        position: Some(v1::Vec3 {
            x: t.x,
            y: t.y,
            z: t.z,
        }),
        orientation: Some(v1::Quaternion {
            x: q.x,
            y: q.y,
            z: q.z,
            w: q.w,
        }),
    }
}
