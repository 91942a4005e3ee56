//! A generated scene as plain data: rooms, and objects made of axis-aligned parts.
//! The physics world, renderer and oracles are all built from this description.

use domain::{Benchmark, Category, RoomType};

/// An axis-aligned rectangle on the floor plane, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    pub x0: f32,
    pub z0: f32,
    pub x1: f32,
    pub z1: f32,
}

impl Rect {
    pub fn new(x0: f32, z0: f32, x1: f32, z1: f32) -> Self {
        Self { x0: x0.min(x1), z0: z0.min(z1), x1: x0.max(x1), z1: z0.max(z1) }
    }
    pub fn width(&self) -> f32 {
        self.x1 - self.x0
    }
    pub fn depth(&self) -> f32 {
        self.z1 - self.z0
    }
    pub fn area(&self) -> f32 {
        self.width() * self.depth()
    }
    pub fn center(&self) -> (f32, f32) {
        ((self.x0 + self.x1) / 2.0, (self.z0 + self.z1) / 2.0)
    }
    pub fn contains(&self, x: f32, z: f32) -> bool {
        x >= self.x0 && x <= self.x1 && z >= self.z0 && z <= self.z1
    }
    /// Whether the two rectangles overlap by more than a sliver.
    pub fn overlaps(&self, o: &Rect) -> bool {
        self.x0 < o.x1 - 1e-4 && o.x0 < self.x1 - 1e-4 && self.z0 < o.z1 - 1e-4 && o.z0 < self.z1 - 1e-4
    }
    pub fn expand(&self, m: f32) -> Rect {
        Rect { x0: self.x0 - m, z0: self.z0 - m, x1: self.x1 + m, z1: self.z1 + m }
    }
    pub fn inside(&self, o: &Rect) -> bool {
        self.x0 >= o.x0 - 1e-4 && self.z0 >= o.z0 - 1e-4 && self.x1 <= o.x1 + 1e-4 && self.z1 <= o.z1 + 1e-4
    }
}

/// Shape of a part.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    Cuboid,
    /// Vertical cylinder inscribed in the part's box (radius = half the smaller xz side).
    Cylinder,
}

/// One rigid piece of an object, given by its axis-aligned bounds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Part {
    pub min: [f32; 3],
    pub max: [f32; 3],
    pub shape: Shape,
}

impl Part {
    pub fn center(&self) -> [f32; 3] {
        [0, 1, 2].map(|k| (self.min[k] + self.max[k]) / 2.0)
    }
    pub fn half(&self) -> [f32; 3] {
        [0, 1, 2].map(|k| (self.max[k] - self.min[k]) / 2.0)
    }
}

/// An object instance. Its id is its index in [`SceneSpec::objects`] plus one.
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    pub id: u32,
    pub category: Category,
    /// Index of the room it belongs to (the answer key; never shown to the agent).
    pub room: usize,
    pub parts: Vec<Part>,
    pub color: [u8; 3],
}

impl Object {
    /// Axis-aligned bounds of all parts.
    pub fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in &self.parts {
            for k in 0..3 {
                lo[k] = lo[k].min(p.min[k]);
                hi[k] = hi[k].max(p.max[k]);
            }
        }
        (lo, hi)
    }

    /// Bounding-box centre.
    pub fn centroid(&self) -> [f32; 3] {
        let (lo, hi) = self.bounds();
        [0, 1, 2].map(|k| (lo[k] + hi[k]) / 2.0)
    }
}

/// A room: its type and floor rectangle.
#[derive(Debug, Clone, PartialEq)]
pub struct Room {
    pub room_type: RoomType,
    pub rect: Rect,
}

/// A whole generated scene.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneSpec {
    pub name: String,
    pub benchmark: Benchmark,
    /// Interior floor extent (walls stand just outside it).
    pub bounds: Rect,
    pub rooms: Vec<Room>,
    pub objects: Vec<Object>,
}

impl SceneSpec {
    /// The object with instance id `id`.
    pub fn object(&self, id: u32) -> Option<&Object> {
        id.checked_sub(1).and_then(|i| self.objects.get(i as usize))
    }

    /// Index of the room containing the floor point, if any.
    pub fn room_at(&self, x: f32, z: f32) -> Option<usize> {
        self.rooms.iter().position(|r| r.rect.contains(x, z))
    }
}
