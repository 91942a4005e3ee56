//! Object categories and room types (DESIGN.md §3): the 22 ObjectNav targets of the iTHOR
//! line, the furniture and receptacles they stand on, structure, and distractors.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::ServiceError;

macro_rules! categories {
    ($($name:ident),* $(,)?) => {
        /// Every category the simulator places. The first 22 are the navigation targets.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
        #[repr(u16)]
        pub enum Category { $($name),* }

        impl Category {
            /// All categories, targets first, in a fixed order (their `u16` codes).
            pub const ALL: &'static [Category] = &[$(Category::$name),*];

            /// The category's THOR-style name.
            pub fn name(self) -> &'static str {
                match self { $(Category::$name => stringify!($name)),* }
            }
        }
    };
}

categories! {
    // The 22 targets, alphabetical as in the iTHOR ObjectNav lists.
    AlarmClock, Book, Bowl, CellPhone, Chair, CoffeeMachine, DeskLamp, FloorLamp, Fridge,
    GarbageCan, Kettle, Laptop, LightSwitch, Microwave, Pan, Plate, Pot, RemoteControl, Sink,
    StoveBurner, Television, Toaster,
    // Structure.
    Floor, Wall, Ceiling, Door, Window,
    // Furniture and receptacles.
    CounterTop, Cabinet, Oven, DiningTable, CoffeeTable, SideTable, Sofa, ArmChair, TVStand,
    Dresser, Bed, Desk, Shelf, Toilet, Bathtub, Mirror,
    // Distractors.
    Painting, HousePlant, Pillow, Towel, Mug, Apple, Vase, SoapBottle, ToiletPaper, Statue,
}

/// The six categories held out of training in the zero-shot protocol (AKGVP).
pub const ZERO_SHOT_UNSEEN: [Category; 6] = [
    Category::Bowl,
    Category::DeskLamp,
    Category::Laptop,
    Category::LightSwitch,
    Category::Plate,
    Category::StoveBurner,
];

impl Category {
    /// Number of navigation targets; they occupy codes `0..TARGET_COUNT`.
    pub const TARGET_COUNT: usize = 22;

    /// The 22 navigation targets.
    pub fn targets() -> &'static [Category] {
        &Self::ALL[..Self::TARGET_COUNT]
    }

    /// Whether this category can be an episode's target.
    pub fn is_target(self) -> bool {
        (self as usize) < Self::TARGET_COUNT
    }

    /// Whether the zero-shot protocol holds this category out of training.
    pub fn is_zero_shot_unseen(self) -> bool {
        ZERO_SHOT_UNSEEN.contains(&self)
    }

    /// The category's stable numeric code (its position in [`Category::ALL`]).
    pub fn code(self) -> u16 {
        self as u16
    }

    /// The category with the given code.
    pub fn from_code(code: u16) -> Option<Category> {
        Self::ALL.get(code as usize).copied()
    }

    /// Floor, walls, ceiling, doors and windows: geometry rather than objects.
    pub fn is_structure(self) -> bool {
        matches!(self, Category::Floor | Category::Wall | Category::Ceiling | Category::Door | Category::Window)
    }
}

impl fmt::Display for Category {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Category {
    type Err = ServiceError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .iter()
            .copied()
            .find(|c| c.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| ServiceError::invalid("category", format!("unknown category {s:?}")))
    }
}

impl Serialize for Category {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for Category {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// The four iTHOR room types.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RoomType {
    Kitchen,
    LivingRoom,
    Bedroom,
    Bathroom,
}

impl RoomType {
    pub const ALL: [RoomType; 4] = [RoomType::Kitchen, RoomType::LivingRoom, RoomType::Bedroom, RoomType::Bathroom];

    /// The target categories placed in a room of this type (DESIGN.md §3's table).
    pub fn targets(self) -> &'static [Category] {
        use Category::*;
        match self {
            RoomType::Kitchen => &[
                Bowl, Chair, CoffeeMachine, Fridge, GarbageCan, Kettle, LightSwitch, Microwave, Pan,
                Plate, Pot, Sink, StoveBurner, Toaster, CellPhone,
            ],
            RoomType::LivingRoom => &[
                Book, CellPhone, Chair, DeskLamp, FloorLamp, GarbageCan, Laptop, LightSwitch,
                RemoteControl, Television,
            ],
            RoomType::Bedroom => &[AlarmClock, Book, CellPhone, Chair, DeskLamp, GarbageCan, Laptop, LightSwitch],
            RoomType::Bathroom => &[GarbageCan, LightSwitch, Sink],
        }
    }

    /// snake_case name, as in episode files.
    pub fn name(self) -> &'static str {
        match self {
            RoomType::Kitchen => "kitchen",
            RoomType::LivingRoom => "living_room",
            RoomType::Bedroom => "bedroom",
            RoomType::Bathroom => "bathroom",
        }
    }
}

impl fmt::Display for RoomType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_and_targets_come_first() {
        for &c in Category::ALL {
            assert_eq!(Category::from_code(c.code()), Some(c));
            assert_eq!(c.name().parse::<Category>().unwrap(), c);
        }
        assert_eq!(Category::targets().len(), 22);
        assert_eq!(Category::targets().last(), Some(&Category::Toaster));
        assert!(!Category::Floor.is_target());
    }

    #[test]
    fn room_tables_match_the_design() {
        let counts: Vec<usize> = RoomType::ALL.iter().map(|r| r.targets().len()).collect();
        assert_eq!(counts, [15, 10, 8, 3]);
        let mut union: Vec<Category> = RoomType::ALL.iter().flat_map(|r| r.targets().iter().copied()).collect();
        union.sort();
        union.dedup();
        assert_eq!(union, Category::targets());
    }
}
