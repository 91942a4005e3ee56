//! Furnishing by room type: counters, appliances and tables in kitchens; sofa, TV and
//! shelves in living rooms; bed, desk and dresser in bedrooms; toilet, bath and vanity in
//! bathrooms — then the room type's target categories on their receptacles.

use domain::{Category, RoomType};

use super::layout::{Frame, RoomBuilder, Side, SurfaceKind as K};
use crate::scene::{Rect, Shape};

use Category as C;
use Shape::{Cuboid as B, Cylinder as Cyl};

/// Furnishes the builder's room by its type.
pub fn furnish(b: &mut RoomBuilder<'_>) {
    match b.room_type {
        RoomType::Kitchen => kitchen(b),
        RoomType::LivingRoom => living_room(b),
        RoomType::Bedroom => bedroom(b),
        RoomType::Bathroom => bathroom(b),
    }
    decor(b);
}

// ---------------------------------------------------------------- kitchen

fn counter_module(b: &mut RoomBuilder<'_>, f: &Frame, w: f32, upper: bool) {
    b.add(C::Cabinet, vec![f.part(0.0, w, 0.0, 0.86, 0.0, 0.6, B)]);
    b.add(C::CounterTop, vec![f.part(0.0, w, 0.86, 0.9, 0.0, 0.62, B)]);
    b.add_surface(f.rect(0.02, 0.04, w - 0.02, 0.58), 0.9, K::Counter);
    if upper {
        if b.chance(0.6) {
            b.add(C::Cabinet, vec![f.part(0.0, w, 1.45, 2.15, 0.0, 0.35, B)]);
            b.add_surface(f.rect(0.03, 0.03, w - 0.03, 0.32), 2.15, K::CabinetTop);
        } else {
            // An open shelf above eye level: what stands on it needs LookUp from close by.
            b.add(C::Shelf, vec![f.part(0.0, w, 1.85, 1.88, 0.0, 0.3, B)]);
            b.add_surface(f.rect(0.03, 0.03, w - 0.03, 0.27), 1.88, K::HighShelf);
        }
    }
}

fn sink_module(b: &mut RoomBuilder<'_>, f: &Frame, w: f32) {
    counter_module(b, f, w, false);
    b.add(C::Sink, vec![f.part(0.12, w - 0.12, 0.88, 0.94, 0.1, 0.5, B)]);
    b.reserve(K::Counter, f.rect(0.1, 0.08, w - 0.1, 0.52));
    b.add(C::Window, vec![f.part(0.0, w, 1.1, 1.9, 0.0, 0.02, B)]);
}

fn stove_module(b: &mut RoomBuilder<'_>, f: &Frame) {
    let w = 0.76;
    b.add(C::Oven, vec![f.part(0.0, w, 0.0, 0.88, 0.0, 0.62, B)]);
    for (u, v) in [(0.2, 0.18), (0.56, 0.18), (0.2, 0.44), (0.56, 0.44)] {
        b.add(C::StoveBurner, vec![f.part(u - 0.09, u + 0.09, 0.88, 0.9, v - 0.09, v + 0.09, Cyl)]);
        b.add_surface(f.rect(u - 0.15, v - 0.15, u + 0.15, v + 0.15), 0.9, K::Burner);
    }
    if b.chance(0.5) {
        b.add(C::Microwave, vec![f.part(0.13, 0.63, 1.45, 1.75, 0.0, 0.36, B)]);
    }
}

fn fridge_module(b: &mut RoomBuilder<'_>, f: &Frame) {
    b.add(C::Fridge, vec![f.part(0.0, 0.8, 0.0, 1.8, 0.0, 0.72, B)]);
    b.add_surface(f.rect(0.05, 0.05, 0.75, 0.6), 1.8, K::FridgeTop);
}

/// A run of counter modules along one wall; returns whether it was placed.
fn counter_run(b: &mut RoomBuilder<'_>, sides: &[Side], modules: &[&str]) -> bool {
    counter_run_with_front(b, sides, modules, 0.7)
}

fn counter_run_with_front(b: &mut RoomBuilder<'_>, sides: &[Side], modules: &[&str], front: f32) -> bool {
    let widths: Vec<f32> = modules
        .iter()
        .map(|m| match *m {
            "fridge" => 0.8,
            "stove" => 0.76,
            "sink" => 0.9,
            _ => 0.6,
        })
        .collect();
    let total: f32 = widths.iter().sum();
    let Some((f, _, fp)) = b.wall_slot(sides, total, 0.72, front) else { return false };
    b.blocked.push(fp);
    b.keep_clear.push(f.rect(0.0, 0.72, total, 1.3));
    let mut u = 0.0;
    for (m, w) in modules.iter().zip(&widths) {
        let g = f.shifted(u);
        match *m {
            "fridge" => fridge_module(b, &g),
            "stove" => stove_module(b, &g),
            "sink" => sink_module(b, &g, *w),
            _ => {
                let upper = b.chance(0.7);
                counter_module(b, &g, *w, upper)
            }
        }
        u += w;
    }
    true
}

fn kitchen(b: &mut RoomBuilder<'_>) {
    let sides = Side::ALL;
    let longest = Side::ALL.into_iter().max_by(|a, c| {
        super::layout::side_len(&b.rect, *a).total_cmp(&super::layout::side_len(&b.rect, *c))
    });
    let main_sides: Vec<Side> = longest.into_iter().collect();
    let room_len = super::layout::side_len(&b.rect, main_sides[0]);
    let n_counters = (((room_len - 0.8 - 0.76 - 0.9 - 0.6) / 0.6).floor() as i32).clamp(1, 3) as usize;
    let mut run: Vec<&str> = vec!["fridge", "counter"];
    run.extend(std::iter::repeat_n("counter", n_counters.saturating_sub(1)));
    run.extend(["stove", "counter", "sink"]);
    if b.chance(0.5) {
        run.reverse();
    }
    if !counter_run(b, &main_sides, &run) {
        // Small kitchens: split the run over two walls, the sink's first.
        counter_run(b, &sides, &["counter", "sink"]);
        counter_run(b, &sides, &["fridge", "counter", "stove"]);
    } else if b.chance(0.6) {
        let extra = ["counter", "counter", "counter"];
        let n = 2 + usize::from(b.chance(0.5));
        counter_run(b, &sides, &extra[..n]);
    }
    // Small kitchens can lose a module to a crowded wall: give each its own slot.
    for (cat, module) in [(C::Sink, "sink"), (C::Oven, "stove"), (C::Fridge, "fridge")] {
        if !b.has(cat) && !counter_run(b, &sides, &[module]) {
            counter_run_with_front(b, &sides, &[module], 0.0);
        }
    }
    if !b.has(C::Fridge) {
        if let Some(r) = b.free_slot(0.8, 0.72, 0.3) {
            b.blocked.push(r);
            fridge_module(b, &Frame::at(r.x0, r.z0));
        }
    }
    // Dining table with chairs.
    let (tw, td) = if b.chance(0.5) { (1.2, 0.8) } else { (0.9, 0.9) };
    let chairs = 2 + b.rng_usize(3);
    table_with_chairs(b, C::DiningTable, tw, td, 0.75, K::Table, chairs);
    floor_item(b, C::GarbageCan, 0.32, 0.32, 0.45, Cyl);
    if b.chance(0.5) {
        floor_item(b, C::HousePlant, 0.35, 0.35, 0.8, Cyl);
    }

    // Largest first, so the counters still have room for them.
    if !b.has(C::Microwave) {
        small(b, C::Microwave, &[K::Counter], [0.48, 0.3, 0.34], B);
    }
    small(b, C::Pot, &[K::Burner, K::Counter], [0.24, 0.16, 0.24], Cyl);
    small(b, C::Pan, &[K::Burner, K::Counter], [0.24, 0.05, 0.24], Cyl);
    small(b, C::Kettle, &[K::Burner, K::Counter], [0.2, 0.24, 0.2], Cyl);
    small(b, C::CoffeeMachine, &[K::Counter], [0.24, 0.36, 0.3], B);
    small(b, C::Toaster, &[K::Counter], [0.28, 0.2, 0.17], B);
    let n = 1 + b.rng_usize(2);
    for _ in 0..n {
        small(b, C::Bowl, &[K::Counter, K::Table, K::HighShelf, K::FridgeTop], [0.16, 0.07, 0.16], Cyl);
        small(b, C::Plate, &[K::Counter, K::Table, K::HighShelf], [0.22, 0.02, 0.22], Cyl);
    }
    small(b, C::CellPhone, &[K::Counter, K::Table], [0.07, 0.01, 0.14], B);
    for (c, size, shape) in [(C::Mug, [0.09, 0.1, 0.09], Cyl), (C::Apple, [0.08, 0.08, 0.08], B), (C::Vase, [0.12, 0.25, 0.12], Cyl)] {
        if b.chance(0.6) {
            b.place_small(c, &[K::Counter, K::Table, K::HighShelf], size, shape);
        }
    }
}

// ------------------------------------------------------------ living room

fn living_room(b: &mut RoomBuilder<'_>) {
    let sofa_w = b.range(1.6, 2.2);
    if let Some((f, side, fp)) = b.wall_slot(&Side::ALL, sofa_w, 0.9, 1.1) {
        b.blocked.push(fp);
        b.add(
            C::Sofa,
            vec![
                f.part(0.0, sofa_w, 0.0, 0.42, 0.0, 0.9, B),
                f.part(0.0, sofa_w, 0.42, 0.85, 0.0, 0.22, B),
                f.part(0.0, 0.18, 0.42, 0.62, 0.22, 0.9, B),
                f.part(sofa_w - 0.18, sofa_w, 0.42, 0.62, 0.22, 0.9, B),
            ],
        );
        b.add_surface(f.rect(0.2, 0.24, sofa_w - 0.2, 0.85), 0.42, K::Seat);
        // Coffee table in front of the sofa, and the TV on the facing wall.
        let ct = f.rect(sofa_w / 2.0 - 0.5, 1.35, sofa_w / 2.0 + 0.5, 1.9);
        if b.is_free(&ct, 0.05) {
            table(b, C::CoffeeTable, ct, 0.45, K::CoffeeTable);
        }
        let opposite = match side {
            Side::South => Side::North,
            Side::North => Side::South,
            Side::West => Side::East,
            Side::East => Side::West,
        };
        tv_stand(b, &[opposite]);
        if b.chance(0.7) {
            side_table(b, &[side]);
        }
    }
    if !b.has(C::Television) {
        tv_stand(b, &Side::ALL);
    }
    if !b.has(C::Television) {
        b.wall_mounted(C::Television, &Side::ALL, 1.0, 1.1, 1.7, 0.08);
    }
    if !b.has(C::CoffeeTable) {
        if let Some(r) = b.free_slot(1.0, 0.55, 0.6) {
            table(b, C::CoffeeTable, r, 0.45, K::CoffeeTable);
        }
    }
    // Targets' furniture first, optional pieces after.
    if b.chance(0.5) {
        desk_with_chair(b);
    }
    ensure_chair(b);
    floor_lamp(b);
    if !b.has(C::FloorLamp) {
        floor_item(b, C::FloorLamp, 0.4, 0.4, 1.75, Cyl);
    }
    floor_item(b, C::GarbageCan, 0.3, 0.3, 0.4, Cyl);
    side_table(b, &Side::ALL);
    bookshelf(b);
    if b.chance(0.6) {
        armchair(b);
    }
    if b.chance(0.6) {
        floor_item(b, C::HousePlant, 0.35, 0.35, 0.9, Cyl);
    }

    small(b, C::DeskLamp, &[K::SideTable, K::Desk], [0.22, 0.45, 0.22], Cyl);
    small(b, C::RemoteControl, &[K::CoffeeTable, K::Seat, K::TvStand], [0.05, 0.025, 0.17], B);
    small(b, C::Laptop, &[K::CoffeeTable, K::Desk, K::Seat], [0.34, 0.03, 0.24], B);
    small(b, C::CellPhone, &[K::CoffeeTable, K::SideTable, K::Seat], [0.07, 0.01, 0.14], B);
    let n = 2 + b.rng_usize(3);
    books(b, n);
    for _ in 0..2 {
        b.place_small(C::Pillow, &[K::Seat], [0.42, 0.14, 0.3], B);
    }
    for (c, size, shape) in [(C::Vase, [0.12, 0.28, 0.12], Cyl), (C::Statue, [0.1, 0.26, 0.1], B)] {
        if b.chance(0.6) {
            b.place_small(c, &[K::Shelf, K::TvStand, K::SideTable, K::CoffeeTable], size, shape);
        }
    }
}

fn tv_stand(b: &mut RoomBuilder<'_>, sides: &[Side]) {
    let w = 1.4;
    if let Some((f, _, fp)) = b.wall_slot(sides, w, 0.45, 0.9) {
        b.blocked.push(fp);
        b.add(C::TVStand, vec![f.part(0.0, w, 0.0, 0.5, 0.0, 0.45, B)]);
        b.add(C::Television, vec![f.part(0.2, w - 0.2, 0.5, 1.12, 0.05, 0.12, B)]);
        b.add_surface(f.rect(0.02, 0.15, w - 0.02, 0.43), 0.5, K::TvStand);
        b.reserve(K::TvStand, f.rect(0.2, 0.0, w - 0.2, 0.2));
    }
}

fn side_table(b: &mut RoomBuilder<'_>, sides: &[Side]) {
    if let Some((f, _, fp)) = b.wall_slot(sides, 0.5, 0.5, 0.4) {
        b.blocked.push(fp);
        b.add(C::SideTable, vec![f.part(0.0, 0.5, 0.0, 0.6, 0.0, 0.5, B)]);
        b.add_surface(f.rect(0.02, 0.02, 0.48, 0.48), 0.6, K::SideTable);
    }
}

fn bookshelf(b: &mut RoomBuilder<'_>) {
    let w = b.range(0.8, 1.2);
    let h = 2.0;
    if let Some((f, _, fp)) = b.wall_slot(&Side::ALL, w, 0.36, 0.8) {
        b.blocked.push(fp);
        let mut parts = vec![
            f.part(0.0, 0.03, 0.0, h, 0.0, 0.36, B),
            f.part(w - 0.03, w, 0.0, h, 0.0, 0.36, B),
            f.part(0.0, w, 0.0, h, 0.0, 0.02, B),
        ];
        for (i, y) in [0.05, 0.45, 0.85, 1.25, 1.65, 1.97].into_iter().enumerate() {
            parts.push(f.part(0.03, w - 0.03, y - 0.03, y, 0.02, 0.36, B));
            if i < 5 {
                let kind = if y < 0.5 { K::LowShelf } else { K::Shelf };
                b.add_surface(f.rect(0.04, 0.04, w - 0.04, 0.34), y, kind);
            }
        }
        b.add(C::Shelf, parts);
    }
}

fn armchair(b: &mut RoomBuilder<'_>) {
    if let Some((f, _, fp)) = b.wall_slot(&Side::ALL, 0.8, 0.8, 0.6) {
        b.blocked.push(fp);
        b.add(
            C::ArmChair,
            vec![
                f.part(0.0, 0.8, 0.0, 0.42, 0.0, 0.8, B),
                f.part(0.0, 0.8, 0.42, 0.9, 0.0, 0.2, B),
                f.part(0.0, 0.14, 0.42, 0.62, 0.2, 0.8, B),
                f.part(0.66, 0.8, 0.42, 0.62, 0.2, 0.8, B),
            ],
        );
        b.add_surface(f.rect(0.16, 0.22, 0.64, 0.78), 0.42, K::Seat);
    }
}

fn floor_lamp(b: &mut RoomBuilder<'_>) {
    if let Some((f, _, fp)) = b.wall_slot(&Side::ALL, 0.4, 0.4, 0.3) {
        b.blocked.push(fp);
        b.add(
            C::FloorLamp,
            vec![
                f.part(0.1, 0.3, 0.0, 0.04, 0.1, 0.3, Cyl),
                f.part(0.18, 0.22, 0.04, 1.4, 0.18, 0.22, Cyl),
                f.part(0.0, 0.4, 1.4, 1.75, 0.0, 0.4, Cyl),
            ],
        );
    }
}

// ---------------------------------------------------------------- bedroom

fn bedroom(b: &mut RoomBuilder<'_>) {
    let bw = if b.chance(0.5) { 1.4 } else { 1.7 };
    if let Some((f, _, fp)) = b.wall_slot(&Side::ALL, bw, 2.05, 0.5) {
        b.blocked.push(fp);
        b.add(C::Bed, vec![f.part(0.0, bw, 0.0, 0.55, 0.0, 2.05, B), f.part(0.0, bw, 0.55, 1.05, 0.0, 0.06, B)]);
        b.add_surface(f.rect(0.1, 0.6, bw - 0.1, 1.95), 0.55, K::Bed);
        for k in 0..2 {
            let u0 = 0.1 + k as f32 * (bw / 2.0);
            b.add(C::Pillow, vec![f.part(u0, u0 + bw / 2.0 - 0.2, 0.55, 0.68, 0.08, 0.45, B)]);
        }
        // Night stands either side of the bed.
        for u in [-0.5, bw] {
            let g = f.shifted(u);
            let r = g.rect(0.0, 0.0, 0.45, 0.45);
            if b.is_free(&r, 0.01) {
                b.blocked.push(r);
                b.add(C::SideTable, vec![g.part(0.0, 0.45, 0.0, 0.55, 0.0, 0.45, B)]);
                b.add_surface(g.rect(0.02, 0.02, 0.43, 0.43), 0.55, K::SideTable);
            }
        }
    }
    desk_with_chair(b);
    ensure_chair(b);
    floor_item(b, C::GarbageCan, 0.3, 0.3, 0.4, Cyl);
    if let Some((f, _, fp)) = b.wall_slot(&Side::ALL, 1.0, 0.5, 0.7) {
        b.blocked.push(fp);
        b.add(C::Dresser, vec![f.part(0.0, 1.0, 0.0, 0.9, 0.0, 0.5, B)]);
        b.add_surface(f.rect(0.02, 0.02, 0.98, 0.48), 0.9, K::Dresser);
    }
    if b.chance(0.6) {
        bookshelf(b);
    }
    small(b, C::AlarmClock, &[K::SideTable, K::Dresser, K::Shelf, K::Desk], [0.15, 0.1, 0.08], B);
    small(b, C::DeskLamp, &[K::Desk, K::SideTable], [0.22, 0.45, 0.22], Cyl);
    small(b, C::Laptop, &[K::Desk, K::Bed], [0.34, 0.03, 0.24], B);
    small(b, C::CellPhone, &[K::Bed, K::SideTable, K::Desk, K::Dresser], [0.07, 0.01, 0.14], B);
    let n = 1 + b.rng_usize(3);
    books(b, n);
    for (c, size, shape) in [(C::Mug, [0.09, 0.1, 0.09], Cyl), (C::Vase, [0.12, 0.25, 0.12], Cyl), (C::Statue, [0.1, 0.24, 0.1], B)] {
        if b.chance(0.5) {
            b.place_small(c, &[K::Dresser, K::Desk, K::Shelf, K::SideTable], size, shape);
        }
    }
}

// --------------------------------------------------------------- bathroom

fn bathroom(b: &mut RoomBuilder<'_>) {
    let vw = if b.rect.width().min(b.rect.depth()) < 2.6 { 0.7 } else { 0.9 };
    if let Some((f, _, fp)) = b.wall_slot(&Side::ALL, vw, 0.5, 0.6) {
        b.blocked.push(fp);
        b.add(C::Cabinet, vec![f.part(0.0, vw, 0.0, 0.8, 0.0, 0.5, B)]);
        b.add(C::CounterTop, vec![f.part(0.0, vw, 0.8, 0.84, 0.0, 0.52, B)]);
        b.add(C::Sink, vec![f.part(0.22, vw - 0.22, 0.82, 0.9, 0.1, 0.42, B)]);
        b.add(C::Mirror, vec![f.part(0.1, vw - 0.1, 1.2, 1.9, 0.0, 0.02, B)]);
        b.add_surface(f.rect(0.02, 0.04, vw - 0.02, 0.48), 0.84, K::Vanity);
        b.reserve(K::Vanity, f.rect(0.2, 0.0, vw - 0.2, 0.45));
    }
    if let Some((f, _, fp)) = b.wall_slot(&Side::ALL, 0.45, 0.72, 0.5) {
        b.blocked.push(fp);
        b.add(
            C::Toilet,
            vec![
                f.part(0.07, 0.38, 0.0, 0.42, 0.2, 0.68, Cyl),
                f.part(0.0, 0.45, 0.0, 0.8, 0.0, 0.2, B),
            ],
        );
        b.add_surface(f.rect(0.04, 0.02, 0.41, 0.18), 0.8, K::ToiletTank);
        b.place_small(C::ToiletPaper, &[K::ToiletTank], [0.11, 0.11, 0.11], Cyl);
    }
    if let Some((f, _, fp)) = b.wall_slot(&Side::ALL, 1.6, 0.75, 0.3) {
        b.blocked.push(fp);
        b.add(C::Bathtub, vec![f.part(0.0, 1.6, 0.0, 0.55, 0.0, 0.75, B)]);
    }
    floor_item(b, C::GarbageCan, 0.26, 0.26, 0.35, Cyl);
    b.wall_mounted(C::Towel, &Side::ALL, 0.4, 0.9, 1.45, 0.04);
    b.place_small(C::SoapBottle, &[K::Vanity], [0.07, 0.18, 0.07], Cyl);
}

// ----------------------------------------------------------------- shared

fn table(b: &mut RoomBuilder<'_>, category: Category, r: Rect, h: f32, kind: K) -> Frame {
    b.blocked.push(r);
    let f = Frame::at(r.x0, r.z0);
    let (w, d) = (r.width(), r.depth());
    let l = 0.05;
    b.add(
        category,
        vec![
            f.part(0.0, w, h - 0.04, h, 0.0, d, B),
            f.part(0.02, 0.02 + l, 0.0, h - 0.04, 0.02, 0.02 + l, B),
            f.part(w - 0.02 - l, w - 0.02, 0.0, h - 0.04, 0.02, 0.02 + l, B),
            f.part(0.02, 0.02 + l, 0.0, h - 0.04, d - 0.02 - l, d - 0.02, B),
            f.part(w - 0.02 - l, w - 0.02, 0.0, h - 0.04, d - 0.02 - l, d - 0.02, B),
        ],
    );
    b.add_surface(f.rect(0.02, 0.02, w - 0.02, d - 0.02), h, kind);
    f
}

fn chair_at(b: &mut RoomBuilder<'_>, r: Rect, back_side: Side) {
    b.blocked.push(r);
    let (x0, z0, x1, z1) = (r.x0, r.z0, r.x1, r.z1);
    let back = match back_side {
        Side::South => [x0, 0.45, z0, x1, 0.95, z0 + 0.05],
        Side::North => [x0, 0.45, z1 - 0.05, x1, 0.95, z1],
        Side::West => [x0, 0.45, z0, x0 + 0.05, 0.95, z1],
        Side::East => [x1 - 0.05, 0.45, z0, x1, 0.95, z1],
    };
    let l = 0.04;
    let mut parts = vec![crate::scene::Part { min: [x0, 0.42, z0], max: [x1, 0.46, z1], shape: B }];
    parts.push(crate::scene::Part { min: [back[0], back[1], back[2]], max: [back[3], back[4], back[5]], shape: B });
    for (lx, lz) in [(x0, z0), (x1 - l, z0), (x0, z1 - l), (x1 - l, z1 - l)] {
        parts.push(crate::scene::Part { min: [lx, 0.0, lz], max: [lx + l, 0.42, lz + l], shape: B });
    }
    b.add(C::Chair, parts);
}

fn table_with_chairs(b: &mut RoomBuilder<'_>, category: Category, w: f32, d: f32, h: f32, kind: K, chairs: usize) {
    let Some(r) = b.free_slot(w, d, 0.75) else {
        chair_against_wall(b);
        return;
    };
    table(b, category, r, h, kind);
    let s = 0.44;
    let (cx, cz) = r.center();
    let spots = [
        (Rect::new(cx - s / 2.0, r.z0 - s + 0.08, cx + s / 2.0, r.z0 + 0.08), Side::South),
        (Rect::new(cx - s / 2.0, r.z1 - 0.08, cx + s / 2.0, r.z1 + s - 0.08), Side::North),
        (Rect::new(r.x0 - s + 0.08, cz - s / 2.0, r.x0 + 0.08, cz + s / 2.0), Side::West),
        (Rect::new(r.x1 - 0.08, cz - s / 2.0, r.x1 + s - 0.08, cz + s / 2.0), Side::East),
    ];
    let mut placed = 0;
    for (spot, back) in spots {
        if placed == chairs {
            break;
        }
        // A tucked chair overlaps its own table's edge, so test it against everything else.
        let free = spot.inside(&b.rect)
            && !b.blocked.iter().filter(|x| **x != r).any(|x| x.expand(0.02).overlaps(&spot))
            && !b.keep_clear.iter().any(|k| k.overlaps(&spot));
        if free {
            chair_at(b, spot, back);
            placed += 1;
        }
    }
    if placed == 0 {
        chair_against_wall(b);
    }
}

fn chair_against_wall(b: &mut RoomBuilder<'_>) {
    if let Some((f, side, _)) = b.wall_slot(&Side::ALL, 0.44, 0.44, 0.4) {
        let r = f.rect(0.0, 0.0, 0.44, 0.44);
        chair_at(b, r, side);
    }
}

fn desk_with_chair(b: &mut RoomBuilder<'_>) {
    let w = 1.2;
    if let Some((f, side, fp)) = b.wall_slot(&Side::ALL, w, 0.6, 0.7) {
        b.blocked.push(fp);
        b.add(
            C::Desk,
            vec![
                f.part(0.0, w, 0.71, 0.75, 0.0, 0.6, B),
                f.part(0.0, 0.04, 0.0, 0.71, 0.0, 0.6, B),
                f.part(w - 0.4, w, 0.0, 0.71, 0.0, 0.6, B),
            ],
        );
        b.add_surface(f.rect(0.02, 0.02, w - 0.02, 0.58), 0.75, K::Desk);
        let r = f.rect(0.3, 0.5, 0.74, 0.94);
        if b.is_free(&r, 0.01) {
            chair_at(b, r, side_opposite(side));
        }
    }
}

fn side_opposite(s: Side) -> Side {
    // The chair faces the desk, so its back is on the side away from the wall.
    match s {
        Side::South => Side::North,
        Side::North => Side::South,
        Side::West => Side::East,
        Side::East => Side::West,
    }
}

fn floor_item(b: &mut RoomBuilder<'_>, c: Category, w: f32, d: f32, h: f32, shape: Shape) {
    if let Some((f, _, fp)) = b.wall_slot(&Side::ALL, w, d, 0.3) {
        b.blocked.push(fp);
        b.add(c, vec![f.part(0.0, w, 0.0, h, 0.02, d, shape)]);
    } else if let Some(r) = b.free_slot(w, d, 0.3) {
        b.blocked.push(r);
        b.add(c, vec![crate::scene::Part { min: [r.x0, 0.0, r.z0], max: [r.x1, h, r.z1], shape }]);
    }
}

/// A chair somewhere: at a wall if one has room, else free-standing.
fn ensure_chair(b: &mut RoomBuilder<'_>) {
    if b.has(C::Chair) {
        return;
    }
    chair_against_wall(b);
    if !b.has(C::Chair) {
        if let Some(r) = b.free_slot(0.44, 0.44, 0.35) {
            let back = Side::ALL[b.rng_usize(4)];
            chair_at(b, r, back);
        }
    }
}

fn books(b: &mut RoomBuilder<'_>, n: usize) {
    for k in 0..n {
        let upright = b.chance(0.5);
        let size = if upright { [0.05, 0.23, 0.17] } else { [0.17, 0.04, 0.23] };
        let kinds = [K::Shelf, K::LowShelf, K::CoffeeTable, K::SideTable, K::Desk, K::Dresser, K::Bed];
        if k == 0 {
            small(b, C::Book, &kinds, size, B); // the target must exist
        } else {
            b.place_small(C::Book, &kinds, size, B);
        }
    }
}

/// Places a target; if none of its usual receptacles has room, any table-like surface.
fn small(b: &mut RoomBuilder<'_>, c: Category, kinds: &[K], size: [f32; 3], shape: Shape) {
    let fallback = [K::Counter, K::Table, K::CoffeeTable, K::SideTable, K::Desk, K::Dresser, K::Shelf, K::LowShelf, K::TvStand, K::Vanity, K::Bed, K::Seat, K::FridgeTop, K::CabinetTop];
    if b.place_small(c, kinds, size, shape).is_some() || b.place_small(c, &fallback, size, shape).is_some() {
        return;
    }
    // A crowded room: add a side table to stand it on.
    let before = b.surfaces.len();
    side_table(b, &Side::ALL);
    if b.surfaces.len() == before {
        if let Some(r) = b.free_slot(0.5, 0.5, 0.25) {
            table(b, C::SideTable, r, 0.6, K::SideTable);
        }
    }
    b.place_small(c, &[K::SideTable], size, shape);
}

/// Light switch by the door, paintings, windows on outer walls.
fn decor(b: &mut RoomBuilder<'_>) {
    let outer = b.outer.clone();
    if !outer.is_empty() && b.chance(0.8) {
        let w = b.range(0.8, 1.4);
        b.wall_mounted(C::Window, &outer, w, 0.9, 2.0, 0.02);
    }
    if b.chance(0.7) {
        let w = b.range(0.5, 0.9);
        b.wall_mounted(C::Painting, &Side::ALL, w, 1.35, 1.9, 0.03);
    }
}

impl RoomBuilder<'_> {
    /// Whether this room already holds an object of `c`.
    pub fn has(&self, c: Category) -> bool {
        self.objects.iter().any(|o| o.room == self.room && o.category == c)
    }

    pub fn rng_usize(&mut self, n: usize) -> usize {
        use rand::RngExt;
        self.rng.random_range(0..n)
    }
}

