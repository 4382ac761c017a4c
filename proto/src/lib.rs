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
