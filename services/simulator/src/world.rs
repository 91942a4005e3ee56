//! A scene built into a rapier world: colliders for every part, the agent's navigable
//! grid and legal moves (tested with rapier shape queries), the camera, ray casting and
//! the visibility test that defines success (DESIGN.md §3).

use domain::{Category, Pose, GRID_STEP, PITCHES, YAWS};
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

/// Floors reach under half an interior wall on each side of their room.
const INNER_WALL_SLACK: f32 = 0.05;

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

/// One collider's part, for hit normals without asking rapier for them.
#[derive(Debug, Clone, Copy)]
struct PartInfo {
    object: u32,
    center: Vector,
    half: Vector,
    cylinder: bool,
}

impl PartInfo {
    /// Outward normal of the part's surface at a point on it.
    fn normal_at(&self, p: Vector) -> Vector {
        let l = p - self.center;
        if self.cylinder {
            let r = self.half.x.min(self.half.z).max(1e-6);
            let radial = (l.x * l.x + l.z * l.z).sqrt() / r;
            if (l.y / self.half.y.max(1e-6)).abs() >= radial {
                return Vector::new(0.0, l.y.signum(), 0.0);
            }
            return Vector::new(l.x, 0.0, l.z).normalize_or_zero();
        }
        let r = Vector::new(l.x / self.half.x.max(1e-6), l.y / self.half.y.max(1e-6), l.z / self.half.z.max(1e-6));
        let (ax, ay, az) = (r.x.abs(), r.y.abs(), r.z.abs());
        if ax >= ay && ax >= az {
            Vector::new(r.x.signum(), 0.0, 0.0)
        } else if ay >= az {
            Vector::new(0.0, r.y.signum(), 0.0)
        } else {
            Vector::new(0.0, 0.0, r.z.signum())
        }
    }
}

/// The building's enclosing box — floor, ceiling and outer walls — intersected in closed
/// form. Every camera ray ends on it, and its huge boxes would otherwise sit at the top of
/// rapier's BVH and be tested by every ray. It can never occlude one interior point from
/// another (the box is convex), so visibility and collision queries do not need it.
#[derive(Debug, Clone)]
struct Shell {
    bounds: crate::scene::Rect,
    height: f32,
    /// Floor object per room rectangle.
    floors: Vec<(crate::scene::Rect, u32)>,
    /// Outer wall ids at x0, x1, z0, z1.
    walls: [u32; 4],
    ceiling: u32,
}

impl Shell {
    /// Where a ray from inside the box leaves it: distance, object id and inward normal.
    fn exit(&self, o: Vector, d: Vector) -> (f32, u32, Vector) {
        let b = &self.bounds;
        let mut best = (f32::INFINITY, 0, Vector::ZERO);
        let mut consider = |t: f32, id: u32, n: Vector| {
            if t > 0.0 && t < best.0 {
                best = (t, id, n);
            }
        };
        if d.x > 0.0 {
            consider((b.x1 - o.x) / d.x, self.walls[1], Vector::new(-1.0, 0.0, 0.0));
        } else if d.x < 0.0 {
            consider((b.x0 - o.x) / d.x, self.walls[0], Vector::new(1.0, 0.0, 0.0));
        }
        if d.z > 0.0 {
            consider((b.z1 - o.z) / d.z, self.walls[3], Vector::new(0.0, 0.0, -1.0));
        } else if d.z < 0.0 {
            consider((b.z0 - o.z) / d.z, self.walls[2], Vector::new(0.0, 0.0, 1.0));
        }
        if d.y > 0.0 {
            consider((self.height - o.y) / d.y, self.ceiling, Vector::new(0.0, -1.0, 0.0));
        } else if d.y < 0.0 {
            let t = -o.y / d.y;
            let (x, z) = (o.x + d.x * t, o.z + d.z * t);
            let floor = self.floors.iter().find(|(r, _)| r.contains(x, z)).or(self.floors.first()).map_or(0, |f| f.1);
            consider(t, floor, Vector::new(0.0, 1.0, 0.0));
        }
        best
    }
}

/// Queries restricted to one room of a multi-room scene (see [`World::cast`]).
pub struct RoomView<'a> {
    qp: QueryPipeline<'a>,
    closure: crate::scene::Rect,
}

/// A scene's physics world plus its navigation grid.
pub struct World {
    pub spec: SceneSpec,
    physics: PhysicsWorld,
    /// Tight, bulk-built (binned SAH) tree over the static colliders; the broad phase's
    /// incrementally built one has prediction margins and worse quality.
    bvh: rapier3d::parry::partitioning::Bvh,
    /// Per room of a multi-room scene: a tree over that room's objects and every wall.
    room_bvh: Vec<rapier3d::parry::partitioning::Bvh>,
    parts: Vec<PartInfo>,
    shell: Shell,
    pub grid: NavGrid,
    /// Per object (index = id − 1): the visibility sample points (centroid + 8 corners).
    samples: Vec<[Vector; 9]>,
}

impl World {
    /// Builds colliders for every part and computes the navigable grid.
    pub fn build(spec: SceneSpec) -> World {
        let mut physics = PhysicsWorld::new();
        let mut parts = Vec::new();
        let b = spec.bounds;
        let mut shell = Shell { bounds: b, height: crate::WALL_HEIGHT, floors: vec![], walls: [0; 4], ceiling: 0 };
        for o in &spec.objects {
            let (lo, hi) = o.bounds();
            match o.category {
                Category::Floor => {
                    let r = spec.rooms.get(o.room).map_or(b, |r| r.rect);
                    // Room rectangles stop at interior walls' faces; the slab covers the seam.
                    shell.floors.push((r.expand(INNER_WALL_SLACK), o.id));
                    continue;
                }
                Category::Ceiling => {
                    shell.ceiling = o.id;
                    continue;
                }
                Category::Wall if hi[0] <= b.x0 + 1e-4 => { shell.walls[0] = o.id; continue; }
                Category::Wall if lo[0] >= b.x1 - 1e-4 => { shell.walls[1] = o.id; continue; }
                Category::Wall if hi[2] <= b.z0 + 1e-4 => { shell.walls[2] = o.id; continue; }
                Category::Wall if lo[2] >= b.z1 - 1e-4 => { shell.walls[3] = o.id; continue; }
                _ => {}
            }
            for p in &o.parts {
                let [hx, hy, hz] = p.half();
                let c = p.center();
                let builder = match p.shape {
                    PartShape::Cuboid => ColliderBuilder::cuboid(hx.max(1e-3), hy.max(1e-3), hz.max(1e-3)),
                    PartShape::Cylinder => ColliderBuilder::cylinder(hy.max(1e-3), hx.min(hz).max(1e-3)),
                };
                let center = Vector::new(c[0], c[1], c[2]);
                physics.insert_collider(builder.translation(center).user_data(parts.len() as u128), None);
                parts.push(PartInfo { object: o.id, center, half: Vector::new(hx, hy, hz), cylinder: p.shape == PartShape::Cylinder });
            }
        }
        use rapier3d::parry::partitioning::{Bvh, BvhBuildStrategy};
        let bvh = Bvh::from_iter(BvhBuildStrategy::Binned, physics.colliders.iter().map(|(h, c)| (h.into_raw_parts().0 as usize, c.compute_aabb())));
        let room_bvh = if spec.rooms.len() < 2 {
            vec![]
        } else {
            (0..spec.rooms.len())
                .map(|r| {
                    let near = spec.rooms[r].rect.expand(0.1);
                    let leaves = physics.colliders.iter().filter(|(_, c)| {
                        let o = &spec.objects[parts[c.user_data as usize].object as usize - 1];
                        let a = c.compute_aabb();
                        let touches = crate::scene::Rect::new(a.mins.x, a.mins.z, a.maxs.x, a.maxs.z).overlaps(&near);
                        (o.room == r && !o.category.is_structure()) || (o.category.is_structure() && touches)
                    });
                    Bvh::from_iter(BvhBuildStrategy::Binned, leaves.map(|(h, c)| (h.into_raw_parts().0 as usize, c.compute_aabb())))
                })
                .collect()
        };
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
        let mut world = World { spec, physics, bvh, room_bvh, parts, shell, grid: NavGrid { i0: 0, j0: 0, ni: 0, nj: 0, lookup: vec![], cells: vec![], moves: vec![] }, samples };
        world.grid = world.build_grid();
        world
    }

    /// Whether the agent's body at `(x, z)` intersects any collider.
    fn body_collides(&self, x: f32, z: f32) -> bool {
        // A cylinder from 4 cm above the floor to just above the camera.
        let body = Cylinder::new(0.74, AGENT_RADIUS);
        let pos = rapier3d::math::Pose::from_translation(Vector::new(x, 0.78, z));
        self.query().intersect_shape(pos, &body).next().is_some()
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

    /// First hit of a camera ray from inside the building: object id, distance and
    /// surface normal. Rapier's BVH answers for everything inside; the ray is clipped at
    /// the shell, which answers if rapier finds nothing nearer.
    ///
    /// With a [`RoomView`] the room's own tree answers first. Rooms are convex and hold
    /// only their own objects, so a first hit inside the room's closure is the true first
    /// hit; rays that leave through a doorway fall back to the whole scene.
    pub fn cast(&self, qp: &QueryPipeline<'_>, room: Option<&RoomView<'_>>, origin: Vector, dir: Vector, max: f32) -> Option<(u32, f32, Vector)> {
        let (t_shell, shell_id, shell_n) = self.shell.exit(origin, dir);
        let ray = Ray::new(origin, dir);
        let max = max.min(t_shell);
        if let Some(view) = room {
            let (t, hit) = match view.qp.cast_ray(&ray, max, true) {
                Some((h, toi)) => (toi, Some(h)),
                None => (t_shell, None),
            };
            let p = origin + dir * t;
            if view.closure.contains(p.x, p.z) {
                return match hit {
                    Some(h) => {
                        let part = &self.parts[self.physics.colliders[h].user_data as usize];
                        Some((part.object, t, part.normal_at(p)))
                    }
                    None if t_shell <= max && shell_id != 0 => Some((shell_id, t_shell, shell_n)),
                    None => None,
                };
            }
        }
        match qp.cast_ray(&ray, max, true) {
            Some((h, toi)) => {
                let part = &self.parts[self.physics.colliders[h].user_data as usize];
                Some((part.object, toi, part.normal_at(origin + dir * toi)))
            }
            None if t_shell <= max && shell_id != 0 => Some((shell_id, t_shell, shell_n)),
            None => None,
        }
    }

    /// First hit along a ray among the colliders inside the shell (furniture, objects,
    /// interior walls): what can occlude one interior point from another.
    pub fn cast_id(&self, qp: &QueryPipeline<'_>, origin: Vector, dir: Vector, max: f32) -> Option<(u32, f32)> {
        let ray = Ray::new(origin, dir);
        qp.cast_ray(&ray, max, true).map(|(h, toi)| (self.parts[self.physics.colliders[h].user_data as usize].object, toi))
    }

    /// The room-local view for a camera at `(x, z)`, in multi-room scenes.
    pub fn room_view(&self, x: f32, z: f32) -> Option<RoomView<'_>> {
        let r = self.spec.room_at(x, z)?;
        let bvh = self.room_bvh.get(r)?;
        Some(RoomView {
            qp: QueryPipeline {
                dispatcher: self.physics.narrow_phase.query_dispatcher(),
                bvh,
                bodies: &self.physics.bodies,
                colliders: &self.physics.colliders,
                filter: QueryFilter::default(),
            },
            // The room and half of each wall around it (walls are 8 cm thick).
            closure: self.spec.rooms[r].rect.expand(0.045),
        })
    }

    /// A query pipeline over the scene's colliders and our BVH. Cheap to make; not `Sync`,
    /// so make one per thread (FACTS.md).
    pub fn query(&self) -> QueryPipeline<'_> {
        QueryPipeline {
            dispatcher: self.physics.narrow_phase.query_dispatcher(),
            bvh: &self.bvh,
            bodies: &self.physics.bodies,
            colliders: &self.physics.colliders,
            filter: QueryFilter::default(),
        }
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
