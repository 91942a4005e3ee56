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

use rustc_hash::{FxHashMap as HashMap, FxHashSet as HashSet};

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

/// The result of a segmentation: a room label per labelled cell.
#[derive(Debug, Clone, Default)]
pub struct Segmentation {
    labels: HashMap<(i32, i32), u32>,
    /// Number of rooms.
    pub rooms: u32,
    cell: f32,
    walls: HashSet<(i32, i32)>,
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
    pub fn segment(&self, cfg: &RoomConfig) -> Segmentation {
        let r = (cfg.door_clearance / self.cell).ceil() as i32;
        let r2 = (cfg.door_clearance / self.cell).powi(2);
        let walls: Vec<(i32, i32)> = self.cells.iter().filter(|(_, v)| **v == WALL).map(|(k, _)| *k).collect();
        // Cells within the clearance of a wall (a disc stamped around every wall cell).
        let mut near_wall: HashSet<(i32, i32)> = HashSet::with_capacity_and_hasher(walls.len() * 8, Default::default());
        for &(i, j) in &walls {
            for di in -r..=r {
                for dj in -r..=r {
                    if (di * di + dj * dj) as f32 <= r2 {
                        near_wall.insert((i + di, j + dj));
                    }
                }
            }
        }
        // Core candidates: observed free cells, plus unobserved cells next to observed ones
        // (under furniture), all clear of walls.
        let mut core: HashSet<(i32, i32)> = HashSet::default();
        for (&(i, j), &v) in &self.cells {
            if v != FREE {
                continue;
            }
            for di in -2..=2 {
                for dj in -2..=2 {
                    let k = (i + di, j + dj);
                    if !near_wall.contains(&k) && self.cells.get(&k) != Some(&WALL) {
                        core.insert(k);
                    }
                }
            }
        }
        // Connected cores, largest first for stable numbering.
        let mut comps: Vec<Vec<(i32, i32)>> = Vec::new();
        let mut seen: HashSet<(i32, i32)> = HashSet::default();
        let mut keys: Vec<(i32, i32)> = core.iter().copied().collect();
        keys.sort_unstable();
        for start in keys {
            if seen.contains(&start) {
                continue;
            }
            let mut comp = vec![start];
            seen.insert(start);
            let mut k = 0;
            while k < comp.len() {
                let (i, j) = comp[k];
                k += 1;
                for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                    let n = (i + di, j + dj);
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
        let mut labels = HashMap::default();
        for (l, comp) in comps.iter().enumerate() {
            for &c in comp {
                labels.insert(c, l as u32);
            }
        }
        let walls = walls.into_iter().collect();
        Segmentation { labels, rooms: comps.len() as u32, cell: self.cell, walls }
    }
}

impl Segmentation {
    /// The room reached first walking over non-wall cells from `(x, z)` (within `max_m`).
    pub fn room_of(&self, x: f32, z: f32, max_m: f32) -> Option<u32> {
        let start = ((x / self.cell).floor() as i32, (z / self.cell).floor() as i32);
        let limit = (max_m / self.cell).ceil() as i32;
        let mut queue = VecDeque::from([(start, 0)]);
        let mut seen: HashSet<(i32, i32)> = HashSet::from_iter([start]);
        while let Some(((i, j), d)) = queue.pop_front() {
            if let Some(&l) = self.labels.get(&(i, j)) {
                return Some(l);
            }
            if d >= limit {
                continue;
            }
            for (di, dj) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
                let n = (i + di, j + dj);
                // The start cell may itself hold wall (a switch on its face); never walk into walls after it.
                if self.walls.contains(&n) || !seen.insert(n) {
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
        for &l in self.labels.values() {
            v[l as usize] += 1;
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
