//! Placement machinery shared by every room type: local furniture frames against walls,
//! free-space bookkeeping, receptacle surfaces and small-object placement.

use domain::{Category, RoomType};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;

use crate::scene::{Object, Part, Rect, Shape};

use super::palette;

/// A side of a room, named by the direction it faces into the room.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// z = z0, facing +z.
    South,
    /// z = z1, facing −z.
    North,
    /// x = x0, facing +x.
    West,
    /// x = x1, facing −x.
    East,
}

impl Side {
    pub const ALL: [Side; 4] = [Side::South, Side::North, Side::West, Side::East];
}

/// A local frame on the floor: `u` runs along a wall, `v` away from it into the room.
#[derive(Debug, Clone, Copy)]
pub struct Frame {
    ox: f32,
    oz: f32,
    u: (f32, f32),
    v: (f32, f32),
}

impl Frame {
    /// The frame against `side` of `rect`, `t` metres along the wall from its start.
    pub fn wall(rect: &Rect, side: Side, t: f32) -> Frame {
        match side {
            Side::South => Frame { ox: rect.x0 + t, oz: rect.z0, u: (1.0, 0.0), v: (0.0, 1.0) },
            Side::North => Frame { ox: rect.x1 - t, oz: rect.z1, u: (-1.0, 0.0), v: (0.0, -1.0) },
            Side::West => Frame { ox: rect.x0, oz: rect.z1 - t, u: (0.0, -1.0), v: (1.0, 0.0) },
            Side::East => Frame { ox: rect.x1, oz: rect.z0 + t, u: (0.0, 1.0), v: (-1.0, 0.0) },
        }
    }

    /// A world-aligned frame with its origin at `(x, z)`.
    pub fn at(x: f32, z: f32) -> Frame {
        Frame { ox: x, oz: z, u: (1.0, 0.0), v: (0.0, 1.0) }
    }

    /// The same frame moved `du` along its wall.
    pub fn shifted(&self, du: f32) -> Frame {
        Frame { ox: self.ox + du * self.u.0, oz: self.oz + du * self.u.1, ..*self }
    }

    fn point(&self, u: f32, v: f32) -> (f32, f32) {
        (self.ox + u * self.u.0 + v * self.v.0, self.oz + u * self.u.1 + v * self.v.1)
    }

    /// The world rectangle covering local `[u0,u1]×[v0,v1]`.
    pub fn rect(&self, u0: f32, v0: f32, u1: f32, v1: f32) -> Rect {
        let (ax, az) = self.point(u0, v0);
        let (bx, bz) = self.point(u1, v1);
        Rect::new(ax, az, bx, bz)
    }

    /// A part covering local `[u0,u1]×[y0,y1]×[v0,v1]`.
    pub fn part(&self, u0: f32, u1: f32, y0: f32, y1: f32, v0: f32, v1: f32, shape: Shape) -> Part {
        let r = self.rect(u0, v0, u1, v1);
        Part { min: [r.x0, y0, r.z0], max: [r.x1, y1, r.z1], shape }
    }
}

/// Length of a room side.
pub fn side_len(rect: &Rect, side: Side) -> f32 {
    match side {
        Side::South | Side::North => rect.width(),
        Side::West | Side::East => rect.depth(),
    }
}

/// What a receptacle surface is, so each category goes where it belongs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SurfaceKind {
    Counter,
    Burner,
    HighShelf,
    FridgeTop,
    /// Top of an upper cabinet: a last resort, above eye level.
    CabinetTop,
    Table,
    CoffeeTable,
    SideTable,
    Desk,
    Dresser,
    Shelf,
    LowShelf,
    TvStand,
    Seat,
    Bed,
    Vanity,
    ToiletTank,
}

/// A horizontal surface small objects can stand on.
#[derive(Debug, Clone)]
pub struct Surface {
    pub rect: Rect,
    pub y: f32,
    pub kind: SurfaceKind,
    used: Vec<Rect>,
}

/// Incrementally furnishes one room of a scene.
pub struct RoomBuilder<'a> {
    pub rng: &'a mut ChaCha8Rng,
    pub objects: &'a mut Vec<Object>,
    pub room: usize,
    pub room_type: RoomType,
    pub rect: Rect,
    /// Floor footprints of placed furniture.
    pub blocked: Vec<Rect>,
    /// Zones furniture may not enter (door approaches, counter fronts).
    pub keep_clear: Vec<Rect>,
    /// Sides that are outer walls of the building (windows go only there).
    pub outer: Vec<Side>,
    pub surfaces: Vec<Surface>,
}

impl<'a> RoomBuilder<'a> {
    pub fn new(
        rng: &'a mut ChaCha8Rng,
        objects: &'a mut Vec<Object>,
        room: usize,
        room_type: RoomType,
        rect: Rect,
    ) -> Self {
        RoomBuilder { rng, objects, room, room_type, rect, blocked: vec![], keep_clear: vec![], outer: vec![], surfaces: vec![] }
    }

    /// Adds an object and returns its instance id.
    pub fn add(&mut self, category: Category, parts: Vec<Part>) -> u32 {
        let id = self.objects.len() as u32 + 1;
        let color = palette::object_color(category, self.room_type, id);
        self.objects.push(Object { id, category, room: self.room, parts, color });
        id
    }

    pub fn add_surface(&mut self, rect: Rect, y: f32, kind: SurfaceKind) {
        self.surfaces.push(Surface { rect, y, kind, used: vec![] });
    }

    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        if hi <= lo { lo } else { self.rng.random_range(lo..hi) }
    }

    pub fn chance(&mut self, p: f64) -> bool {
        self.rng.random_bool(p)
    }

    /// Whether a footprint is inside the room and clear of furniture and keep-clear zones.
    pub fn is_free(&self, r: &Rect, gap: f32) -> bool {
        r.inside(&self.rect)
            && !self.blocked.iter().any(|b| b.expand(gap).overlaps(r))
            && !self.keep_clear.iter().any(|k| k.overlaps(r))
    }

    /// Finds a wall slot for a `w`×`d` footprint on one of `sides` whose front `front`
    /// metres also stay free of furniture; returns the frame and footprint.
    pub fn wall_slot(&mut self, sides: &[Side], w: f32, d: f32, front: f32) -> Option<(Frame, Side, Rect)> {
        for _ in 0..60 {
            let side = sides[self.rng.random_range(0..sides.len())];
            let len = side_len(&self.rect, side);
            if len < w + 0.02 {
                continue;
            }
            let t = (self.range(0.0, len - w) / 0.05).round() * 0.05;
            let f = Frame::wall(&self.rect, side, t);
            let fp = f.rect(0.0, 0.0, w, d);
            let fr = f.rect(0.0, d, w, d + front);
            if self.is_free(&fp, 0.02) && !self.blocked.iter().any(|b| b.overlaps(&fr)) {
                return Some((f, side, fp));
            }
        }
        None
    }

    /// Finds a spot for a free-standing `w`×`d` footprint at least `gap` from everything.
    pub fn free_slot(&mut self, w: f32, d: f32, gap: f32) -> Option<Rect> {
        for _ in 0..80 {
            let x = self.range(self.rect.x0 + gap, self.rect.x1 - gap - w);
            let z = self.range(self.rect.z0 + gap, self.rect.z1 - gap - d);
            let r = Rect::new(x, z, x + w, z + d);
            if r.expand(gap).inside(&self.rect) && self.is_free(&r, gap) {
                return Some(r);
            }
        }
        None
    }

    /// Places a small object of size `w`×`h`×`d` on a surface of one of `kinds`, chosen
    /// with probability proportional to its area.
    pub fn place_small(&mut self, category: Category, kinds: &[SurfaceKind], size: [f32; 3], shape: Shape) -> Option<u32> {
        let candidates: Vec<usize> = (0..self.surfaces.len())
            .filter(|&i| {
                let r = &self.surfaces[i].rect;
                kinds.contains(&self.surfaces[i].kind) && r.width().max(r.depth()) >= size[0].max(size[2]) + 0.02 && r.width().min(r.depth()) >= size[0].min(size[2]) + 0.02
            })
            .collect();
        if candidates.is_empty() {
            return None;
        }
        let total: f32 = candidates.iter().map(|&i| self.surfaces[i].rect.area()).sum();
        for _ in 0..120 {
            let mut pick = self.range(0.0, total);
            let mut si = candidates[candidates.len() - 1];
            for &i in &candidates {
                pick -= self.surfaces[i].rect.area();
                if pick <= 0.0 {
                    si = i;
                    break;
                }
            }
            let (mut w, h, mut d) = (size[0], size[1], size[2]);
            if self.chance(0.5) {
                std::mem::swap(&mut w, &mut d);
            }
            let s = &self.surfaces[si];
            if s.rect.width() < w + 0.02 || s.rect.depth() < d + 0.02 {
                continue;
            }
            let (sx0, sx1, sz0, sz1, y) = (s.rect.x0 + 0.01, s.rect.x1 - 0.01 - w, s.rect.z0 + 0.01, s.rect.z1 - 0.01 - d, s.y);
            let x = self.range(sx0, sx1);
            let z = self.range(sz0, sz1);
            let r = Rect::new(x, z, x + w, z + d);
            if self.surfaces[si].used.iter().any(|u| u.expand(0.02).overlaps(&r)) {
                continue;
            }
            self.surfaces[si].used.push(r);
            let part = Part { min: [r.x0, y, r.z0], max: [r.x1, y + h, r.z1], shape };
            return Some(self.add(category, vec![part]));
        }
        None
    }

    /// Marks a rectangle of a surface as occupied (by a burner's pot, say).
    pub fn reserve(&mut self, kind: SurfaceKind, r: Rect) {
        if let Some(s) = self.surfaces.iter_mut().find(|s| s.kind == kind && s.rect.overlaps(&r)) {
            s.used.push(r);
        }
    }

    /// A thin object flat on a wall (switch, painting, mirror, window, towel).
    pub fn wall_mounted(&mut self, category: Category, sides: &[Side], w: f32, y0: f32, y1: f32, thick: f32) -> Option<u32> {
        for _ in 0..40 {
            let side = sides[self.rng.random_range(0..sides.len())];
            let len = side_len(&self.rect, side);
            if len < w + 0.4 {
                continue;
            }
            let t = self.range(0.2, len - w - 0.2);
            let f = Frame::wall(&self.rect, side, t);
            let fp = f.rect(0.0, 0.0, w, 0.05);
            // Keep wall décor off door openings and clear of tall furniture.
            if self.keep_clear.iter().any(|k| k.overlaps(&fp)) {
                continue;
            }
            if y0 < 2.0 && self.blocked.iter().any(|b| b.overlaps(&fp) && self.is_tall(b)) {
                continue;
            }
            let part = f.part(0.0, w, y0, y1, 0.0, thick, Shape::Cuboid);
            return Some(self.add(category, vec![part]));
        }
        None
    }

    fn is_tall(&self, footprint: &Rect) -> bool {
        self.objects.iter().filter(|o| o.room == self.room && !o.category.is_structure()).any(|o| {
            let (lo, hi) = o.bounds();
            hi[1] > 1.0 && Rect::new(lo[0], lo[2], hi[0], hi[2]).overlaps(footprint)
        })
    }
}
