//! What the policy sees, built from the simulator's features and the compact subgraph:
//! the 7×7 semantic map F_v, and graph nodes and the waypoint as `[f_i; ψ(p_i)]` with
//! positions in the agent's egocentric frame.
//!
//! Positions are egocentric (right, up, forward relative to the agent's pose), as
//! DESIGN.md §6 asks: absolute room coordinates tell a step nothing about which way to
//! turn, while "1.2 m ahead, 0.5 m to the left" does.

use std::sync::Arc;

use domain::{Category, CellStats, Detection, Pose, FEATURE_GRID};
use scenegraph::{Embedder, Level, Relation, Subgraph};

/// Width of ψ(p).
pub const POS_DIM: usize = 32;
/// Statistics appended to each visual cell's embedding: mean depth, min depth, the
/// fraction of the cell covered, its goal relevance and the target's reach
/// ([`target_reach`]). Networks trained before the reach channel read the first four.
pub const CELL_STATS: usize = 5;
/// Horizontal distance within which a seen object counts as reached: the success
/// test's (`sim::world::VISIBILITY_DISTANCE`).
pub const REACH_M: f32 = 1.5;
/// Cells of F_v.
pub const CELLS: usize = FEATURE_GRID * FEATURE_GRID;

/// Egocentric `(right, up, forward)` of a world point for an agent at `pose`.
pub fn egocentric(pose: &Pose, p: [f32; 3]) -> [f32; 3] {
    let (sy, cy) = (pose.yaw as f32).to_radians().sin_cos();
    let (dx, dz) = (p[0] - pose.x, p[2] - pose.z);
    [dx * cy - dz * sy, p[1], dx * sy + dz * cy]
}

/// ψ(p): sin/cos of each egocentric axis at five wavelengths (16, 8, 4, 2, 1 m) — 30
/// values — and the sine and cosine of the bearing, 32 in all.
pub fn position_code(p: [f32; 3]) -> [f32; POS_DIM] {
    let mut out = [0.0; POS_DIM];
    let mut i = 0;
    for &v in &p {
        for k in 0..5 {
            let w = std::f32::consts::TAU / (16.0 / (1 << k) as f32);
            out[i] = (v * w).sin();
            out[i + 1] = (v * w).cos();
            i += 2;
        }
    }
    let bearing = p[0].atan2(p[2]);
    out[30] = bearing.sin();
    out[31] = bearing.cos();
    out
}

/// One node as the encoder receives it.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphNode {
    pub level: Level,
    /// `[f_i; ψ(p_i)]`.
    pub x: Vec<f32>,
}

/// The subgraph as the encoder receives it: nodes and typed edges by node index.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct GraphInput {
    pub nodes: Vec<GraphNode>,
    pub edges: Vec<(usize, usize, Relation)>,
    /// Per node, where known: an object's category and its egocentric position, so that
    /// a transport can send the node as these two when its f is its category's vector
    /// ([`crate::grpc::input_to_wire_cells`]). Empty, or one per node; the network does
    /// not read it.
    pub objects: Vec<Option<(Category, [f32; 3])>>,
}

/// `[f; ψ(p_ego)]`.
pub fn node_input(f: &[f32], p_ego: [f32; 3]) -> Vec<f32> {
    let mut x = f.to_vec();
    x.extend_from_slice(&position_code(p_ego));
    x
}

impl GraphInput {
    /// The subgraph seen from `pose`. Nodes whose embedding width is not `dim` are skipped.
    pub fn from_subgraph(sub: &Subgraph, pose: &Pose, dim: usize) -> Self {
        let mut index = std::collections::BTreeMap::new();
        let (mut nodes, mut objects) = (Vec::new(), Vec::new());
        for n in &sub.nodes {
            if n.node.embedding.len() != dim {
                continue;
            }
            index.insert(n.node.id, nodes.len());
            let ego = egocentric(pose, n.node.position);
            nodes.push(GraphNode { level: n.node.level, x: node_input(&n.node.embedding, ego) });
            objects.push(n.node.category.filter(|_| n.node.level == Level::Object).map(|c| (c, ego)));
        }
        let edges = sub.edges.iter().filter_map(|e| Some((*index.get(&e.from)?, *index.get(&e.to)?, e.relation))).collect();
        GraphInput { nodes, edges, objects }
    }
}

/// The waypoint: the planner's next target (or, without H-GP, the target category at
/// the agent's own position).
#[derive(Debug, Clone, PartialEq)]
pub struct WaypointInput {
    pub x: Vec<f32>,
}

impl WaypointInput {
    pub fn new(embedding: &[f32], pose: &Pose, position: [f32; 3]) -> Self {
        WaypointInput { x: node_input(embedding, egocentric(pose, position)) }
    }

    /// No planner: the target's embedding, at no particular place.
    pub fn target_only(embedding: &[f32]) -> Self {
        WaypointInput { x: node_input(embedding, [0.0; 3]) }
    }
}

/// Width of [`LastAction::features`]: a one-hot of the six actions and the no-effect bit.
pub const LAST_ACTION_DIM: usize = 7;

/// What the agent did at the previous step and whether it changed anything (a blocked
/// MoveAhead, a look past the pitch range leaves the pose as it was). The paper's
/// observation does not have it; without it a blocked move looks exactly like the step
/// before, and a greedy policy pushes into the obstacle until time runs out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LastAction {
    /// Index into `domain::Action::ALL`; `None` at an episode's first step.
    pub action: Option<usize>,
    pub no_effect: bool,
}

impl LastAction {
    /// `[one-hot(action); no_effect]`, all zero at the first step.
    pub fn features(&self) -> [f32; LAST_ACTION_DIM] {
        let mut f = [0.0; LAST_ACTION_DIM];
        if let Some(a) = self.action.filter(|&a| a < LAST_ACTION_DIM - 1) {
            f[a] = 1.0;
        }
        f[LAST_ACTION_DIM - 1] = f32::from(u8::from(self.no_effect));
        f
    }
}

/// `‖x‖`, at least 1e-6.
fn norm(x: &[f32]) -> f32 {
    x.iter().map(|g| g * g).sum::<f32>().sqrt().max(1e-6)
}

/// A category embedding's relevance to the goal, `max(cos(e, q), 0)⁴`; `goal_norm` is
/// `norm(goal)`.
fn goal_relevance(e: &[f32], goal: &[f32], goal_norm: f32) -> f32 {
    let (mut dot, mut sq) = (0.0f32, 0.0f32);
    for (b, g) in e.iter().zip(goal.iter().chain(std::iter::repeat(&0.0))) {
        dot += b * g;
        sq += b * b;
    }
    (dot / (sq.sqrt().max(1e-6) * goal_norm)).max(0.0).powi(4)
}

/// A detection within [`REACH_M`] of the agent, as the stop gate weighs it
/// ([`crate::StopGate`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sighting {
    /// `max(cos(e_c, q), 0)⁴` of its category against the target's.
    pub relevance: f32,
    /// Horizontal distance from the agent to the detection's centroid, metres. The
    /// centroid is the mean of the *visible* surface, so for a deep object (a fridge, a
    /// sink in its counter) it lies nearer than the object's own centre, which the
    /// success test measures.
    pub distance_m: f32,
}

/// What the agent sees of the target within reach: per F_v cell the `reach` channel,
/// and the detections behind it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TargetReach {
    /// Per cell, the largest relevance of a sighting whose image box covers it, else 0.
    pub cells: Vec<f32>,
    pub sightings: Vec<Sighting>,
}

/// Per cell, whether something like the target is seen there within reach: the largest
/// `max(cos(e_c, q), 0)⁴` over the detections whose image box covers the cell and whose
/// visible surface is within [`REACH_M`] of the agent on the floor, else 0. Depth and
/// semantics say it together; the other channels say it only apart (a cell's depth is
/// every pixel's, its relevance every distance's), and stopping at the right place is
/// what the policy got wrong most (DESIGN §7; README *Results*). The sightings are the
/// detections within reach, for the stop gate.
pub fn target_reach(detections: &[Detection], resolution: u32, pose: &Pose, embedder: &dyn Embedder, goal: &[f32]) -> scenegraph::Result<TargetReach> {
    let mut out = TargetReach { cells: vec![0.0f32; CELLS], sightings: Vec::new() };
    let goal_norm = norm(goal);
    let res = resolution.max(1) as usize;
    let g = FEATURE_GRID;
    for d in detections {
        let (dx, dz) = (d.centroid[0] - pose.x, d.centroid[2] - pose.z);
        if dx * dx + dz * dz > REACH_M * REACH_M {
            continue;
        }
        let relevance = goal_relevance(&embedder.embed(d.category.name())?, goal, goal_norm);
        out.sightings.push(Sighting { relevance, distance_m: (dx * dx + dz * dz).sqrt() });
        let cell = |px: u16| (px as usize * g / res).min(g - 1);
        for row in cell(d.bbox[1])..=cell(d.bbox[3]) {
            for col in cell(d.bbox[0])..=cell(d.bbox[2]) {
                let v = &mut out.cells[row * g + col];
                *v = v.max(relevance);
            }
        }
    }
    Ok(out)
}

/// F_v: per cell, the coverage-weighted mean embedding of the categories seen in it
/// (walls and floor included: they say where free space is), then mean depth / 5 m,
/// min depth / 5 m, the fraction of the cell covered, the cell's *goal relevance*
/// `Σ_c share_c · max(cos(e_c, q), 0)⁴` for the target embedding `q`, and its `reach`
/// ([`target_reach`]; missing cells read 0) — `CELLS × (dim + 5)`, row-major. The
/// frozen analogue of CLIP's 7×7 patch grid plus the goal-similarity map CLIP-based
/// navigators compute from it; the fourth power keeps a related category (cosine ≈ 0.5
/// → 0.06) well below the target itself (1.0).
pub fn semantic_map(cells: &[CellStats], reach: &[f32], embedder: &dyn Embedder, goal: &[f32]) -> scenegraph::Result<Vec<f32>> {
    semantic_map_with(cells, reach, &GoalTable::new(embedder, goal))
}

/// What F_v mixes for each category: its embedding, and its relevance to the target,
/// `max(cos(e_c, q), 0)⁴`.
pub trait CategoryTable: Sync {
    fn entry(&self, category: Category) -> scenegraph::Result<(Arc<[f32]>, f32)>;
    /// Width of the embeddings.
    fn dim(&self) -> usize;
}

/// The categories' entries for one target, from the text encoder.
pub struct GoalTable<'a> {
    embedder: &'a dyn Embedder,
    goal: &'a [f32],
    goal_norm: f32,
}

impl<'a> GoalTable<'a> {
    pub fn new(embedder: &'a dyn Embedder, goal: &'a [f32]) -> Self {
        GoalTable { embedder, goal, goal_norm: norm(goal) }
    }
}

impl CategoryTable for GoalTable<'_> {
    fn entry(&self, category: Category) -> scenegraph::Result<(Arc<[f32]>, f32)> {
        let e = self.embedder.embed(category.name())?;
        let relevance = goal_relevance(&e, self.goal, self.goal_norm);
        Ok((e, relevance))
    }
    fn dim(&self) -> usize {
        self.embedder.dim()
    }
}

/// [`semantic_map`] with the categories' entries from `table`: the policy server builds
/// F_v with it from the cells a client sends and the vectors it sent with them, so the
/// server's F_v is the client's, bit for bit.
pub fn semantic_map_with(cells: &[CellStats], reach: &[f32], table: &dyn CategoryTable) -> scenegraph::Result<Vec<f32>> {
    let dim = table.dim();
    let mut out = Vec::with_capacity(CELLS * (dim + CELL_STATS));
    for i in 0..CELLS {
        let mut v = vec![0.0f32; dim];
        let (mut covered, mut relevance, mut depth_mean, mut depth_min) = (0.0f32, 0.0f32, 0.0, 0.0);
        if let Some(cell) = cells.get(i) {
            for &(cat, share) in &cell.coverage {
                let (e, r) = table.entry(cat)?;
                for (a, b) in v.iter_mut().zip(e.iter()) {
                    *a += share * b;
                }
                relevance += share * r;
                covered += share;
            }
            if covered > 0.0 {
                v.iter_mut().for_each(|a| *a /= covered);
            }
            depth_mean = cell.depth_mean / 5.0;
            depth_min = cell.depth_min / 5.0;
        }
        out.extend_from_slice(&v);
        out.extend_from_slice(&[depth_mean, depth_min, covered.min(1.0), relevance.min(1.0), reach.get(i).copied().unwrap_or(0.0)]);
    }
    Ok(out)
}

/// Side of the egocentric map crop, cells ([`EgoMap`]).
pub const EGO_SIDE: usize = 11;
/// Cells of the crop.
pub const EGO_CELLS: usize = EGO_SIDE * EGO_SIDE;
/// Crop rows behind the agent's cell (the rest, `EGO_SIDE − 1 − EGO_BEHIND`, are ahead).
pub const EGO_BEHIND: usize = 3;
/// Channels per crop cell as the network reads them: free floor seen, wall seen, a
/// MoveAhead into it failed, and the agent's visits (`min(n, 31) / 31`).
pub const EGO_CHANNELS: usize = 4;
/// Width of [`EgoMap::features`].
pub const EGO_MAP_DIM: usize = EGO_CELLS * EGO_CHANNELS;

const SEEN_FREE: u8 = 1;
const SEEN_WALL: u8 = 2;
const BLOCKED: u8 = 4;
const VISIT_SHIFT: u8 = 3;
const MAX_VISITS: u8 = 31;

/// The agent's own memory of the space around it, cropped in its egocentric frame:
/// `EGO_SIDE × EGO_SIDE` cells of `GRID_STEP` (0.25 m), rows from behind to ahead,
/// columns from left to right, each a byte (bit 0 free floor seen, bit 1 wall seen,
/// bit 2 blocked, bits 3–7 visits). The paper's observation has none: a 7×7 view and a
/// graph of objects say nothing of the free space already seen or of having stood in
/// the same cell for ten steps, which is where most failed episodes end (README
/// *Results*: entrapment).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EgoMap(pub [u8; EGO_CELLS]);

impl Default for EgoMap {
    fn default() -> Self {
        EgoMap([0; EGO_CELLS])
    }
}

/// One cell of an [`EgoMap`], decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EgoCell {
    pub free: bool,
    pub wall: bool,
    pub blocked: bool,
    pub visits: u8,
}

impl EgoMap {
    /// The cell `ahead` rows in front of the agent (negative: behind) and `right`
    /// columns to its right (negative: left); `None` outside the crop.
    pub fn at(&self, ahead: i32, right: i32) -> Option<EgoCell> {
        let (row, col) = (EGO_BEHIND as i32 + ahead, (EGO_SIDE / 2) as i32 + right);
        let side = 0..EGO_SIDE as i32;
        if !side.contains(&row) || !side.contains(&col) {
            return None;
        }
        let b = self.0[row as usize * EGO_SIDE + col as usize];
        Some(EgoCell { free: b & SEEN_FREE != 0, wall: b & SEEN_WALL != 0, blocked: b & BLOCKED != 0, visits: b >> VISIT_SHIFT })
    }

    /// `[free; wall; blocked; visits]` per cell, cell-major, each in `[0, 1]`.
    pub fn features(&self) -> [f32; EGO_MAP_DIM] {
        let mut f = [0.0; EGO_MAP_DIM];
        for (i, &b) in self.0.iter().enumerate() {
            let o = i * EGO_CHANNELS;
            f[o] = f32::from(b & SEEN_FREE);
            f[o + 1] = f32::from((b & SEEN_WALL) >> 1);
            f[o + 2] = f32::from((b & BLOCKED) >> 2);
            f[o + 3] = f32::from(b >> VISIT_SHIFT) / f32::from(MAX_VISITS);
        }
        f
    }
}

/// What the previous step did and the map around the agent: the inputs that come from
/// the episode so far rather than from this step's observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Memory {
    pub last: LastAction,
    pub map: EgoMap,
}

/// The agent's world-frame grid behind [`EgoMap`], built step by step from the depth
/// scan (free floor along each column's ray, its wall point), the poses it stood at and
/// the moves that failed. Cells are `GRID_STEP` squares centred on the agent's grid.
#[derive(Debug, Clone, Default)]
pub struct SpatialMemory {
    cells: rustc_hash::FxHashMap<(i32, i32), u8>,
}

/// The four cells beside one ([`SpatialMemory::frontier`] walks through them).
const NEIGHBOURS: [(i32, i32); 4] = [(1, 0), (-1, 0), (0, 1), (0, -1)];

fn grid_key(x: f32, z: f32) -> (i32, i32) {
    ((x / domain::GRID_STEP).round() as i32, (z / domain::GRID_STEP).round() as i32)
}

impl SpatialMemory {
    pub fn new() -> Self {
        Self::default()
    }

    /// Integrates one step: a visit to `pose`'s cell, the scan's free floor and walls,
    /// and, if a MoveAhead from `pose` just failed, its target cell as blocked.
    pub fn observe(&mut self, pose: &Pose, scan: &domain::FloorScan, move_failed: bool) {
        let here = grid_key(pose.x, pose.z);
        let c = self.cells.entry(here).or_insert(0);
        let visits = (*c >> VISIT_SHIFT).saturating_add(1).min(MAX_VISITS);
        *c = (*c & !(MAX_VISITS << VISIT_SHIFT)) | SEEN_FREE | (visits << VISIT_SHIFT);
        let cells = &mut self.cells;
        scan.for_each_free(pose.x, pose.z, domain::GRID_STEP * 0.5, |x, z| *cells.entry(grid_key(x, z)).or_insert(0) |= SEEN_FREE);
        for w in &scan.walls {
            *self.cells.entry(grid_key(w[0], w[1])).or_insert(0) |= SEEN_WALL;
        }
        if move_failed {
            let (s, c) = (pose.yaw as f32).to_radians().sin_cos();
            // A diagonal heading's MoveAhead goes to the diagonal neighbour.
            let key = (here.0 + s.round() as i32, here.1 + c.round() as i32);
            *self.cells.entry(key).or_insert(0) |= BLOCKED;
        }
    }

    /// The nearest frontier of the map: a cell whose floor was seen free (no wall, no
    /// failed move), next to an unknown cell that is not a lone gap between two scan
    /// rays, at least `min_m` from `pose`, reached by a breadth-first walk over free
    /// cells from the agent's own. Cells for which `skip` holds are passed over. `None`
    /// when the known free space has no such edge left. World coordinates `(x, z)`.
    ///
    /// With `through_walls` the walk also crosses free floor where a wall was seen.
    /// Looking through a door, the upper part of each column sees the wall above it, so
    /// the door's own cells are marked wall as well as free, and a walk that stops at
    /// walls never leaves the room (the rooms beyond were seen only through doors).
    pub fn frontier(&self, pose: &Pose, min_m: f32, through_walls: bool, skip: impl Fn(f32, f32) -> bool) -> Option<(f32, f32)> {
        let start = grid_key(pose.x, pose.z);
        let mut seen = rustc_hash::FxHashSet::default();
        let mut queue = std::collections::VecDeque::from([start]);
        seen.insert(start);
        while let Some(k) = queue.pop_front() {
            let (x, z) = (k.0 as f32 * domain::GRID_STEP, k.1 as f32 * domain::GRID_STEP);
            let far = ((x - pose.x).powi(2) + (z - pose.z).powi(2)).sqrt() >= min_m;
            // The walk may cross cells marked wall; a frontier itself is free floor.
            if far && self.free(k) && self.edge(k) && !skip(x, z) {
                return Some((x, z));
            }
            for d in NEIGHBOURS {
                let n = (k.0 + d.0, k.1 + d.1);
                if self.passable(n, through_walls) && seen.insert(n) {
                    queue.push_back(n);
                }
            }
        }
        None
    }

    /// The grid cell `(i, j)` (world position `(i, j) · GRID_STEP`) as the map holds it;
    /// `None` while nothing was seen there.
    pub fn cell(&self, i: i32, j: i32) -> Option<EgoCell> {
        let b = self.get((i, j));
        (b & (SEEN_FREE | SEEN_WALL | BLOCKED) != 0).then_some(EgoCell { free: b & SEEN_FREE != 0, wall: b & SEEN_WALL != 0, blocked: b & BLOCKED != 0, visits: b >> VISIT_SHIFT })
    }

    /// Whether the cell at `(x, z)` is still a frontier ([`Self::frontier`]).
    pub fn is_frontier(&self, x: f32, z: f32) -> bool {
        let k = grid_key(x, z);
        self.free(k) && self.edge(k)
    }

    fn get(&self, k: (i32, i32)) -> u8 {
        self.cells.get(&k).copied().unwrap_or(0)
    }

    /// Floor seen free, with no wall seen and no failed move into it.
    fn free(&self, k: (i32, i32)) -> bool {
        let b = self.get(k);
        b & SEEN_FREE != 0 && b & (SEEN_WALL | BLOCKED) == 0
    }

    /// What the frontier's walk crosses: floor seen free with no failed move into it,
    /// and, unless `through_walls`, no wall seen there.
    fn passable(&self, k: (i32, i32), through_walls: bool) -> bool {
        let b = self.get(k);
        b & SEEN_FREE != 0 && b & BLOCKED == 0 && (through_walls || b & SEEN_WALL == 0)
    }

    fn unknown(&self, k: (i32, i32)) -> bool {
        self.get(k) & (SEEN_FREE | SEEN_WALL | BLOCKED) == 0
    }

    /// Next to open unknown space: an unknown cell with at least three unknown cells
    /// around it (fewer is a gap between two scan rays, not the map's edge).
    fn edge(&self, k: (i32, i32)) -> bool {
        let open = |u: (i32, i32)| self.unknown(u) && (-1..=1).flat_map(|di| (-1..=1).map(move |dj| (u.0 + di, u.1 + dj))).filter(|&n| n != u && self.unknown(n)).count() >= 3;
        NEIGHBOURS.iter().any(|d| open((k.0 + d.0, k.1 + d.1)))
    }

    /// The crop around `pose`, rotated into its heading (nearest cell).
    pub fn crop(&self, pose: &Pose) -> EgoMap {
        let (sy, cy) = (pose.yaw as f32).to_radians().sin_cos();
        let mut out = EgoMap::default();
        let half = (EGO_SIDE / 2) as f32;
        for row in 0..EGO_SIDE {
            let forward = (row as f32 - EGO_BEHIND as f32) * domain::GRID_STEP;
            for col in 0..EGO_SIDE {
                let right = (col as f32 - half) * domain::GRID_STEP;
                // The inverse of `egocentric`: right is (cos, −sin), forward (sin, cos).
                let (x, z) = (pose.x + right * cy + forward * sy, pose.z - right * sy + forward * cy);
                out.0[row * EGO_SIDE + col] = self.cells.get(&grid_key(x, z)).copied().unwrap_or(0);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use domain::FloorScan;

    fn pose(x: f32, z: f32, yaw: u16) -> Pose {
        Pose { x, z, yaw, pitch: 0 }
    }

    fn at(map: &EgoMap, ahead: i32, right: i32) -> EgoCell {
        map.at(ahead, right).expect("inside the crop")
    }

    /// A corridor 3 m long along +x, walled at z = ±0.75, seen from its start.
    fn corridor() -> SpatialMemory {
        let mut m = SpatialMemory::new();
        let floor = (-2..=2).map(|j| [3.0, j as f32 * 0.25]).collect();
        let walls = (0..=12).flat_map(|i| [[i as f32 * 0.25, 0.75], [i as f32 * 0.25, -0.75]]).collect();
        m.observe(&pose(0.0, 0.0, 90), &FloorScan { floor, walls }, false);
        m
    }

    #[test]
    fn the_frontier_is_the_nearest_open_edge_of_the_seen_floor_beyond_the_minimum() {
        let m = corridor();
        let here = pose(0.0, 0.0, 90);
        let (x, z) = m.frontier(&here, 2.0, false, |_, _| false).expect("the corridor's open end");
        assert_eq!(x, 3.0, "the far end of the seen floor");
        assert!(z.abs() <= 0.5, "inside the corridor: {z}");
        assert!(m.is_frontier(x, z));
        // Nearer edges (beside the agent) are inside the minimum; a skipped end leaves none.
        assert_eq!(m.frontier(&here, 2.0, false, |x, _| x > 2.5), None);
        assert!(m.frontier(&here, 0.0, false, |_, _| false).is_some_and(|(x, _)| x < 1.0), "without a minimum the nearest edge is beside the agent");
        // Walls seen across the open end close it.
        let mut closed = m.clone();
        let wall = (-3..=3).map(|j| [3.25, j as f32 * 0.25]).collect();
        closed.observe(&pose(2.0, 0.0, 90), &FloorScan { floor: vec![], walls: wall }, false);
        assert!(!closed.is_frontier(x, z), "a wall beyond it");
    }

    #[test]
    fn a_gap_between_scan_rays_is_not_a_frontier() {
        let mut m = SpatialMemory::new();
        let p = pose(0.0, 0.0, 90);
        // Free floor all around (0, 0), 2 m each way, except the single cell (1.0, 0.0).
        for i in -8..=8 {
            for j in -8..=8 {
                if (i, j) != (4, 0) {
                    m.cells.insert((i, j), SEEN_FREE);
                }
            }
        }
        assert!(!m.is_frontier(0.75, 0.0), "beside the one unknown cell");
        assert!(m.is_frontier(2.0, 0.0), "the square's edge");
        assert_eq!(m.frontier(&p, 0.5, false, |_, _| false).map(|(x, z)| x.abs().max(z.abs())), Some(2.0), "the gap is passed over for the edge");
    }

    /// A room whose one door was seen through: the floor beyond is free, and the door's
    /// cells were marked wall as well (the wall above the door, seen by the same columns).
    #[test]
    fn the_walk_through_walls_leaves_a_room_by_a_door_marked_wall() {
        let mut m = SpatialMemory::new();
        let here = pose(0.0, 0.0, 90);
        // The room: free floor for |x|, |z| ≤ 1 m, walled at x = ±1.25 and z = ±1.25.
        for i in -4..=4 {
            for j in -4..=4 {
                m.cells.insert((i, j), SEEN_FREE);
            }
        }
        for k in -5..=5 {
            for wall in [(5, k), (-5, k), (k, 5), (k, -5)] {
                m.cells.insert(wall, SEEN_WALL);
            }
        }
        // The door in the wall at x = 1.25 (z from −0.25 to 0.25), free and marked wall,
        // and 0.75 m of free floor seen through it.
        for j in -1..=1 {
            m.cells.insert((5, j), SEEN_FREE | SEEN_WALL);
            for i in 6..=8 {
                m.cells.insert((i, j), SEEN_FREE);
            }
        }
        assert_eq!(m.frontier(&here, 1.0, false, |_, _| false), None, "the walk that stops at walls never leaves the room");
        let (x, z) = m.frontier(&here, 1.0, true, |_, _| false).expect("the floor beyond the door");
        assert!(x > 1.25 && z.abs() <= 0.25, "beyond the door: ({x}, {z})");
        assert!(m.is_frontier(x, z));
        // A wall cell that no ray passed (not seen free) still stops the walk.
        for j in -1..=1 {
            m.cells.insert((5, j), SEEN_WALL);
        }
        assert_eq!(m.frontier(&here, 1.0, true, |_, _| false), None);
    }

    #[test]
    fn the_crop_turns_with_the_agent_and_keeps_walls_free_floor_visits_and_failed_moves() {
        let mut m = SpatialMemory::new();
        // Facing +x (yaw 90) at (1, 1): floor seen 1 m ahead, a wall 1.5 m ahead.
        let p = pose(1.0, 1.0, 90);
        m.observe(&p, &FloorScan { floor: vec![[2.0, 1.0]], walls: vec![[2.5, 1.0]] }, false);
        let c = m.crop(&p);
        assert_eq!(at(&c, 0, 0).visits, 1, "one visit here");
        assert_eq!(at(&c, 4, 0).free, true, "free floor 1 m ahead");
        assert_eq!(at(&c, 6, 0).wall, true, "the wall 1.5 m ahead");
        assert_eq!(at(&c, 0, 4), EgoCell { free: false, wall: false, blocked: false, visits: 0 }, "nothing seen to the right");
        assert_eq!(c.at(0, 6), None, "outside the crop");
        // Turned to face +z (yaw 0), where +x is to the agent's right: the same floor and
        // wall, now to the right.
        let turned = pose(1.0, 1.0, 0);
        m.observe(&turned, &FloorScan::default(), true);
        let c = m.crop(&turned);
        assert_eq!(at(&c, 0, 4).free, true, "free floor 1 m to the right");
        assert_eq!(at(&c, 0, 5).wall, false);
        assert!(!at(&c, 4, 0).free, "nothing seen ahead any more");
        assert_eq!(at(&c, 0, 0).visits, 2, "two visits here");
        assert_eq!(at(&c, 1, 0).blocked, true, "the failed MoveAhead's cell");
        assert_eq!(at(&c, -1, 0).blocked, false);
        // A diagonal heading's failed move blocks the diagonal neighbour.
        let diag = pose(1.0, 1.0, 45);
        m.observe(&diag, &FloorScan::default(), true);
        assert_eq!(m.cells[&(5, 5)] & BLOCKED, BLOCKED);
        // Visits saturate at 31 without touching the flags.
        for _ in 0..40 {
            m.observe(&p, &FloorScan::default(), false);
        }
        let here = m.cells[&(4, 4)];
        assert_eq!((here >> VISIT_SHIFT, here & SEEN_FREE), (31, SEEN_FREE));
    }
}
