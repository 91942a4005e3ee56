//! The oracles agree with the dynamics: following the expert from any state reaches a
//! success state in exactly the BFS distance, and success states are exactly the
//! states whose visible set holds the target.

use domain::{Action, Category};
use sim::oracle::{transition, DistanceField};
use sim::{Scene, State};

#[test]
fn following_the_expert_takes_exactly_the_optimal_number_of_actions() {
    for (name, target) in [("FloorPlan27", Category::Toaster), ("FloorPlan_Val2_4", Category::Television), ("FloorPlan404", Category::Sink)] {
        let scene = Scene::load(name, 0).unwrap();
        let field = scene.field(target);
        let mut checked = 0;
        for s in (0..scene.world.grid.state_count()).step_by(53) {
            let mut st = State::from_index(s);
            let Some(d) = field.distance(st) else { continue };
            for _ in 0..d {
                let a = field.expert(&scene.world, st).unwrap();
                assert_ne!(a, Action::Done);
                st = transition(&scene.world, st, a).0;
            }
            assert_eq!(field.distance(st), Some(0));
            assert_eq!(field.expert(&scene.world, st), Some(Action::Done));
            checked += 1;
        }
        assert!(checked > 50, "{name}: only {checked} reachable states sampled");
    }
}

#[test]
fn success_states_are_exactly_those_that_see_the_target() {
    let scene = Scene::load("FloorPlan205", 0).unwrap();
    let field = scene.field(Category::Television);
    for s in 0..scene.world.grid.state_count() {
        let sees = scene.visibility().visible(s).iter().any(|&id| scene.world.spec.object(id).unwrap().category == Category::Television);
        assert_eq!(field.actions[s] == 0, sees, "state {s}");
    }
}

#[test]
fn geodesic_metres_are_zero_only_at_success_positions_and_grow_by_legal_moves() {
    let scene = Scene::load("FloorPlan_Val3_1", 0).unwrap();
    let field: std::sync::Arc<DistanceField> = scene.field(Category::Fridge);
    let grid = &scene.world.grid;
    for c in 0..grid.cells.len() as u32 {
        let m = field.metres[c as usize];
        if !m.is_finite() {
            continue;
        }
        let success_here = (0..32).any(|k| field.actions[c as usize * 32 + k] == 0);
        assert_eq!(m == 0.0, success_here, "cell {c}");
        // Triangle inequality over every legal move.
        for h in 0..8u8 {
            if let Some(n) = grid.step(c, h) {
                let step = if h % 2 == 0 { 0.25 } else { 0.25 * std::f32::consts::SQRT_2 };
                assert!(field.metres[n as usize] <= m + step + 1e-4);
            }
        }
    }
}

/// A field to a point: its goal states are every heading and pitch of exactly the cells
/// within the radius, and its expert walks there from anywhere it can reach.
#[test]
fn the_field_to_a_point_ends_within_its_radius_at_any_heading() {
    let scene = Scene::load("FloorPlan27", 0).unwrap();
    let world = &scene.world;
    let (x, z) = world.grid.position(world.grid.cells.len() as u32 / 3);
    let field = DistanceField::to_point(world, x + 0.1, z - 0.2, 1.0);
    for s in 0..world.grid.state_count() {
        let (cx, cz) = world.grid.position(State::from_index(s).cell);
        assert_eq!(field.actions[s] == 0, (cx - x - 0.1).hypot(cz - z + 0.2) <= 1.0, "state {s}");
    }
    let mut walked = 0;
    for s in (0..world.grid.state_count()).step_by(97) {
        let mut st = State::from_index(s);
        let Some(d) = field.distance(st) else { continue };
        for _ in 0..d {
            let a = field.expert(world, st).unwrap();
            assert!(!matches!(a, Action::Done | Action::LookUp | Action::LookDown), "{a:?}: pitch never matters");
            st = transition(world, st, a).0;
        }
        assert_eq!(field.distance(st), Some(0));
        walked += usize::from(d > 0);
    }
    assert!(walked > 20, "only {walked} walks");
}
