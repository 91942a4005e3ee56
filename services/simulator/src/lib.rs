//! THOR-grid indoor worlds for object-goal navigation (SAGE-Nav §III, DESIGN.md §3).
//!
//! Scenes are generated procedurally from their THOR names, built into a rapier world for
//! collision and ray casting, rendered egocentrically, and queried for visibility and
//! shortest paths. The simulator knows nothing of rewards, success or termination: those
//! belong to the task in `orchestrator`.

pub mod catalog;
mod generate;
pub mod scene;
pub mod world;
pub mod oracle;
pub mod render;
pub mod image;
mod store;
mod service;
pub mod grpc;
pub mod fault;

pub use catalog::{all_scenes, generated_apartments, parse_scene, split_scenes, SceneKind, GENERATED_PREFIX, MAX_GENERATED};
pub use generate::{fnv1a, generate, WALL_HEIGHT};
pub use scene::{Object, Part, Rect, Room, SceneSpec, Shape};
pub use world::{Camera, NavGrid, RoomView, State, World, AGENT_RADIUS, CAMERA_HEIGHT, HEADING_DELTA};
pub use store::{Scene, SceneStore};
pub use service::{CacheStats, SimulatorConfig, SimulatorService, MAX_RESOLUTION};
