//! Episode specifications: which scene, which target, where the agent starts.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::{Category, Pose, RoomType, ServiceError};

/// The two benchmarks of the paper (§V-A).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Benchmark {
    Ithor,
    Robothor,
}

impl Benchmark {
    pub fn name(self) -> &'static str {
        match self {
            Benchmark::Ithor => "ithor",
            Benchmark::Robothor => "robothor",
        }
    }
}

impl fmt::Display for Benchmark {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Benchmark {
    type Err = ServiceError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "ithor" => Ok(Benchmark::Ithor),
            "robothor" => Ok(Benchmark::Robothor),
            _ => Err(ServiceError::invalid("benchmark", format!("unknown benchmark {s:?}; expected ithor or robothor"))),
        }
    }
}

/// Dataset splits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

impl fmt::Display for Split {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Split {
    type Err = ServiceError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "train" => Ok(Split::Train),
            "val" => Ok(Split::Val),
            "test" => Ok(Split::Test),
            _ => Err(ServiceError::invalid("split", format!("unknown split {s:?}; expected train, val or test"))),
        }
    }
}

/// One object-goal navigation episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// Stable id, e.g. `ithor-test-0042`.
    pub id: String,
    pub scene: String,
    /// Type of the scene (iTHOR) or of the room the agent starts in (RoboTHOR).
    pub room_type: RoomType,
    pub target: Category,
    pub start: Pose,
    /// Step budget: 200 in living rooms, 100 in other iTHOR rooms, 500 in RoboTHOR.
    pub t_max: u32,
    /// Fewest actions from `start` to a state where a target instance is visible (Done excluded).
    pub optimal_actions: u32,
    /// Geodesic metres from `start` to the nearest position with a success state.
    pub geodesic_m: f32,
    /// Whether the target is one of the zero-shot protocol's six unseen categories.
    pub unseen: bool,
}
