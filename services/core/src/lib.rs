//! SageNav's shared vocabulary: poses and actions on the THOR grid, object categories and
//! room types, observations, episodes, and the service traits that every transport
//! (in-process or gRPC) implements.
//!
//! This crate does no I/O and holds no algorithms beyond validation: the simulator,
//! the task and the services live in their own crates.

mod category;
mod episode;
mod error;
mod observation;
mod pose;
mod simulator;
pub mod trace;

pub use category::{Category, RoomType, ZERO_SHOT_UNSEEN};
pub use episode::{Benchmark, Episode, Split};
pub use error::{Result, ServiceError};
pub use observation::{CellStats, Detection, Features, FloorScan, Frame, Observation, ObserveOptions, FEATURE_GRID};
pub use pose::{Action, GRID_STEP, Pose, PITCHES, YAWS};
pub use simulator::{PathInfo, SceneInfo, SessionId, Simulator, StepResult};
