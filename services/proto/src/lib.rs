//! The v1 wire contract of SageNav's services, generated from `proto/` at build time.
//!
//! Generated code stays in a private module; this crate re-exports one module per
//! service package, plus the file descriptor set that gRPC reflection serves.

pub mod codec;

mod generated {
    #![allow(clippy::all, clippy::pedantic, missing_docs)]
    include!(concat!(env!("OUT_DIR"), "/sagenav.rs"));
}

/// `sagenav.sim.v1`: the simulator.
pub mod sim {
    pub use crate::generated::sagenav::sim::v1::*;
}
/// `sagenav.scenegraph.v1`: the scene-graph service (draft).
pub mod scenegraph {
    pub use crate::generated::sagenav::scenegraph::v1::*;
}
/// `sagenav.planner.v1`: the planner service (draft).
pub mod planner {
    pub use crate::generated::sagenav::planner::v1::*;
}
/// `sagenav.policy.v1`: the policy service (draft).
pub mod policy {
    pub use crate::generated::sagenav::policy::v1::*;
}
/// `sagenav.orchestrator.v1`: the orchestrator service (draft).
pub mod orchestrator {
    pub use crate::generated::sagenav::orchestrator::v1::*;
}

/// Encoded `FileDescriptorSet` of every SageNav proto, for `tonic-reflection`.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/sagenav_descriptor.bin"));
