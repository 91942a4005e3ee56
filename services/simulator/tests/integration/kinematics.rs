//! THOR-grid kinematics: 0.25 m moves (diagonals move ±0.25 on both axes), 45° turns,
//! 30° looks within −30…60, and blocked actions are no-ops that report failure.

use domain::{Action, Pose, Simulator};
use sim::{generate, SimulatorService, World};

fn free_pose(scene: &str) -> Pose {
    let world = World::build(generate(scene).unwrap());
    // A cell with all eight moves legal, so every heading can step.
    let c = (0..world.grid.cells.len() as u32).find(|&c| world.grid.moves[c as usize] == 0xFF).expect("an open cell");
    let (x, z) = world.grid.position(c);
    Pose { x, z, yaw: 0, pitch: 0 }
}

#[tokio::test]
async fn moves_follow_the_heading_on_the_grid() {
    let sim = SimulatorService::default();
    let start = free_pose("FloorPlan201");
    for (yaw, dx, dz) in [(0, 0.0, 0.25), (45, 0.25, 0.25), (90, 0.25, 0.0), (135, 0.25, -0.25), (180, 0.0, -0.25), (225, -0.25, -0.25), (270, -0.25, 0.0), (315, -0.25, 0.25)] {
        let s = sim.open("FloorPlan201", Pose { yaw, ..start }).await.unwrap();
        let r = sim.step(s, Action::MoveAhead).await.unwrap();
        assert!(r.action_succeeded, "yaw {yaw}");
        assert!((r.pose.x - start.x - dx).abs() < 1e-5 && (r.pose.z - start.z - dz).abs() < 1e-5, "yaw {yaw}: {:?}", r.pose);
    }
}

#[tokio::test]
async fn turns_and_looks_change_only_the_view() {
    let sim = SimulatorService::default();
    let start = free_pose("FloorPlan301");
    let s = sim.open("FloorPlan301", start).await.unwrap();
    let r = sim.step(s, Action::RotateLeft).await.unwrap();
    assert_eq!((r.pose.yaw, r.pose.x, r.pose.z), (315, start.x, start.z));
    let r = sim.step(s, Action::RotateRight).await.unwrap();
    assert_eq!(r.pose.yaw, 0);
    assert_eq!(sim.step(s, Action::LookUp).await.unwrap().pose.pitch, -30);
    let r = sim.step(s, Action::LookUp).await.unwrap();
    assert!(!r.action_succeeded && r.pose.pitch == -30, "cannot look above −30");
    for expect in [0, 30, 60] {
        assert_eq!(sim.step(s, Action::LookDown).await.unwrap().pose.pitch, expect);
    }
    let r = sim.step(s, Action::LookDown).await.unwrap();
    assert!(!r.action_succeeded && r.pose.pitch == 60, "cannot look below 60");
}

#[tokio::test]
async fn walking_into_a_wall_fails_and_leaves_the_pose_unchanged() {
    let sim = SimulatorService::default();
    let start = free_pose("FloorPlan401");
    let s = sim.open("FloorPlan401", start).await.unwrap();
    let mut last = start;
    for _ in 0..100 {
        let r = sim.step(s, Action::MoveAhead).await.unwrap();
        if !r.action_succeeded {
            assert_eq!(r.pose, last, "a failed move is a no-op");
            let spec = generate("FloorPlan401").unwrap();
            assert!(r.pose.z + 0.2 <= spec.bounds.z1 + 1e-4, "the body stays inside the walls");
            return;
        }
        last = r.pose;
    }
    panic!("never hit anything in 100 moves");
}

#[test]
fn no_free_cell_puts_the_body_inside_furniture() {
    // Every free cell is at least the body radius from every floor-standing part.
    for name in ["FloorPlan26", "FloorPlan212", "FloorPlan_Val2_2"] {
        let world = World::build(generate(name).unwrap());
        for c in 0..world.grid.cells.len() as u32 {
            let (x, z) = world.grid.position(c);
            for o in world.spec.objects.iter().filter(|o| !matches!(o.category, domain::Category::Floor | domain::Category::Ceiling)) {
                for p in &o.parts {
                    if p.min[1] > 1.5 || p.max[1] < 0.04 {
                        continue; // above the body or a floor slab
                    }
                    let dx = (p.min[0] - x).max(x - p.max[0]).max(0.0);
                    let dz = (p.min[2] - z).max(z - p.max[2]).max(0.0);
                    assert!(dx * dx + dz * dz >= 0.2 * 0.2 - 1e-3 || p.shape == sim::Shape::Cylinder, "{name}: cell ({x}, {z}) inside {} #{}", o.category, o.id);
                }
            }
        }
    }
}
