//! A scene built into a rapier world: colliders for every part, the agent's navigable
//! grid and legal moves (tested with rapier shape queries), the camera, ray casting and
//! the visibility test that defines success (DESIGN.md §3).

use domain::{Pose, GRID_STEP, PITCHES, YAWS};
use rapier3d::prelude::*;

use crate::scene::{SceneSpec, Shape as PartShape};

/// Agent body radius, metres.
pub const AGENT_RADIUS: f32 = 0.2;
/// Camera height above the floor, metres.
pub const CAMERA_HEIGHT: f32 = 1.5;
/// Horizontal distance within which an object can count as visible, metres.
pub const VISIBILITY_DISTANCE: f32 = 1.5;
/// Half the field of view (90°), as a tangent.
pub const TAN_HALF_FOV: f32 = 1.0;
/// Farthest distance a camera ray travels, metres.
pub const MAX_RAY: f32 = 40.0;

/// Grid offsets of MoveAhead per heading index (yaw 0 faces +z, yaw 90 faces +x).
pub const HEADING_DELTA: [(i32, i32); 8] = [(0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1)];

/// A discrete agent state: free-cell index, heading index (0..8), pitch index (0..4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct State {
    pub cell: u32,
    pub yaw: u8,
    pub pitch: u8,
}

impl State {
    /// Dense index: `(cell * 8 + yaw) * 4 + pitch`.
    pub fn index(self) -> usize {
        (self.cell as usize * 8 + self.yaw as usize) * 4 + self.pitch as usize
    }
    pub fn from_index(i: usize) -> State {
        State { cell: (i / 32) as u32, yaw: ((i / 4) % 8) as u8, pitch: (i % 4) as u8 }
    }
}

/// Where the agent can stand and how it can move.
#[derive(Debug, Clone)]
pub struct NavGrid {
    pub i0: i32,
    pub j0: i32,
    pub ni: i32,
    pub nj: i32,
    /// Free-cell index per grid square, `-1` where the agent's body would collide.
    lookup: Vec<i32>,
    /// Grid coordinates of each free cell.
    pub cells: Vec<(i32, i32)>,
    /// Per free cell, bit `h` set when MoveAhead at heading `h` is legal.
    pub moves: Vec<u8>,
}

impl NavGrid {
    /// The free-cell index at grid coordinates `(i, j)`.
    pub fn cell_at(&self, i: i32, j: i32) -> Option<u32> {
        let (a, b) = (i - self.i0, j - self.j0);
        if a < 0 || b < 0 || a >= self.ni || b >= self.nj {
            return None;
        }
        let c = self.lookup[(a * self.nj + b) as usize];
        (c >= 0).then_some(c as u32)
    }

    /// The cell MoveAhead reaches from `cell` at heading `yaw`, if the move is legal.
    pub fn step(&self, cell: u32, yaw: u8) -> Option<u32> {
        if self.moves[cell as usize] & (1 << yaw) == 0 {
            return None;
        }
        let (i, j) = self.cells[cell as usize];
        let (di, dj) = HEADING_DELTA[yaw as usize];
        self.cell_at(i + di, j + dj)
    }

    pub fn state_count(&self) -> usize {
        self.cells.len() * 32
    }

    /// World position of a cell.
    pub fn position(&self, cell: u32) -> (f32, f32) {
        let (i, j) = self.cells[cell as usize];
        (i as f32 * GRID_STEP, j as f32 * GRID_STEP)
    }

    /// The pose of a state.
    pub fn pose(&self, s: State) -> Pose {
        let (x, z) = self.position(s.cell);
        Pose { x, z, yaw: YAWS[s.yaw as usize], pitch: PITCHES[s.pitch as usize] }
    }
}

/// Camera basis for a pose: position, forward, right and up unit vectors.
#[derive(Debug, Clone, Copy)]
pub struct Camera {
    pub eye: Vector,
    pub forward: Vector,
    pub right: Vector,
    pub up: Vector,
}

impl Camera {
    pub fn new(x: f32, z: f32, yaw_deg: f32, pitch_deg: f32) -> Camera {
        let (sy, cy) = yaw_deg.to_radians().sin_cos();
        let (sp, cp) = pitch_deg.to_radians().sin_cos();
        let forward = Vector::new(sy * cp, -sp, cy * cp);
        let right = Vector::new(cy, 0.0, -sy);
        let up = right.cross(forward) * -1.0;
        Camera { eye: Vector::new(x, CAMERA_HEIGHT, z), forward, right, up }
    }

    pub fn for_pose(p: &Pose) -> Camera {
        Camera::new(p.x, p.z, p.yaw as f32, p.pitch as f32)
    }

    /// Camera-frame coordinates `(right, up, forward)` of a world point.
    pub fn to_camera(&self, p: Vector) -> (f32, f32, f32) {
        let d = p - self.eye;
        (d.dot(self.right), d.dot(self.up), d.dot(self.forward))
    }

    /// Whether a world point lies inside the 90° frustum.
    pub fn in_frustum(&self, p: Vector) -> bool {
        let (x, y, z) = self.to_camera(p);
        z > 1e-4 && x.abs() <= TAN_HALF_FOV * z && y.abs() <= TAN_HALF_FOV * z
    }
}

/// A scene's physics world plus its navigation grid.
pub struct World {
    pub spec: SceneSpec,
    physics: PhysicsWorld,
    pub grid: NavGrid,
    /// Per object (index = id − 1): the visibility sample points (centroid + 8 corners).
    samples: Vec<[Vector; 9]>,
}

impl World {
    /// Builds colliders for every part and computes the navigable grid.
    pub fn build(spec: SceneSpec) -> World {
        let mut physics = PhysicsWorld::new();
        for o in &spec.objects {
            for p in &o.parts {
                let [hx, hy, hz] = p.half();
                let c = p.center();
                let builder = match p.shape {
                    PartShape::Cuboid => ColliderBuilder::cuboid(hx.max(1e-3), hy.max(1e-3), hz.max(1e-3)),
                    PartShape::Cylinder => ColliderBuilder::cylinder(hy.max(1e-3), hx.min(hz).max(1e-3)),
                };
                physics.insert_collider(builder.translation(Vector::new(c[0], c[1], c[2])).user_data(o.id as u128), None);
            }
        }
        // Without this the BVH is empty and every query silently misses (FACTS.md).
        physics.detect_collisions(&(), &());
        let samples = spec
            .objects
            .iter()
            .map(|o| {
                let (lo, hi) = o.bounds();
                let c = o.centroid();
                let mut s = [Vector::new(c[0], c[1], c[2]); 9];
                for (k, slot) in s.iter_mut().skip(1).enumerate() {
                    let corner = [if k & 1 == 0 { lo[0] } else { hi[0] }, if k & 2 == 0 { lo[1] } else { hi[1] }, if k & 4 == 0 { lo[2] } else { hi[2] }];
                    // Pulled 10% toward the centre so a corner is not coplanar with its support.
                    *slot = Vector::new(c[0] + 0.9 * (corner[0] - c[0]), c[1] + 0.9 * (corner[1] - c[1]), c[2] + 0.9 * (corner[2] - c[2]));
                }
                s
            })
            .collect();
        let mut world = World { spec, physics, grid: NavGrid { i0: 0, j0: 0, ni: 0, nj: 0, lookup: vec![], cells: vec![], moves: vec![] }, samples };
        world.grid = world.build_grid();
        world
    }

    /// Whether the agent's body at `(x, z)` intersects any collider.
    fn body_collides(&self, x: f32, z: f32) -> bool {
        // A cylinder from 4 cm above the floor to just above the camera.
        let body = Cylinder::new(0.74, AGENT_RADIUS);
        let pos = rapier3d::math::Pose::from_translation(Vector::new(x, 0.78, z));
        self.physics.query_pipeline().intersect_shape(pos, &body).next().is_some()
    }

    fn build_grid(&self) -> NavGrid {
        let b = self.spec.bounds;
        let i0 = ((b.x0 + AGENT_RADIUS) / GRID_STEP).ceil() as i32;
        let i1 = ((b.x1 - AGENT_RADIUS) / GRID_STEP).floor() as i32;
        let j0 = ((b.z0 + AGENT_RADIUS) / GRID_STEP).ceil() as i32;
        let j1 = ((b.z1 - AGENT_RADIUS) / GRID_STEP).floor() as i32;
        let (ni, nj) = (i1 - i0 + 1, j1 - j0 + 1);
        let mut lookup = vec![-1; (ni * nj) as usize];
        let mut cells = Vec::new();
        for a in 0..ni {
            for c in 0..nj {
                let (i, j) = (i0 + a, j0 + c);
                if !self.body_collides(i as f32 * GRID_STEP, j as f32 * GRID_STEP) {
                    lookup[(a * nj + c) as usize] = cells.len() as i32;
                    cells.push((i, j));
                }
            }
        }
        let mut grid = NavGrid { i0, j0, ni, nj, lookup, cells, moves: vec![] };
        let moves = (0..grid.cells.len())
            .map(|k| {
                let (i, j) = grid.cells[k];
                let mut bits = 0u8;
                for (h, (di, dj)) in HEADING_DELTA.iter().enumerate() {
                    if grid.cell_at(i + di, j + dj).is_none() {
                        continue;
                    }
                    // The body sweeps through the midpoint; both ends are already free.
                    let mx = (i as f32 + *di as f32 / 2.0) * GRID_STEP;
                    let mz = (j as f32 + *dj as f32 / 2.0) * GRID_STEP;
                    if !self.body_collides(mx, mz) {
                        bits |= 1 << h;
                    }
                }
                bits
            })
            .collect();
        grid.moves = moves;
        grid
    }

    /// First hit along a ray: object id, distance and surface normal.
    pub fn cast(&self, qp: &QueryPipeline<'_>, origin: Vector, dir: Vector, max: f32) -> Option<(u32, f32, Vector)> {
        let ray = Ray::new(origin, dir);
        qp.cast_ray_and_get_normal(&ray, max, true)
            .map(|(h, hit)| (self.physics.colliders[h].user_data as u32, hit.time_of_impact, hit.normal))
    }

    /// First hit along a ray, without the normal.
    pub fn cast_id(&self, qp: &QueryPipeline<'_>, origin: Vector, dir: Vector, max: f32) -> Option<(u32, f32)> {
        let ray = Ray::new(origin, dir);
        qp.cast_ray(&ray, max, true).map(|(h, toi)| (self.physics.colliders[h].user_data as u32, toi))
    }

    /// A query pipeline over the scene. Not `Sync`: make one per thread (FACTS.md).
    pub fn query(&self) -> QueryPipeline<'_> {
        self.physics.query_pipeline()
    }

    /// Whether object `id` passes the success test from `cam`: horizontally within 1.5 m
    /// of the agent's vertical axis, and some sample point inside the frustum reached by
    /// an unobstructed ray.
    pub fn is_visible(&self, qp: &QueryPipeline<'_>, cam: &Camera, id: u32) -> bool {
        let Some(o) = self.spec.object(id) else { return false };
        if o.category.is_structure() {
            return false;
        }
        let c = o.centroid();
        let (dx, dz) = (c[0] - cam.eye.x, c[2] - cam.eye.z);
        if dx * dx + dz * dz > VISIBILITY_DISTANCE * VISIBILITY_DISTANCE {
            return false;
        }
        self.samples[id as usize - 1].iter().any(|&p| {
            if !cam.in_frustum(p) {
                return false;
            }
            let d = p - cam.eye;
            let dist = d.length();
            match self.cast_id(qp, cam.eye, d / dist, dist - 1e-3) {
                None => true,
                Some((hit, _)) => hit == id,
            }
        })
    }

    /// Ids of the objects within visibility distance of `(x, z)`, a cheap pre-filter.
    pub fn nearby_objects(&self, x: f32, z: f32) -> impl Iterator<Item = u32> + '_ {
        self.spec.objects.iter().filter(move |o| {
            if o.category.is_structure() {
                return false;
            }
            let c = o.centroid();
            let (dx, dz) = (c[0] - x, c[2] - z);
            dx * dx + dz * dz <= VISIBILITY_DISTANCE * VISIBILITY_DISTANCE
        }).map(|o| o.id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assert_send_sync<T: Send + Sync>() {}

    #[test]
    fn world_can_be_shared_across_threads() {
        assert_send_sync::<World>();
    }

    #[test]
    fn camera_basis_follows_thor_conventions() {
        let c = Camera::new(0.0, 0.0, 90.0, 0.0);
        assert!((c.forward.x - 1.0).abs() < 1e-6 && c.forward.z.abs() < 1e-6);
        assert!((c.up.y - 1.0).abs() < 1e-6, "up {:?}", c.up);
        // Yaw 90 faces +x, so the right hand points to −z.
        assert!((c.right.z + 1.0).abs() < 1e-6);
        let down = Camera::new(0.0, 0.0, 0.0, 30.0);
        assert!(down.forward.y < 0.0, "positive pitch looks down");
    }
}
