//! The scene catalogue: THOR's scene names and the paper's splits (§V-A; DESIGN.md §3).

use domain::{Benchmark, RoomType, ServiceError, Split};

/// iTHOR floor-plan number ranges per room type: 1–30, 201–230, 301–330, 401–430.
fn ithor_base(room: RoomType) -> u32 {
    match room {
        RoomType::Kitchen => 0,
        RoomType::LivingRoom => 200,
        RoomType::Bedroom => 300,
        RoomType::Bathroom => 400,
    }
}

/// What a scene name denotes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SceneKind {
    /// A single iTHOR-like room; `index` is 1..=30 within its type.
    Ithor { room: RoomType, index: u32 },
    /// A RoboTHOR-like apartment.
    Robothor,
}

/// Parses a THOR scene name, rejecting anything outside the catalogue.
pub fn parse_scene(name: &str) -> Result<SceneKind, ServiceError> {
    let unknown = || ServiceError::NotFound { kind: "scene", name: name.to_string() };
    if let Some(k) = name.strip_prefix(GENERATED_PREFIX) {
        return match k.parse::<u32>() {
            Ok(n) if (1..=MAX_GENERATED).contains(&n) && k == n.to_string() => Ok(SceneKind::Robothor),
            _ => Err(unknown()),
        };
    }
    if let Some(rest) = name.strip_prefix("FloorPlan_") {
        return if robothor_scenes().iter().any(|s| s == name) && !rest.is_empty() {
            Ok(SceneKind::Robothor)
        } else {
            Err(unknown())
        };
    }
    let n: u32 = name.strip_prefix("FloorPlan").and_then(|s| s.parse().ok()).ok_or_else(unknown)?;
    for room in RoomType::ALL {
        let base = ithor_base(room);
        if (base + 1..=base + 30).contains(&n) && name == format!("FloorPlan{n}") {
            return Ok(SceneKind::Ithor { room, index: n - base });
        }
    }
    Err(unknown())
}

/// All 120 iTHOR-like scene names, by type then number.
pub fn ithor_scenes() -> Vec<String> {
    RoomType::ALL
        .iter()
        .flat_map(|&r| (1..=30).map(move |i| format!("FloorPlan{}", ithor_base(r) + i)))
        .collect()
}

/// All 89 RoboTHOR-like apartment names.
pub fn robothor_scenes() -> Vec<String> {
    let mut v = Vec::with_capacity(89);
    for a in 1..=12 {
        for b in 1..=5 {
            v.push(format!("FloorPlan_Train{a}_{b}"));
        }
    }
    for a in 1..=3 {
        for b in 1..=5 {
            v.push(format!("FloorPlan_Val{a}_{b}"));
        }
    }
    for a in 1..=14 {
        v.push(format!("FloorPlan_Test{a}"));
    }
    v
}

/// Name prefix of the generated apartments: `FloorPlan_Gen1` to `FloorPlan_Gen100000`.
pub const GENERATED_PREFIX: &str = "FloorPlan_Gen";
/// The most generated apartments there are names for.
pub const MAX_GENERATED: u32 = 100_000;

/// The first `n` generated apartments: RoboTHOR-like apartments from the same generator,
/// each seeded by its name, that belong to no split. Training may add them to the 60
/// Train apartments (`sagenav train --generated-apartments`), as ProcTHOR's houses are
/// added to THOR's; val and test never hold them.
pub fn generated_apartments(n: u32) -> Vec<String> {
    (1..=n.min(MAX_GENERATED)).map(|k| format!("{GENERATED_PREFIX}{k}")).collect()
}

/// Every scene name of a benchmark.
pub fn all_scenes(benchmark: Benchmark) -> Vec<String> {
    match benchmark {
        Benchmark::Ithor => ithor_scenes(),
        Benchmark::Robothor => robothor_scenes(),
    }
}

/// The scenes of a split, as the paper states it: iTHOR train = the first 20 of each
/// type, val = the next 5, test = the last 5; RoboTHOR train = the 60 Train apartments,
/// val = FloorPlan_Val1_*, test = FloorPlan_Val2_* and FloorPlan_Val3_*.
pub fn split_scenes(benchmark: Benchmark, split: Split) -> Vec<String> {
    match benchmark {
        Benchmark::Ithor => {
            let range = match split {
                Split::Train => 1..=20,
                Split::Val => 21..=25,
                Split::Test => 26..=30,
            };
            RoomType::ALL
                .iter()
                .flat_map(|&r| range.clone().map(move |i| format!("FloorPlan{}", ithor_base(r) + i)))
                .collect()
        }
        Benchmark::Robothor => robothor_scenes()
            .into_iter()
            .filter(|s| match split {
                Split::Train => s.starts_with("FloorPlan_Train"),
                Split::Val => s.starts_with("FloorPlan_Val1_"),
                Split::Test => s.starts_with("FloorPlan_Val2_") || s.starts_with("FloorPlan_Val3_"),
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn catalogue_sizes_match_thor() {
        assert_eq!(ithor_scenes().len(), 120);
        assert_eq!(robothor_scenes().len(), 89);
        assert_eq!(split_scenes(Benchmark::Ithor, Split::Train).len(), 80);
        assert_eq!(split_scenes(Benchmark::Ithor, Split::Test).len(), 20);
        assert_eq!(split_scenes(Benchmark::Robothor, Split::Train).len(), 60);
        assert_eq!(split_scenes(Benchmark::Robothor, Split::Val).len(), 5);
        assert_eq!(split_scenes(Benchmark::Robothor, Split::Test).len(), 10);
    }

    #[test]
    fn names_parse_or_are_rejected() {
        assert_eq!(parse_scene("FloorPlan26").unwrap(), SceneKind::Ithor { room: RoomType::Kitchen, index: 26 });
        assert_eq!(parse_scene("FloorPlan430").unwrap(), SceneKind::Ithor { room: RoomType::Bathroom, index: 30 });
        assert_eq!(parse_scene("FloorPlan_Val2_3").unwrap(), SceneKind::Robothor);
        assert_eq!(parse_scene("FloorPlan_Gen1").unwrap(), SceneKind::Robothor);
        assert_eq!(parse_scene("FloorPlan_Gen100000").unwrap(), SceneKind::Robothor);
        for bad in ["FloorPlan_Gen0", "FloorPlan_Gen01", "FloorPlan_Gen100001", "FloorPlan_Gen", "FloorPlan_Gen+1", "FloorPlan_Gen1 "] {
            assert!(matches!(parse_scene(bad), Err(ServiceError::NotFound { .. })), "{bad}");
        }
        assert_eq!(generated_apartments(3), ["FloorPlan_Gen1", "FloorPlan_Gen2", "FloorPlan_Gen3"]);
        let all: Vec<String> = [Split::Train, Split::Val, Split::Test].iter().flat_map(|&s| split_scenes(Benchmark::Robothor, s)).collect();
        assert!(generated_apartments(1000).iter().all(|g| !all.contains(g)), "no split holds a generated apartment");
        for bad in ["FloorPlan31", "FloorPlan0", "FloorPlan026", "FloorPlan_Val4_1", "Kitchen", ""] {
            assert!(matches!(parse_scene(bad), Err(ServiceError::NotFound { .. })), "{bad}");
        }
    }
}
