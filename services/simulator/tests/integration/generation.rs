//! Scenes are a pure function of their name, and every scene is furnished with its
//! room types' target categories.

use domain::{Benchmark, Category, RoomType};
use sim::{all_scenes, generate, World};

#[test]
fn the_same_name_gives_the_same_scene_and_different_names_differ() {
    for name in ["FloorPlan1", "FloorPlan230", "FloorPlan_Train3_2", "FloorPlan_Test14"] {
        assert_eq!(generate(name).unwrap(), generate(name).unwrap(), "{name}");
    }
    assert_ne!(generate("FloorPlan1").unwrap().objects, generate("FloorPlan2").unwrap().objects);
}

#[test]
fn every_scene_holds_its_room_types_targets() {
    let mut missing = Vec::new();
    for b in [Benchmark::Ithor, Benchmark::Robothor] {
        for name in all_scenes(b) {
            let spec = generate(&name).unwrap();
            for (i, room) in spec.rooms.iter().enumerate() {
                for &t in room.room_type.targets() {
                    if !spec.objects.iter().any(|o| o.category == t && o.room == i) {
                        missing.push(format!("{} lacks {t}", room.room_type));
                    }
                }
            }
        }
    }
    // Every (scene, room, target) slot is filled in all 209 scenes.
    let mut counts = std::collections::BTreeMap::new();
    for m in &missing {
        *counts.entry(m.as_str()).or_insert(0) += 1;
    }
    assert!(missing.is_empty(), "{} slots empty: {counts:#?}", missing.len());
}

#[test]
fn apartments_are_multi_room_and_larger_than_single_rooms() {
    let mean_area = |b| {
        let names = all_scenes(b);
        names.iter().map(|n| generate(n).unwrap().bounds.area()).sum::<f32>() / names.len() as f32
    };
    let (ithor, robothor) = (mean_area(Benchmark::Ithor), mean_area(Benchmark::Robothor));
    let ratio = robothor / ithor;
    assert!((2.0..3.0).contains(&ratio), "area ratio {ratio:.2} (iTHOR {ithor:.1} m², RoboTHOR {robothor:.1} m²)");
    for name in all_scenes(Benchmark::Robothor) {
        let spec = generate(&name).unwrap();
        assert!((3..=6).contains(&spec.rooms.len()), "{name}: {} rooms", spec.rooms.len());
        assert!(spec.rooms.iter().any(|r| r.room_type == RoomType::Kitchen));
    }
}

#[test]
fn every_room_of_an_apartment_is_reachable_from_the_largest_component() {
    for name in ["FloorPlan_Val2_1", "FloorPlan_Val3_5", "FloorPlan_Train7_3"] {
        let world = World::build(generate(&name).unwrap());
        let comp = sim::oracle::largest_component(&world);
        for (i, room) in world.spec.rooms.iter().enumerate() {
            let reached = comp.iter().any(|&c| {
                let (x, z) = world.grid.position(c);
                world.spec.room_at(x, z) == Some(i)
            });
            assert!(reached, "{name}: room {i} ({}) not connected", room.room_type);
        }
    }
}

#[test]
fn furniture_is_placed_on_the_floor_and_small_objects_on_receptacles() {
    let spec = generate("FloorPlan26").unwrap();
    let fridge = spec.objects.iter().find(|o| o.category == Category::Fridge).expect("a kitchen has a fridge");
    assert_eq!(fridge.bounds().0[1], 0.0);
    let toaster = spec.objects.iter().find(|o| o.category == Category::Toaster).expect("a toaster");
    assert!(toaster.bounds().0[1] > 0.5, "a toaster stands on a counter or table");
}
