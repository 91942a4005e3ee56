//! The room level from geometry the observations give (as Hydra and HOV-SG do): an
//! occupancy grid of free floor and walls built from each frame's depth scan, and a
//! segmentation of free space into rooms at doorways.
//!
//! A room's *core* is every observed, non-wall cell farther than `door_clearance` from
//! any wall. A doorway is narrower than twice that clearance, so cores of neighbouring
//! rooms never touch; furniture is not wall, so a room's core stays one piece. Objects
//! are assigned to the core reached first by a walk over non-wall cells from a point just
//! in front of the object (on the side it was seen from), so a wall-mounted switch joins
//! the room it faces.

use std::collections::VecDeque;

use rustc_hash::FxHashMap as HashMap;

use domain::FloorScan;

const FREE: u8 = 1;
const WALL: u8 = 2;

/// Room segmentation settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoomConfig {
    /// Grid cell size, metres. Default 0.1.
    pub cell: f32,
    /// A core cell is farther than this from every wall cell, metres. Default 0.6
    /// (doorways are 1.0 m wide, so their middle is 0.5 m from a jamb).
    pub door_clearance: f32,
    /// Cores smaller than this many cells are noise. Default 40 (0.4 m²).
    pub min_core_cells: usize,
}

impl Default for RoomConfig {
    fn default() -> Self {
        RoomConfig { cell: 0.1, door_clearance: 0.6, min_core_cells: 40 }
    }
}

/// The occupancy grid.
#[derive(Debug, Clone, Default)]
pub struct RoomMap {
    cells: HashMap<(i32, i32), u8>,
    cell: f32,
}

/// The result of a segmentation: a room label per labelled cell, over a dense window
/// of the map (cells outside it are unlabelled and not wall).
#[derive(Debug, Clone, Default)]
pub struct Segmentation {
    window: Window,
    /// Per window cell: its room, or [`NO_ROOM`].
    labels: Vec<u32>,
    /// Per window cell: the map's value (0 unobserved, `FREE` or `WALL`).
    state: Vec<u8>,
    /// Number of rooms.
    pub rooms: u32,
    cell: f32,
}

const NO_ROOM: u32 = u32::MAX;

/// A rectangle of grid cells stored row by row (`i` major), so that walking its
/// indices in order visits the cells in `(i, j)` order.
#[derive(Debug, Clone, Copy, Default)]
struct Window {
    i0: i32,
    j0: i32,
    /// Extent along `i` and along `j`.
    ni: usize,
    nj: usize,
}

impl Window {
    fn len(&self) -> usize {
        self.ni * self.nj
    }
    fn index(&self, (i, j): (i32, i32)) -> Option<usize> {
        let (di, dj) = (i.checked_sub(self.i0)?, j.checked_sub(self.j0)?);
        (di >= 0 && dj >= 0 && (di as usize) < self.ni && (dj as usize) < self.nj).then(|| di as usize * self.nj + dj as usize)
    }
    fn at(&self, k: (i32, i32)) -> usize {
        self.index(k).expect("a cell inside the window")
    }
    fn cell(&self, idx: usize) -> (i32, i32) {
        (self.i0 + (idx / self.nj) as i32, self.j0 + (idx % self.nj) as i32)
    }
}

impl RoomMap {
    pub fn new(cell: f32) -> Self {
        RoomMap { cells: HashMap::default(), cell }
    }

    fn key(&self, x: f32, z: f32) -> (i32, i32) {
        ((x / self.cell).floor() as i32, (z / self.cell).floor() as i32)
    }

    /// Marks free space from the agent at `(x, z)` to each floor point, and wall cells.
    /// Returns whether any cell changed (a new one, or free space turned wall): the
    /// segmentation is a function of the cells alone, so only then can it change.
    pub fn integrate(&mut self, x: f32, z: f32, scan: &FloorScan) -> bool {
        let mut changed = false;
        scan.for_each_free(x, z, self.cell * 0.5, |px, pz| {
            let key = self.key(px, pz);
            if let std::collections::hash_map::Entry::Vacant(e) = self.cells.entry(key) {
                e.insert(FREE);
                changed = true;
            }
        });
        for w in &scan.walls {
            let key = self.key(w[0], w[1]);
            changed |= self.cells.insert(key, WALL) != Some(WALL);
        }
        changed
    }

    pub fn cell_count(&self) -> usize {
        self.cells.len()
    }

    /// Segments free space into rooms.
    ///
    /// Works on a dense window over the map's cells, padded so that every cell the
    /// definition can touch (a wall's clearance disc, a free cell's neighbourhood) lies
    /// inside it: a few array passes where hashing every cell of every disc cost 40 % of
    /// a control step's perception (`perf`, session 36).
    pub fn segment(&self, cfg: &RoomConfig) -> Segmentation {
        let r = (cfg.door_clearance / self.cell).ceil() as i32;
        let r2 = (cfg.door_clearance / self.cell).powi(2);
        let Some(((imin, jmin), (imax, jmax))) = self.cells.keys().fold(None, |b: Option<((i32, i32), (i32, i32))>, &(i, j)| {
            Some(b.map_or(((i, j), (i, j)), |((a, c), (e, f))| ((a.min(i), c.min(j)), (e.max(i), f.max(j)))))
        }) else {
            return Segmentation { cell: self.cell, ..Segmentation::default() };
        };
        // A wall's disc reaches r cells out, a free cell's core candidates 2, and a
        // component's walk looks one further.
        let pad = r.max(2) + 1;
        let win = Window { i0: imin - pad, j0: jmin - pad, ni: (imax - imin + 2 * pad + 1) as usize, nj: (jmax - jmin + 2 * pad + 1) as usize };
        let mut state = vec![0u8; win.len()];
        for (&k, &v) in &self.cells {
            state[win.at(k)] = v;
        }
        // Cells within the clearance of a wall: a disc stamped around every wall cell,
        // one run of cells per row of the disc.
        let disc: Vec<(i32, i32)> = (-r..=r).filter_map(|di| (0..=r).rev().find(|&dj| (di * di + dj * dj) as f32 <= r2).map(|half| (di, half))).collect();
        let mut near_wall = vec![false; win.len()];
        for (idx, _) in state.iter().enumerate().filter(|(_, v)| **v == WALL) {
            let (i, j) = win.cell(idx);
            for &(di, half) in &disc {
                let from = win.at((i + di, j - half));
                near_wall[from..=from + 2 * half as usize].fill(true);
            }
        }
        // Core candidates: observed free cells, plus unobserved cells next to observed ones
        // (under furniture), all clear of walls.
        let mut core = vec![false; win.len()];
        for (idx, _) in state.iter().enumerate().filter(|(_, v)| **v == FREE) {
            let (i, j) = win.cell(idx);
            for di in -2..=2 {
                for dj in -2..=2 {
                    let k = win.at((i + di, j + dj));
                    core[k] |= !near_wall[k] && state[k] != WALL;
                }
            }
        }
        // Connected cores, largest first for stable numbering (ties: the one whose
        // first cell comes first).
        let mut comps: Vec<Vec<usize>> = Vec::new();
        let mut seen = vec![false; win.len()];
        let steps = [win.nj, 1];
        for start in 0..win.len() {
            if !core[start] || seen[start] {
                continue;
            }
            let mut comp = vec![start];
            seen[start] = true;
            let mut k = 0;
            while k < comp.len() {
                let c = comp[k];
                k += 1;
                for n in steps.iter().flat_map(|&s| [c + s, c - s]) {
                    if core[n] && !seen[n] {
                        seen[n] = true;
                        comp.push(n);
                    }
                }
            }
            if comp.len() >= cfg.min_core_cells {
                comps.push(comp);
            }
        }
        comps.sort_by(|a, b| b.len().cmp(&a.len()).then(a[0].cmp(&b[0])));
        let mut labels = vec![NO_ROOM; win.len()];
        for (l, comp) in comps.iter().enumerate() {
            for &c in comp {
                labels[c] = l as u32;
            }
        }
        Segmentation { window: win, labels, state, rooms: comps.len() as u32, cell: self.cell }
    }
}

impl Segmentation {
    /// The room reached first walking over non-wall cells from `(x, z)` (within `max_m`).
    pub fn room_of(&self, x: f32, z: f32, max_m: f32) -> Option<u32> {
        let start = ((x / self.cell).floor() as i32, (z / self.cell).floor() as i32);
        let limit = (max_m / self.cell).ceil().max(0.0) as i32;
        let label = |k| self.window.index(k).map(|i| self.labels[i]).filter(|&l| l != NO_ROOM);
        let wall = |k| self.window.index(k).is_some_and(|i| self.state[i] == WALL);
        // Every cell the walk can reach is within `limit` steps of the start.
        let reach = Window { i0: start.0 - limit, j0: start.1 - limit, ni: 2 * limit as usize + 1, nj: 2 * limit as usize + 1 };
        let mut seen = vec![false; reach.len()];
        seen[reach.at(start)] = true;
        let mut queue = VecDeque::from([(start, 0)]);
        while let Some(((i, j), d)) = queue.pop_front() {
            if let Some(l) = label((i, j)) {
                return Some(l);
            }
            if d >= limit {
                continue;
            }
            for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                let n = (i + di, j + dj);
                // The start cell may itself hold wall (a switch on its face); never walk into walls after it.
                if wall(n) || std::mem::replace(&mut seen[reach.at(n)], true) {
                    continue;
                }
                queue.push_back((n, d + 1));
            }
        }
        None
    }

    /// Cell count of each room's core.
    pub fn core_sizes(&self) -> Vec<usize> {
        let mut v = vec![0; self.rooms as usize];
        for &l in self.labels.iter().filter(|&&l| l != NO_ROOM) {
            v[l as usize] += 1;
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rustc_hash::FxHashSet as HashSet;

    /// Two 3 m × 3 m rooms side by side, a wall at x = 3 with a 1 m doorway at z ∈ [1, 2].
    fn two_rooms() -> RoomMap {
        let mut m = RoomMap::new(0.1);
        let mut walls = Vec::new();
        for k in 0..=60 {
            let z = k as f32 * 0.05;
            if !(1.0..=2.0).contains(&z) {
                walls.push([3.0, z]);
            }
            walls.push([0.0, z]);
            walls.push([6.0, z]);
        }
        for k in 0..=120 {
            let x = k as f32 * 0.05;
            walls.push([x, 0.0]);
            walls.push([x, 3.0]);
        }
        for (ax, az) in [(1.5, 1.5), (4.5, 1.5)] {
            let floor: Vec<[f32; 2]> = (0..72).map(|a| {
                let t = a as f32 / 72.0 * std::f32::consts::TAU;
                [(ax + 1.4 * t.cos()).clamp(0.05, 5.95), (az + 1.4 * t.sin()).clamp(0.05, 2.95)]
            }).collect();
            m.integrate(ax, az, &FloorScan { floor, walls: vec![] });
        }
        m.integrate(1.5, 1.5, &FloorScan { floor: vec![[4.0, 1.5]], walls });
        m
    }

    #[test]
    fn a_doorway_separates_two_rooms() {
        let seg = two_rooms().segment(&RoomConfig::default());
        assert_eq!(seg.rooms, 2, "cores {:?}", seg.core_sizes());
        let (a, b) = (seg.room_of(1.5, 1.5, 1.0).unwrap(), seg.room_of(4.5, 1.5, 1.0).unwrap());
        assert_ne!(a, b);
        // A switch on the wall's west face joins the west room, walking from just in front of it.
        assert_eq!(seg.room_of(2.85, 0.6, 2.0), Some(a));
        assert_eq!(seg.room_of(3.15, 0.6, 2.0), Some(b));
    }

    #[test]
    fn without_the_wall_it_is_one_room() {
        let mut m = RoomMap::new(0.1);
        let floor: Vec<[f32; 2]> = (0..100).map(|a| {
            let t = a as f32 / 100.0 * std::f32::consts::TAU;
            [3.0 + 2.8 * t.cos(), 1.5 + 1.4 * t.sin()]
        }).collect();
        m.integrate(3.0, 1.5, &FloorScan { floor, walls: vec![] });
        assert_eq!(m.segment(&RoomConfig::default()).rooms, 1);
    }

    /// The segmentation as its definition reads, one hashed cell at a time (the
    /// implementation before session 36): labels by cell, and the walls.
    fn by_definition(m: &RoomMap, cfg: &RoomConfig) -> (HashMap<(i32, i32), u32>, HashSet<(i32, i32)>) {
        let r = (cfg.door_clearance / m.cell).ceil() as i32;
        let r2 = (cfg.door_clearance / m.cell).powi(2);
        let walls: HashSet<(i32, i32)> = m.cells.iter().filter(|(_, v)| **v == WALL).map(|(k, _)| *k).collect();
        let near_wall: HashSet<(i32, i32)> = walls.iter().flat_map(|&(i, j)| (-r..=r).flat_map(move |di| (-r..=r).map(move |dj| (di, dj))).filter(|&(di, dj)| (di * di + dj * dj) as f32 <= r2).map(move |(di, dj)| (i + di, j + dj))).collect();
        let mut core: HashSet<(i32, i32)> = HashSet::default();
        for (&(i, j), _) in m.cells.iter().filter(|(_, v)| **v == FREE) {
            for (di, dj) in (-2..=2).flat_map(|di| (-2..=2).map(move |dj| (di, dj))) {
                let k = (i + di, j + dj);
                if !near_wall.contains(&k) && !walls.contains(&k) {
                    core.insert(k);
                }
            }
        }
        let mut keys: Vec<(i32, i32)> = core.iter().copied().collect();
        keys.sort_unstable();
        let (mut comps, mut seen): (Vec<Vec<(i32, i32)>>, HashSet<(i32, i32)>) = (Vec::new(), HashSet::default());
        for start in keys {
            if !seen.insert(start) {
                continue;
            }
            let mut comp = vec![start];
            let mut k = 0;
            while k < comp.len() {
                let (i, j) = comp[k];
                k += 1;
                for n in [(i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)] {
                    if core.contains(&n) && seen.insert(n) {
                        comp.push(n);
                    }
                }
            }
            if comp.len() >= cfg.min_core_cells {
                comps.push(comp);
            }
        }
        comps.sort_by(|a, b| b.len().cmp(&a.len()).then(a[0].cmp(&b[0])));
        let labels = comps.iter().enumerate().flat_map(|(l, c)| c.iter().map(move |&k| (k, l as u32))).collect();
        (labels, walls)
    }

    /// The first labelled cell of a walk over non-wall cells, by definition.
    fn walk_by_definition(labels: &HashMap<(i32, i32), u32>, walls: &HashSet<(i32, i32)>, start: (i32, i32), limit: i32) -> Option<u32> {
        let mut queue = VecDeque::from([(start, 0)]);
        let mut seen: HashSet<(i32, i32)> = HashSet::from_iter([start]);
        while let Some(((i, j), d)) = queue.pop_front() {
            if let Some(&l) = labels.get(&(i, j)) {
                return Some(l);
            }
            if d < limit {
                for n in [(i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)] {
                    if !walls.contains(&n) && seen.insert(n) {
                        queue.push_back((n, d + 1));
                    }
                }
            }
        }
        None
    }

    #[test]
    fn the_dense_segmentation_labels_every_cell_as_the_definition_does() {
        use rand::{RngExt, SeedableRng};
        let cfg = RoomConfig::default();
        let mut rooms_seen = Vec::new();
        for seed in 0..40u64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            // A grid of rooms with doorways, partly observed, with stray wall cells (clutter
            // the depth scan mistakes for wall) and holes.
            let mut m = RoomMap::new(0.1);
            let (w, h) = (rng.random_range(20..90), rng.random_range(20..90));
            let split = rng.random_range(8..(w - 8).max(9));
            let door = rng.random_range(2..(h - 12).max(3));
            let door_w = rng.random_range(4..14);
            for i in -1..=w {
                for j in -1..=h {
                    let boundary = i == -1 || i == w || j == -1 || j == h;
                    let partition = i == split && !(door..door + door_w).contains(&j);
                    let v = if boundary || partition || rng.random_bool(0.004) {
                        WALL
                    } else if rng.random_bool(0.8) {
                        FREE
                    } else {
                        continue;
                    };
                    m.cells.insert((i - 30, j + 7), v);
                }
            }
            let seg = m.segment(&cfg);
            let (labels, walls) = by_definition(&m, &cfg);
            let dense: HashMap<(i32, i32), u32> = (0..seg.window.len()).filter(|&i| seg.labels[i] != NO_ROOM).map(|i| (seg.window.cell(i), seg.labels[i])).collect();
            assert_eq!(dense, labels, "seed {seed}: labels");
            assert_eq!(seg.rooms as usize, labels.values().copied().max().map_or(0, |l| l as usize + 1), "seed {seed}: rooms");
            rooms_seen.push(seg.rooms);
            for _ in 0..50 {
                let (x, z) = (rng.random_range(-4.0..7.0f32), rng.random_range(-0.5..10.5f32));
                let start = ((x / 0.1).floor() as i32, (z / 0.1).floor() as i32);
                assert_eq!(seg.room_of(x, z, 3.0), walk_by_definition(&labels, &walls, start, 30), "seed {seed}: room of ({x}, {z})");
            }
        }
        // The maps cover one room, two, and none (too small for a core).
        for n in [0, 1, 2] {
            assert!(rooms_seen.contains(&n), "no map segmented into {n} rooms: {rooms_seen:?}");
        }
    }

    #[test]
    fn an_empty_map_has_no_rooms() {
        let seg = RoomMap::new(0.1).segment(&RoomConfig::default());
        assert_eq!((seg.rooms, seg.room_of(1.0, 1.0, 3.0)), (0, None));
    }

    #[test]
    fn a_walk_with_a_negative_range_looks_at_its_start_cell_only() {
        let seg = two_rooms().segment(&RoomConfig::default());
        assert_eq!(seg.room_of(1.5, 1.5, -1.0), seg.room_of(1.5, 1.5, 0.0), "a negative range looks at the start cell only");
    }

    #[test]
    fn integrate_says_when_a_cell_changed() {
        let mut m = RoomMap::new(0.1);
        let scan = FloorScan { floor: vec![[2.0, 1.0], [1.0, 2.0]], walls: vec![[2.5, 1.0]] };
        assert!(m.integrate(1.0, 1.0, &scan), "new cells");
        let cells = m.cell_count();
        assert!(!m.integrate(1.0, 1.0, &scan), "the same scan again changes nothing");
        assert!(!m.integrate(1.0, 1.0, &FloorScan { floor: vec![[1.5, 1.0]], walls: vec![] }), "a shorter ray over known floor");
        assert!(m.integrate(1.0, 1.0, &FloorScan { floor: vec![], walls: vec![[1.5, 1.0]] }), "free space turned wall");
        assert!(!m.integrate(1.0, 1.0, &FloorScan { floor: vec![], walls: vec![[1.5, 1.0]] }), "a wall seen again");
        assert_eq!(m.cell_count(), cells, "no cell was added after the first scan");
    }
}
