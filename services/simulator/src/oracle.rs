//! Oracles over the reachable state graph: which instances each state sees, the fewest
//! actions to a success state of a category (BFS), geodesic metres to the nearest success
//! position (Dijkstra over the grid) and the expert's next action.

use std::cmp::Ordering;
use std::collections::{BinaryHeap, VecDeque};

use domain::{Action, Category, GRID_STEP, PITCHES, YAWS};

use crate::world::{Camera, State, World, HEADING_DELTA};

/// Unreachable marker in [`DistanceField::actions`].
pub const UNREACHABLE: u16 = u16::MAX;

/// The visible set of every state, in compressed-row form.
#[derive(Debug, Clone)]
pub struct VisibilityTable {
    offsets: Vec<u32>,
    ids: Vec<u32>,
}

impl VisibilityTable {
    /// Runs the success-test visibility check for every state and nearby object.
    pub fn compute(world: &World) -> VisibilityTable {
        let qp = world.query();
        let grid = &world.grid;
        let mut offsets = Vec::with_capacity(grid.state_count() + 1);
        let mut ids = Vec::new();
        offsets.push(0);
        for cell in 0..grid.cells.len() as u32 {
            let (x, z) = grid.position(cell);
            let nearby: Vec<u32> = world.nearby_objects(x, z).collect();
            for yaw in 0..8 {
                for pitch in 0..4 {
                    let cam = Camera::new(x, z, YAWS[yaw] as f32, PITCHES[pitch] as f32);
                    ids.extend(nearby.iter().copied().filter(|&id| world.is_visible(&qp, &cam, id)));
                    offsets.push(ids.len() as u32);
                }
            }
        }
        VisibilityTable { offsets, ids }
    }

    /// Instances visible from state index `s`, ascending.
    pub fn visible(&self, s: usize) -> &[u32] {
        &self.ids[self.offsets[s] as usize..self.offsets[s + 1] as usize]
    }
}

/// Distances to the success states of one category.
#[derive(Debug, Clone)]
pub struct DistanceField {
    /// Fewest actions to a success state, per state index; [`UNREACHABLE`] if none.
    pub actions: Vec<u16>,
    /// Geodesic metres to the nearest success position, per cell; infinite if none.
    pub metres: Vec<f32>,
}

#[derive(PartialEq)]
struct Entry(f32, u32);
impl Eq for Entry {}
impl PartialOrd for Entry {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Entry {
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1)) // min-heap
    }
}

impl DistanceField {
    /// BFS backwards from every state that sees an instance of `category`.
    pub fn compute(world: &World, vis: &VisibilityTable, category: Category) -> DistanceField {
        DistanceField::to_states(world, |s| vis.visible(s).iter().any(|&id| world.spec.object(id).is_some_and(|o| o.category == category)))
    }

    /// Distances to every state within `radius` metres (straight line, on the floor) of
    /// the point `(x, z)`, at any heading and pitch: a waypoint counts as reached there.
    pub fn to_point(world: &World, x: f32, z: f32, radius: f32) -> DistanceField {
        let near: Vec<bool> = (0..world.grid.cells.len() as u32)
            .map(|c| {
                let (cx, cz) = world.grid.position(c);
                (cx - x).hypot(cz - z) <= radius
            })
            .collect();
        DistanceField::to_states(world, |s| near[s / 32])
    }

    /// BFS backwards from every state where `success(state index)` holds.
    pub fn to_states(world: &World, success: impl Fn(usize) -> bool) -> DistanceField {
        let grid = &world.grid;
        let n = grid.state_count();
        let mut actions = vec![UNREACHABLE; n];
        let mut queue = VecDeque::new();
        let mut success_cell = vec![false; grid.cells.len()];
        for (s, a) in actions.iter_mut().enumerate() {
            if success(s) {
                *a = 0;
                queue.push_back(s);
                success_cell[s / 32] = true;
            }
        }
        while let Some(s) = queue.pop_front() {
            let d = actions[s] + 1;
            let st = State::from_index(s);
            let relax = |p: State, actions: &mut Vec<u16>, queue: &mut VecDeque<usize>| {
                let i = p.index();
                if actions[i] == UNREACHABLE {
                    actions[i] = d;
                    queue.push_back(i);
                }
            };
            // Predecessors: RotateLeft from yaw+1, RotateRight from yaw−1,
            // LookUp from pitch+1, LookDown from pitch−1, MoveAhead from the cell behind.
            relax(State { yaw: (st.yaw + 1) % 8, ..st }, &mut actions, &mut queue);
            relax(State { yaw: (st.yaw + 7) % 8, ..st }, &mut actions, &mut queue);
            if st.pitch < 3 {
                relax(State { pitch: st.pitch + 1, ..st }, &mut actions, &mut queue);
            }
            if st.pitch > 0 {
                relax(State { pitch: st.pitch - 1, ..st }, &mut actions, &mut queue);
            }
            let (i, j) = grid.cells[st.cell as usize];
            let (di, dj) = HEADING_DELTA[st.yaw as usize];
            if let Some(prev) = grid.cell_at(i - di, j - dj) {
                if grid.step(prev, st.yaw) == Some(st.cell) {
                    relax(State { cell: prev, ..st }, &mut actions, &mut queue);
                }
            }
        }
        // Geodesic metres: Dijkstra over the (symmetric) legal-move graph.
        let mut metres = vec![f32::INFINITY; grid.cells.len()];
        let mut heap = BinaryHeap::new();
        for (c, &ok) in success_cell.iter().enumerate() {
            if ok {
                metres[c] = 0.0;
                heap.push(Entry(0.0, c as u32));
            }
        }
        while let Some(Entry(d, c)) = heap.pop() {
            if d > metres[c as usize] {
                continue;
            }
            for h in 0..8u8 {
                if let Some(nc) = grid.step(c, h) {
                    let nd = d + if h % 2 == 0 { GRID_STEP } else { GRID_STEP * std::f32::consts::SQRT_2 };
                    if nd < metres[nc as usize] {
                        metres[nc as usize] = nd;
                        heap.push(Entry(nd, nc));
                    }
                }
            }
        }
        DistanceField { actions, metres }
    }

    /// The fewest actions from state `s`, if reachable.
    pub fn distance(&self, s: State) -> Option<u32> {
        let d = self.actions[s.index()];
        (d != UNREACHABLE).then_some(d as u32)
    }

    /// The expert's action at `s`: Done in a success state, otherwise the first action
    /// (in [`Action::ALL`] order) that lowers the distance by one.
    pub fn expert(&self, world: &World, s: State) -> Option<Action> {
        let d = self.distance(s)?;
        if d == 0 {
            return Some(Action::Done);
        }
        Action::ALL[..5].iter().copied().find(|&a| {
            let next = transition(world, s, a).0;
            self.distance(next) == Some(d - 1)
        })
    }
}

/// The THOR-grid transition: the next state and whether the action took effect.
pub fn transition(world: &World, s: State, action: Action) -> (State, bool) {
    match action {
        Action::MoveAhead => match world.grid.step(s.cell, s.yaw) {
            Some(cell) => (State { cell, ..s }, true),
            None => (s, false),
        },
        Action::RotateLeft => (State { yaw: (s.yaw + 7) % 8, ..s }, true),
        Action::RotateRight => (State { yaw: (s.yaw + 1) % 8, ..s }, true),
        Action::LookUp if s.pitch > 0 => (State { pitch: s.pitch - 1, ..s }, true),
        Action::LookDown if s.pitch < 3 => (State { pitch: s.pitch + 1, ..s }, true),
        Action::LookUp | Action::LookDown => (s, false),
        Action::Done => (s, true),
    }
}

/// Free cells of the largest connected component of the legal-move graph, ascending.
pub fn largest_component(world: &World) -> Vec<u32> {
    let grid = &world.grid;
    let mut comp = vec![u32::MAX; grid.cells.len()];
    let mut best: Vec<u32> = Vec::new();
    for start in 0..grid.cells.len() as u32 {
        if comp[start as usize] != u32::MAX {
            continue;
        }
        let mut members = vec![start];
        comp[start as usize] = start;
        let mut k = 0;
        while k < members.len() {
            let c = members[k];
            k += 1;
            for h in 0..8 {
                if let Some(n) = grid.step(c, h) {
                    if comp[n as usize] == u32::MAX {
                        comp[n as usize] = start;
                        members.push(n);
                    }
                }
            }
        }
        if members.len() > best.len() {
            best = members;
        }
    }
    best.sort_unstable();
    best
}
