//! Procedural, deterministic scene generation from a THOR scene name.
//!
//! iTHOR-like scenes are one furnished room; RoboTHOR-like scenes are apartments of
//! 3–6 rooms cut by binary space partitioning, each cut a wall with one doorway, so
//! every room is reachable. The same name gives the same scene on every machine: the
//! only randomness is a ChaCha8 stream seeded from the name's FNV-1a hash.

mod layout;
mod palette;
mod rooms;

use domain::{Benchmark, Category, RoomType, ServiceError};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::catalog::{SceneKind, parse_scene};
use crate::scene::{Object, Part, Rect, Room, SceneSpec, Shape};
use layout::{Frame, RoomBuilder, Side, side_len};

/// Wall height, metres.
pub const WALL_HEIGHT: f32 = 2.6;
/// Interior wall thickness, metres.
const INNER_WALL: f32 = 0.08;
/// Doorway width, metres.
const DOOR_WIDTH: f32 = 1.0;
/// Smallest side of an apartment room, metres.
const MIN_ROOM_SIDE: f32 = 2.75;

/// 64-bit FNV-1a: a stable hash for seeding (std's hasher is not guaranteed stable).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// Generates the scene called `name`.
pub fn generate(name: &str) -> Result<SceneSpec, ServiceError> {
    let kind = parse_scene(name)?;
    let mut rng = ChaCha8Rng::seed_from_u64(fnv1a(name.as_bytes()));
    Ok(match kind {
        SceneKind::Ithor { room, .. } => ithor(name, room, &mut rng),
        SceneKind::Robothor => apartment(name, &mut rng),
    })
}

fn snap(v: f32) -> f32 {
    (v / 0.25).round() * 0.25
}

fn box_part(min: [f32; 3], max: [f32; 3]) -> Part {
    Part { min, max, shape: Shape::Cuboid }
}

fn push(objects: &mut Vec<Object>, category: Category, room: usize, room_type: RoomType, parts: Vec<Part>) {
    let id = objects.len() as u32 + 1;
    let color = palette::object_color(category, room_type, id);
    objects.push(Object { id, category, room, parts, color });
}

/// Outer walls, floor and ceiling of the whole building.
fn shell(objects: &mut Vec<Object>, b: &Rect, room_type: RoomType) {
    let (t, h) = (0.1, WALL_HEIGHT);
    for (min, max) in [
        ([b.x0 - t, 0.0, b.z0 - t], [b.x1 + t, h, b.z0]),
        ([b.x0 - t, 0.0, b.z1], [b.x1 + t, h, b.z1 + t]),
        ([b.x0 - t, 0.0, b.z0], [b.x0, h, b.z1]),
        ([b.x1, 0.0, b.z0], [b.x1 + t, h, b.z1]),
    ] {
        push(objects, Category::Wall, 0, room_type, vec![box_part(min, max)]);
    }
    push(objects, Category::Ceiling, 0, room_type, vec![box_part([b.x0 - t, h, b.z0 - t], [b.x1 + t, h + 0.05, b.z1 + t])]);
}

fn floor(objects: &mut Vec<Object>, r: &Rect, room: usize, room_type: RoomType) {
    push(objects, Category::Floor, room, room_type, vec![box_part([r.x0 - 0.05, -0.05, r.z0 - 0.05], [r.x1 + 0.05, 0.0, r.z1 + 0.05])]);
}

/// Room side lengths per type, metres (x range, z range).
fn ithor_size(room: RoomType) -> ((f32, f32), (f32, f32)) {
    match room {
        RoomType::Kitchen => ((4.0, 6.0), (3.5, 5.0)),
        RoomType::LivingRoom => ((4.5, 6.5), (4.0, 5.75)),
        RoomType::Bedroom => ((3.75, 5.5), (3.5, 5.0)),
        RoomType::Bathroom => ((2.5, 3.5), (2.25, 3.25)),
    }
}

fn ithor(name: &str, room_type: RoomType, rng: &mut ChaCha8Rng) -> SceneSpec {
    let ((wx0, wx1), (dz0, dz1)) = ithor_size(room_type);
    let w = snap(rng.random_range(wx0..wx1));
    let d = snap(rng.random_range(dz0..dz1));
    let rect = Rect::new(0.0, 0.0, w, d);
    let mut objects = Vec::new();
    shell(&mut objects, &rect, room_type);
    floor(&mut objects, &rect, 0, room_type);
    let mut b = RoomBuilder::new(rng, &mut objects, 0, room_type, rect);
    b.outer = Side::ALL.to_vec();
    // A door on one wall, and its approach kept clear.
    let side = Side::ALL[b.rng_usize(4)];
    let len = side_len(&rect, side);
    let t = b.range(0.3, len - DOOR_WIDTH - 0.3);
    let f = Frame::wall(&rect, side, t);
    b.add(Category::Door, vec![f.part(0.0, 0.9, 0.0, 2.05, 0.0, 0.03, Shape::Cuboid)]);
    b.keep_clear.push(f.rect(-0.1, 0.0, DOOR_WIDTH, 1.0));
    light_switch(&mut b, side, t);
    rooms::furnish(&mut b);
    SceneSpec { name: name.to_string(), benchmark: Benchmark::Ithor, bounds: rect, rooms: vec![Room { room_type, rect }], objects }
}

/// A light switch on the wall beside a doorway that starts `t` along `side`.
fn light_switch(b: &mut RoomBuilder<'_>, side: Side, t: f32) {
    let len = side_len(&b.rect, side);
    let u = if t > 0.35 { t - 0.25 } else { (t + DOOR_WIDTH + 0.15).min(len - 0.1) };
    let f = Frame::wall(&b.rect, side, u);
    let y = b.range(1.15, 1.35);
    b.add(Category::LightSwitch, vec![f.part(0.0, 0.08, y, y + 0.12, 0.0, 0.02, Shape::Cuboid)]);
}

/// An interior wall along a line, with a doorway `[gap0, gap0 + DOOR_WIDTH]` in it.
#[derive(Debug, Clone, Copy)]
struct Cut {
    /// True for a wall at constant x (running along z).
    along_z: bool,
    at: f32,
    from: f32,
    to: f32,
    gap0: f32,
}

fn apartment(name: &str, rng: &mut ChaCha8Rng) -> SceneSpec {
    let w = snap(rng.random_range(6.5..9.0));
    let d = snap(rng.random_range(5.5..7.5));
    let bounds = Rect::new(0.0, 0.0, w, d);
    let n_rooms = ((w * d / 12.5).round() as i32 + rng.random_range(-1..=1)).clamp(3, 6) as usize;
    // Binary space partitioning; a draw whose cuts box themselves in is redrawn, and
    // after many failures one room fewer is asked for (never fewer than three).
    let (mut regions, mut cuts) = (vec![bounds], Vec::new());
    for attempt in 0..60 {
        let want = if attempt < 30 { n_rooms } else { n_rooms.saturating_sub(1).max(3) };
        (regions, cuts) = bsp(bounds, want, rng);
        if regions.len() >= want {
            break;
        }
    }
    // Room types: the largest is the living room, then the kitchen, the smallest the bathroom.
    let mut by_area: Vec<usize> = (0..regions.len()).collect();
    by_area.sort_by(|&a, &b| regions[b].area().total_cmp(&regions[a].area()));
    let mut types = vec![RoomType::Bedroom; regions.len()];
    types[by_area[0]] = RoomType::LivingRoom;
    types[by_area[1]] = RoomType::Kitchen;
    if regions.len() >= 4 {
        types[*by_area.last().expect("rooms")] = RoomType::Bathroom;
    }
    if regions.len() >= 6 && rng.random_bool(0.5) {
        types[by_area[regions.len() - 2]] = RoomType::Bathroom;
    }

    let mut objects = Vec::new();
    shell(&mut objects, &bounds, RoomType::LivingRoom);
    for c in &cuts {
        let h = INNER_WALL / 2.0;
        let mut segs = vec![(c.from, c.gap0, 0.0), (c.gap0 + DOOR_WIDTH, c.to, 0.0), (c.gap0, c.gap0 + DOOR_WIDTH, 2.1)];
        segs.retain(|s| s.1 - s.0 > 0.01);
        for (a, b, y0) in segs {
            let (min, max) = if c.along_z {
                ([c.at - h, y0, a], [c.at + h, WALL_HEIGHT, b])
            } else {
                ([a, y0, c.at - h], [b, WALL_HEIGHT, c.at + h])
            };
            push(&mut objects, Category::Wall, 0, RoomType::LivingRoom, vec![box_part(min, max)]);
        }
    }
    let mut rooms = Vec::new();
    for (i, r) in regions.iter().enumerate() {
        // Inset the interior sides by half a wall so furniture stands against the wall's face.
        let inset = |v: f32, outer: f32, sign: f32| if (v - outer).abs() < 0.01 { v } else { v + sign * INNER_WALL / 2.0 };
        let rect = Rect::new(inset(r.x0, bounds.x0, 1.0), inset(r.z0, bounds.z0, 1.0), inset(r.x1, bounds.x1, -1.0), inset(r.z1, bounds.z1, -1.0));
        rooms.push(Room { room_type: types[i], rect });
        floor(&mut objects, r, i, types[i]);
    }
    for (i, room) in rooms.iter().enumerate() {
        let mut b = RoomBuilder::new(rng, &mut objects, i, room.room_type, room.rect);
        let rect = room.rect;
        b.outer = Side::ALL
            .into_iter()
            .filter(|s| match s {
                Side::South => (rect.z0 - bounds.z0).abs() < 0.01,
                Side::North => (rect.z1 - bounds.z1).abs() < 0.01,
                Side::West => (rect.x0 - bounds.x0).abs() < 0.01,
                Side::East => (rect.x1 - bounds.x1).abs() < 0.01,
            })
            .collect();
        let mut switch_done = false;
        for c in &cuts {
            // Which side of this room, if any, the cut's doorway opens on.
            let side = if c.along_z {
                if (c.at - INNER_WALL / 2.0 - rect.x1).abs() < 0.02 { Some(Side::East) } else if (c.at + INNER_WALL / 2.0 - rect.x0).abs() < 0.02 { Some(Side::West) } else { None }
            } else if (c.at - INNER_WALL / 2.0 - rect.z1).abs() < 0.02 {
                Some(Side::North)
            } else if (c.at + INNER_WALL / 2.0 - rect.z0).abs() < 0.02 {
                Some(Side::South)
            } else {
                None
            };
            let Some(side) = side else { continue };
            let (lo, hi) = if c.along_z { (rect.z0, rect.z1) } else { (rect.x0, rect.x1) };
            if c.gap0 + DOOR_WIDTH <= lo || c.gap0 >= hi {
                continue; // the doorway is in another room's stretch of this wall
            }
            let gap = if c.along_z {
                Rect::new(rect.x0.max(c.at - 1.1), c.gap0 - 0.1, rect.x1.min(c.at + 1.1), c.gap0 + DOOR_WIDTH + 0.1)
            } else {
                Rect::new(c.gap0 - 0.1, rect.z0.max(c.at - 1.1), c.gap0 + DOOR_WIDTH + 0.1, rect.z1.min(c.at + 1.1))
            };
            b.keep_clear.push(gap);
            if !switch_done {
                // Distance along the side's own direction to the doorway's start.
                let t = match side {
                    Side::South => c.gap0 - rect.x0,
                    Side::North => rect.x1 - (c.gap0 + DOOR_WIDTH),
                    Side::West => rect.z1 - (c.gap0 + DOOR_WIDTH),
                    Side::East => c.gap0 - rect.z0,
                };
                light_switch(&mut b, side, t.max(0.0));
                switch_done = true;
            }
        }
        rooms::furnish(&mut b);
    }
    SceneSpec { name: name.to_string(), benchmark: Benchmark::Robothor, bounds, rooms, objects }
}

/// One draw of the binary space partition into `n_rooms` regions.
fn bsp(bounds: Rect, n_rooms: usize, rng: &mut ChaCha8Rng) -> (Vec<Rect>, Vec<Cut>) {
    let mut regions = vec![bounds];
    let mut cuts: Vec<Cut> = Vec::new();
    'split: while regions.len() < n_rooms {
        let mut order: Vec<usize> = (0..regions.len()).collect();
        order.sort_by(|&a, &b| regions[b].area().total_cmp(&regions[a].area()));
        // Largest region first, its longer side first; the shorter side if that fails.
        let tries: Vec<(usize, bool)> = order.iter().flat_map(|&i| {
            let long = regions[i].width() >= regions[i].depth();
            [(i, long), (i, !long)]
        }).collect();
        for (i, along_z) in tries {
            let r = regions[i];
            let (lo, hi) = if along_z { (r.x0, r.x1) } else { (r.z0, r.z1) };
            if hi - lo < 2.0 * MIN_ROOM_SIDE {
                continue;
            }
            for _ in 0..40 {
                let at = snap(lo + (hi - lo) * rng.random_range(0.3..0.7));
                if at - lo < MIN_ROOM_SIDE || hi - at < MIN_ROOM_SIDE {
                    continue;
                }
                // Never run a wall through an earlier doorway.
                let blocks_door = cuts.iter().any(|c| {
                    c.along_z != along_z && c.gap0 - 0.5 < at && at < c.gap0 + DOOR_WIDTH + 0.5
                        && if along_z { (c.at - r.z0).abs() < 0.01 || (c.at - r.z1).abs() < 0.01 } else { (c.at - r.x0).abs() < 0.01 || (c.at - r.x1).abs() < 0.01 }
                });
                if blocks_door {
                    continue;
                }
                let (from, to) = if along_z { (r.z0, r.z1) } else { (r.x0, r.x1) };
                let gap0 = snap(rng.random_range(from + 0.25..to - DOOR_WIDTH - 0.25));
                cuts.push(Cut { along_z, at, from, to, gap0 });
                let (a, b) = if along_z {
                    (Rect::new(r.x0, r.z0, at, r.z1), Rect::new(at, r.z0, r.x1, r.z1))
                } else {
                    (Rect::new(r.x0, r.z0, r.x1, at), Rect::new(r.x0, at, r.x1, r.z1))
                };
                regions[i] = a;
                regions.push(b);
                continue 'split;
            }
        }
        break; // nothing left that can be cut
    }
    (regions, cuts)
}
