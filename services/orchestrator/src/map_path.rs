//! Shortest paths over what the agent has seen: the geometry of the space its scans
//! covered, and open floor wherever it has not looked yet (the free-space assumption of
//! frontier exploration). The map teacher ([`crate::train::Teacher::Map`]) labels with
//! these paths, so its labels depend on nothing the agent could not have observed.

use std::collections::VecDeque;

use domain::Action;
use policy::SpatialMemory;
use sim::{State, World, HEADING_DELTA};

/// The first action of a fewest-action path from `s` to any cell within `radius`
/// metres of the floor point `(x, z)`: MoveAhead, RotateLeft or RotateRight, preferred
/// in that order among equally short paths. `None` if `s` is already there or no path
/// exists.
///
/// The path runs over the world's grid box. A cell the agent's map holds (seen free,
/// seen as wall, or a failed move into it) is entered only as the world allows: it must
/// be one of the grid's free cells, reached by a legal move when the path comes from a
/// seen cell. A cell the map does not hold is taken as free, and entered from anywhere.
/// The map's failed moves are never repeated.
pub fn first_action(world: &World, memory: &SpatialMemory, s: State, (x, z): (f32, f32), radius: f32) -> Option<Action> {
    let grid = &world.grid;
    let (ni, nj) = (grid.ni, grid.nj);
    let square = |i: i32, j: i32| (i >= grid.i0 && j >= grid.j0 && i < grid.i0 + ni && j < grid.j0 + nj).then(|| ((i - grid.i0) * nj + (j - grid.j0)) as usize);
    let reached = |i: i32, j: i32| (i as f32 * domain::GRID_STEP - x).hypot(j as f32 * domain::GRID_STEP - z) <= radius;
    let (si, sj) = grid.cells[s.cell as usize];
    if reached(si, sj) {
        return None;
    }
    // Visited per state (square · 8 + heading); the queue carries each path's first action.
    let mut visited = vec![false; (ni * nj) as usize * 8];
    visited[square(si, sj)? * 8 + s.yaw as usize] = true;
    let mut queue = VecDeque::from([(si, sj, s.yaw, None::<Action>)]);
    while let Some((i, j, h, first)) = queue.pop_front() {
        let (di, dj) = HEADING_DELTA[h as usize];
        let (ti, tj) = (i + di, j + dj);
        let enter = match (memory.cell(i, j), memory.cell(ti, tj)) {
            (_, Some(to)) if to.blocked => false,
            (_, None) => true,
            (None, Some(_)) => grid.cell_at(ti, tj).is_some(),
            (Some(_), Some(_)) => grid.cell_at(i, j).and_then(|c| grid.step(c, h)).is_some_and(|n| grid.cells[n as usize] == (ti, tj)),
        };
        let moves = [(enter, ti, tj, h, Action::MoveAhead), (true, i, j, (h + 7) % 8, Action::RotateLeft), (true, i, j, (h + 1) % 8, Action::RotateRight)];
        for (ok, ti, tj, th, a) in moves {
            let Some(k) = square(ti, tj).filter(|_| ok).map(|q| q * 8 + th as usize) else { continue };
            if std::mem::replace(&mut visited[k], true) {
                continue;
            }
            let first = first.unwrap_or(a);
            if reached(ti, tj) {
                return Some(first);
            }
            queue.push_back((ti, tj, th, Some(first)));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use domain::FloorScan;
    use sim::oracle::{transition, DistanceField};

    fn world() -> std::sync::Arc<sim::Scene> {
        sim::SimulatorService::default().scenes_store().get("FloorPlan1").expect("iTHOR scene")
    }

    /// Walks `first_action` from `s` until it returns `None`; the states visited.
    fn walk(world: &World, memory: &mut SpatialMemory, mut s: State, goal: (f32, f32), radius: f32) -> Vec<State> {
        let mut states = vec![s];
        while let Some(a) = first_action(world, memory, s, goal, radius) {
            let (next, moved) = transition(world, s, a);
            // The navigator's record of the step: the pose, and whether a move failed.
            memory.observe(&world.grid.pose(next), &FloorScan::default(), a == Action::MoveAhead && !moved);
            s = next;
            states.push(s);
            assert!(states.len() < 2000, "the walk does not end");
        }
        states
    }

    #[test]
    fn with_the_whole_grid_seen_the_path_is_the_true_shortest_one() {
        let scene = world();
        let w = &scene.world;
        let mut memory = SpatialMemory::new();
        // Every square of the grid's box seen: the free cells as stood in, the rest as wall.
        let g = &w.grid;
        let walls = (g.i0..g.i0 + g.ni).flat_map(|i| (g.j0..g.j0 + g.nj).map(move |j| (i, j))).filter(|&(i, j)| g.cell_at(i, j).is_none());
        let scan = FloorScan { floor: vec![], walls: walls.map(|(i, j)| [i as f32 * domain::GRID_STEP, j as f32 * domain::GRID_STEP]).collect() };
        for c in 0..g.cells.len() as u32 {
            memory.observe(&g.pose(State { cell: c, yaw: 0, pitch: 1 }), &scan, false);
        }
        let (from, to) = (0u32, w.grid.cells.len() as u32 - 1);
        let (gx, gz) = w.grid.position(to);
        let field = DistanceField::to_point(w, gx, gz, 0.3);
        let s = State { cell: from, yaw: 0, pitch: 1 };
        let states = walk(w, &mut memory, s, (gx, gz), 0.3);
        assert_eq!(states.len() as u32 - 1, field.distance(s).expect("reachable"), "as many actions as the true shortest path");
        let end = *states.last().unwrap();
        assert_eq!(field.distance(end), Some(0));
    }

    #[test]
    fn over_an_empty_map_a_failed_move_is_marked_and_routed_around() {
        let scene = world();
        let w = &scene.world;
        let mut memory = SpatialMemory::new();
        let (from, to) = (0u32, w.grid.cells.len() as u32 - 1);
        let (gx, gz) = w.grid.position(to);
        let s = State { cell: from, yaw: 0, pitch: 1 };
        // Nothing seen: every unknown cell counts as free, so the walk learns the walls
        // only from its failed moves, and still arrives.
        let states = walk(w, &mut memory, s, (gx, gz), 0.3);
        let end = *states.last().unwrap();
        let (ex, ez) = w.grid.position(end.cell);
        assert!((ex - gx).hypot(ez - gz) <= 0.3, "ends within reach of the goal");
        let field = DistanceField::to_point(w, gx, gz, 0.3);
        assert!(states.len() as u32 - 1 >= field.distance(s).unwrap(), "never shorter than the true shortest path");
    }

    #[test]
    fn at_the_goal_or_cut_off_there_is_no_action() {
        let scene = world();
        let w = &scene.world;
        let memory = SpatialMemory::new();
        let s = State { cell: 0, yaw: 0, pitch: 1 };
        let (x, z) = w.grid.position(0);
        assert_eq!(first_action(w, &memory, s, (x, z), 0.3), None);
        // A goal outside the grid's box cannot be reached.
        assert_eq!(first_action(w, &memory, s, (x + 1000.0, z), 0.3), None);
    }
}
