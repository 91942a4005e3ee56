//! The learned policy of SAGE-Nav (§IV-C–E, DESIGN.md §6): the HSGE R-GCN encoder, the
//! GAFN gated fusion and a 2-layer LSTM actor-critic, in candle.

pub mod checkpoint;
pub mod clip;
pub mod gafn;
pub mod grpc;
pub mod f16_weights;
pub mod hsge;
pub mod input;
pub mod lstm;
pub mod model;
pub mod stop;

pub use checkpoint::{Checkpoint, CheckpointError};
pub use input::{egocentric, position_code, semantic_map, semantic_map_with, target_reach, CategoryTable, GoalTable, EgoCell, Sighting, TargetReach, EgoMap, GraphInput, GraphNode, LastAction, Memory, SpatialMemory, WaypointInput, CELLS, EGO_CELLS, EGO_MAP_DIM, LAST_ACTION_DIM, POS_DIM};
pub use stop::{StopEvidence, StopGate};
pub use model::{fresh, probabilities, sample_index, seeded, Policy, PolicyConfig, Recurrent, StepInput, StepOut, Without, ACTIONS, EGO_MAP_CODE};
