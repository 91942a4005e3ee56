//! Poses and actions on the THOR grid (SAGE-Nav §III; DESIGN.md §3).
//!
//! Coordinates follow AI2-THOR: y is up, yaw 0 faces +z and yaw 90 faces +x, and a
//! positive pitch (THOR's "horizon") looks down.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::ServiceError;

/// Grid spacing of positions and the length of a straight MoveAhead, in metres.
pub const GRID_STEP: f32 = 0.25;
/// The eight headings, in degrees.
pub const YAWS: [u16; 8] = [0, 45, 90, 135, 180, 225, 270, 315];
/// The four camera pitches, in degrees (negative looks up).
pub const PITCHES: [i16; 4] = [-30, 0, 30, 60];

/// One of the six discrete actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Action {
    MoveAhead,
    RotateLeft,
    RotateRight,
    LookUp,
    LookDown,
    Done,
}

impl Action {
    /// All actions, in the order used for policy logits.
    pub const ALL: [Action; 6] = [
        Action::MoveAhead,
        Action::RotateLeft,
        Action::RotateRight,
        Action::LookUp,
        Action::LookDown,
        Action::Done,
    ];

    /// The action's THOR name.
    pub fn name(self) -> &'static str {
        match self {
            Action::MoveAhead => "MoveAhead",
            Action::RotateLeft => "RotateLeft",
            Action::RotateRight => "RotateRight",
            Action::LookUp => "LookUp",
            Action::LookDown => "LookDown",
            Action::Done => "Done",
        }
    }

    /// Index into [`Action::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// The action at `index` in [`Action::ALL`].
    pub fn from_index(index: usize) -> Option<Action> {
        Action::ALL.get(index).copied()
    }
}

impl fmt::Display for Action {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Action {
    type Err = ServiceError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Action::ALL
            .into_iter()
            .find(|a| a.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| {
                ServiceError::invalid("action", format!("unknown action {s:?}; expected one of MoveAhead, RotateLeft, RotateRight, LookUp, LookDown, Done"))
            })
    }
}

/// An agent pose: position on the floor (metres), heading and camera pitch (degrees).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub x: f32,
    pub z: f32,
    pub yaw: u16,
    pub pitch: i16,
}

impl Pose {
    /// Checks that the pose lies on the THOR grid; the error names the bad field.
    pub fn validate(&self) -> Result<(), ServiceError> {
        for (field, v) in [("pose.x", self.x), ("pose.z", self.z)] {
            if !v.is_finite() {
                return Err(ServiceError::invalid(field, format!("{v} is not a finite number")));
            }
            let k = v / GRID_STEP;
            if (k - k.round()).abs() > 1e-3 {
                return Err(ServiceError::invalid(
                    field,
                    format!("{v} is off the {GRID_STEP} m grid"),
                ));
            }
        }
        if !YAWS.contains(&self.yaw) {
            return Err(ServiceError::invalid(
                "pose.yaw",
                format!("{} is not one of 0, 45, …, 315", self.yaw),
            ));
        }
        if !PITCHES.contains(&self.pitch) {
            return Err(ServiceError::invalid(
                "pose.pitch",
                format!("{} is not one of -30, 0, 30, 60", self.pitch),
            ));
        }
        Ok(())
    }

    /// Integer grid coordinates of the position.
    pub fn grid(&self) -> (i32, i32) {
        ((self.x / GRID_STEP).round() as i32, (self.z / GRID_STEP).round() as i32)
    }

    /// Index of the heading in [`YAWS`].
    pub fn yaw_index(&self) -> usize {
        (self.yaw / 45) as usize % 8
    }

    /// Index of the pitch in [`PITCHES`].
    pub fn pitch_index(&self) -> usize {
        ((self.pitch + 30) / 30).clamp(0, 3) as usize
    }

    /// Parses `x,z,yaw,pitch`, as the CLI's `--pose` takes it.
    pub fn parse(s: &str) -> Result<Pose, ServiceError> {
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        if parts.len() != 4 {
            return Err(ServiceError::invalid("pose", format!("{s:?} is not x,z,yaw,pitch")));
        }
        let num = |i: usize, field: &str| -> Result<f32, ServiceError> {
            parts[i]
                .parse::<f32>()
                .map_err(|_| ServiceError::invalid(field, format!("{:?} is not a number", parts[i])))
        };
        let (x, z, yaw, pitch) = (num(0, "pose.x")?, num(1, "pose.z")?, num(2, "pose.yaw")?, num(3, "pose.pitch")?);
        let yaw = yaw.rem_euclid(360.0);
        let pose = Pose { x, z, yaw: yaw as u16, pitch: pitch as i16 };
        if yaw.fract() != 0.0 || pitch.fract() != 0.0 {
            return Err(ServiceError::invalid("pose", "yaw and pitch must be whole degrees"));
        }
        pose.validate()?;
        Ok(pose)
    }
}

impl fmt::Display for Pose {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:.2},{:.2},{},{}", self.x, self.z, self.yaw, self.pitch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_validation_names_the_field() {
        let ok = Pose { x: 1.25, z: 0.5, yaw: 45, pitch: 30 };
        assert!(ok.validate().is_ok());
        let nan = Pose { x: f32::NAN, ..ok };
        assert!(matches!(nan.validate(), Err(ServiceError::InvalidArgument { field, .. }) if field == "pose.x"));
        let off = Pose { z: 0.3, ..ok };
        assert!(matches!(off.validate(), Err(ServiceError::InvalidArgument { field, .. }) if field == "pose.z"));
        let yaw = Pose { yaw: 30, ..ok };
        assert!(matches!(yaw.validate(), Err(ServiceError::InvalidArgument { field, .. }) if field == "pose.yaw"));
        let pitch = Pose { pitch: 15, ..ok };
        assert!(matches!(pitch.validate(), Err(ServiceError::InvalidArgument { field, .. }) if field == "pose.pitch"));
    }

    #[test]
    fn pose_parses_and_round_trips_grid_indices() {
        let p = Pose::parse("1.5, 2.25, 315, -30").unwrap();
        assert_eq!(p.grid(), (6, 9));
        assert_eq!(p.yaw_index(), 7);
        assert_eq!(p.pitch_index(), 0);
        assert!(Pose::parse("1,2,3").is_err());
    }

    #[test]
    fn actions_parse_by_name_and_reject_others() {
        assert_eq!("movEahead".parse::<Action>().unwrap(), Action::MoveAhead);
        assert_eq!(Action::from_index(5), Some(Action::Done));
        let err = "Jump".parse::<Action>().unwrap_err();
        assert!(matches!(err, ServiceError::InvalidArgument { field, .. } if field == "action"));
    }
}
