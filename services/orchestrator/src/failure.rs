//! The paper's four failure modes (§V-D), told apart from what an episode left behind:
//! its actions, its poses and the scene's success states.
//!
//! - *premature termination*: Done, somewhere the target is not in view;
//! - *detection error*: the episode ran out of time although, at some step, a target
//!   instance was in view within 1.5 m (a success state) and the agent did not stop;
//! - *entrapment*: out of time, never in view, and boxed in at the end: the last
//!   [`ENTRAPMENT_STEPS`] poses stay within [`ENTRAPMENT_M`] of each other;
//! - *target outside the view*: out of time, never in view, still moving.

use domain::{Action, Episode, Pose};
use serde::{Deserialize, Serialize};
use sim::Scene;

/// Steps at the end of an episode examined for entrapment.
pub const ENTRAPMENT_STEPS: usize = 30;
/// An agent whose last poses all lie within this many metres (a box side) is trapped.
pub const ENTRAPMENT_M: f32 = 0.5;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureMode {
    TargetOutsideView,
    DetectionError,
    Entrapment,
    PrematureTermination,
}

impl FailureMode {
    pub const ALL: [FailureMode; 4] = [FailureMode::TargetOutsideView, FailureMode::DetectionError, FailureMode::Entrapment, FailureMode::PrematureTermination];

    pub fn name(self) -> &'static str {
        match self {
            FailureMode::TargetOutsideView => "target_outside_view",
            FailureMode::DetectionError => "detection_error",
            FailureMode::Entrapment => "entrapment",
            FailureMode::PrematureTermination => "premature_termination",
        }
    }
}

/// The failure mode of a failed episode; `None` for a success.
pub fn classify(scene: &Scene, ep: &Episode, actions: &[Action], poses: &[Pose], success: bool) -> Option<FailureMode> {
    if success {
        return None;
    }
    if actions.last() == Some(&Action::Done) {
        return Some(FailureMode::PrematureTermination);
    }
    let field = scene.field(ep.target);
    let seen = poses.iter().any(|p| scene.state(p).ok().and_then(|s| field.distance(s)) == Some(0));
    if seen {
        return Some(FailureMode::DetectionError);
    }
    let tail = &poses[poses.len().saturating_sub(ENTRAPMENT_STEPS)..];
    let span = |f: fn(&Pose) -> f32| tail.iter().map(f).fold(f32::NEG_INFINITY, f32::max) - tail.iter().map(f).fold(f32::INFINITY, f32::min);
    if tail.len() >= ENTRAPMENT_STEPS && span(|p| p.x) <= ENTRAPMENT_M && span(|p| p.z) <= ENTRAPMENT_M {
        return Some(FailureMode::Entrapment);
    }
    Some(FailureMode::TargetOutsideView)
}
