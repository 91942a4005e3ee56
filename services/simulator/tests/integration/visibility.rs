//! The success test (DESIGN.md §3): an object is visible when it is inside the 90°
//! frustum, within 1.5 m horizontally of the agent's axis, and an unobstructed ray from
//! the camera reaches one of its sample points.

use domain::{Benchmark, Category, RoomType};
use sim::{Camera, Object, Part, Rect, Room, SceneSpec, Shape, World};

/// A 4×4 m empty room with a box (id 2) whose centre is `(x, y, z)`, and optionally a
/// wall panel (id 3) across the line of sight at z = 1.0.
fn room_with_box(x: f32, y: f32, z: f32, panel: bool) -> World {
    let floor = Object { id: 1, category: Category::Floor, room: 0, parts: vec![Part { min: [0.0, -0.05, 0.0], max: [4.0, 0.0, 4.0], shape: Shape::Cuboid }], color: [100; 3] };
    let target = Object { id: 2, category: Category::Toaster, room: 0, parts: vec![Part { min: [x - 0.1, y - 0.1, z - 0.1], max: [x + 0.1, y + 0.1, z + 0.1], shape: Shape::Cuboid }], color: [200; 3] };
    let mut objects = vec![floor, target];
    if panel {
        objects.push(Object { id: 3, category: Category::Wall, room: 0, parts: vec![Part { min: [0.0, 0.0, 0.95], max: [4.0, 2.6, 1.05], shape: Shape::Cuboid }], color: [50; 3] });
    }
    let bounds = Rect::new(0.0, 0.0, 4.0, 4.0);
    World::build(SceneSpec { name: "test".into(), benchmark: Benchmark::Ithor, bounds, rooms: vec![Room { room_type: RoomType::Kitchen, rect: bounds }], objects })
}

#[test]
fn an_object_ahead_within_range_is_visible() {
    let w = room_with_box(2.0, 1.2, 1.5, false);
    let cam = Camera::new(2.0, 0.5, 0.0, 0.0);
    assert!(w.is_visible(&w.query(), &cam, 2));
}

#[test]
fn an_object_beyond_one_and_a_half_metres_is_not_visible() {
    let w = room_with_box(2.0, 1.2, 2.1, false);
    assert!(!w.is_visible(&w.query(), &Camera::new(2.0, 0.5, 0.0, 0.0), 2), "1.6 m away");
    assert!(w.is_visible(&w.query(), &Camera::new(2.0, 0.75, 0.0, 0.0), 2), "1.35 m away");
}

#[test]
fn an_object_behind_or_beside_the_camera_is_not_visible() {
    let w = room_with_box(2.0, 1.2, 1.5, false);
    let qp = w.query();
    assert!(!w.is_visible(&qp, &Camera::new(2.0, 0.5, 180.0, 0.0), 2), "behind");
    assert!(!w.is_visible(&qp, &Camera::new(2.0, 0.5, 90.0, 0.0), 2), "90° to the side");
    assert!(w.is_visible(&qp, &Camera::new(2.0, 0.5, 45.0, 0.0), 2), "45°: the frustum's edge still holds a corner");
}

#[test]
fn an_occluder_between_camera_and_object_hides_it() {
    let w = room_with_box(2.0, 1.2, 1.5, true);
    assert!(!w.is_visible(&w.query(), &Camera::new(2.0, 0.5, 0.0, 0.0), 2));
}

#[test]
fn a_low_object_close_by_needs_look_down() {
    // 0.2 m above the floor, 0.75 m ahead: 1.3 m below the camera, outside the frustum at pitch 0.
    let w = room_with_box(2.0, 0.2, 1.25, false);
    let qp = w.query();
    assert!(!w.is_visible(&qp, &Camera::new(2.0, 0.5, 0.0, 0.0), 2));
    assert!(w.is_visible(&qp, &Camera::new(2.0, 0.5, 0.0, 60.0), 2));
}

#[test]
fn structure_never_counts_as_a_visible_object() {
    let w = room_with_box(2.0, 1.2, 1.5, true);
    assert!(!w.is_visible(&w.query(), &Camera::new(2.0, 0.5, 0.0, 0.0), 3));
}
