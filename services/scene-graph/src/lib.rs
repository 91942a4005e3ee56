//! The scene-graph service's library (SAGE-Nav §IV-B.1–2, DESIGN.md §4): perception with
//! a detector-noise model, MiniLM embeddings, the incremental hierarchical scene graph
//! (objects → functional groups → rooms), and instruction-relevant compact subgraphs.
//!
//! It does not summarise clusters (the planner does, asynchronously) and never reads the
//! simulator's room labels: those are only the evaluation's answer key.

mod embed;
mod error;
pub mod evaluate;
mod graph;
pub mod grpc;
pub mod perception;
pub mod rooms;
mod service;
mod subgraph;

pub use embed::{cosine, Embedder, TextEncoder};
pub use error::{GraphError, Result};
pub use graph::{iou, overlap, Edge, GraphConfig, IntegrateReport, Level, Node, NodeId, Relation, SceneGraph};
pub use perception::{NoiseConfig, ObjectDetection, Perceiver};
pub use rooms::{RoomConfig, RoomMap};
pub use subgraph::{boosted, relevance, ScoredNode, Subgraph, SubgraphConfig};
pub use service::GraphService;
