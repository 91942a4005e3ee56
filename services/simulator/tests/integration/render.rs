//! Rendering is consistent: every hit pixel has a depth, an instance and that instance's
//! category; detections account for exactly the object pixels; the centre ray matches a
//! direct rapier cast.

use domain::{Category, Pose};
use sim::{render, Camera, Scene};

fn pose(scene: &Scene) -> Pose {
    let c = (scene.world.grid.cells.len() / 2) as u32;
    scene.world.grid.pose(sim::State { cell: c, yaw: 2, pitch: 1 })
}

#[test]
fn buffers_agree_pixel_by_pixel() {
    let scene = Scene::load("FloorPlan28", 0).unwrap();
    let p = pose(&scene);
    let f = render::render(&scene.world, &p, 48);
    assert_eq!((f.depth.len(), f.instance.len(), f.category.len(), f.rgb.len()), (2304, 2304, 2304, 2304 * 3));
    for k in 0..f.depth.len() {
        if f.instance[k] == 0 {
            assert!(f.depth[k].is_infinite() && f.category[k] == u16::MAX);
        } else {
            let o = scene.world.spec.object(f.instance[k]).unwrap();
            assert_eq!(f.category[k], o.category.code());
            assert!(f.depth[k] > 0.0 && f.depth[k] < 20.0);
        }
    }
    // A closed room: every ray hits something.
    assert!(f.instance.iter().all(|&i| i != 0));
}

#[test]
fn the_centre_pixel_matches_a_direct_cast() {
    let scene = Scene::load("FloorPlan210", 0).unwrap();
    let p = pose(&scene);
    // With an odd resolution the centre pixel's ray is the optical axis.
    let f = render::render(&scene.world, &p, 33);
    let cam = Camera::for_pose(&p);
    let (id, toi, _) = scene.world.cast(&scene.world.query(), None, cam.eye, cam.forward, 40.0).unwrap();
    let k = 16 * 33 + 16;
    assert_eq!(f.instance[k], id);
    assert!((f.depth[k] - toi).abs() < 1e-4);
}

#[test]
fn features_account_for_every_object_pixel() {
    let scene = Scene::load("FloorPlan311", 0).unwrap();
    let p = pose(&scene);
    let f = render::render(&scene.world, &p, 64);
    let feats = render::features(&scene.world, &f, &p, &[]);
    let object_pixels = f.instance.iter().filter(|&&i| i != 0 && !scene.world.spec.object(i).unwrap().category.is_structure()).count() as u32;
    assert_eq!(feats.detections.iter().map(|d| d.pixels).sum::<u32>(), object_pixels);
    assert_eq!(feats.cells.len(), 49);
    for c in &feats.cells {
        let total: f32 = c.coverage.iter().map(|(_, f)| f).sum();
        assert!((total - 1.0).abs() < 1e-4, "a closed room covers every cell: {total}");
    }
    for d in &feats.detections {
        // Back-projected centroids lie inside (or on) the object's bounds, up to a pixel's slop.
        let (lo, hi) = scene.world.spec.object(d.instance).unwrap().bounds();
        for k in 0..3 {
            assert!(d.centroid[k] >= lo[k] - 0.05 && d.centroid[k] <= hi[k] + 0.05, "{} axis {k}", d.category);
        }
        assert_ne!(d.category, Category::Wall);
    }
}

#[test]
fn a_frame_is_the_same_bit_for_bit_however_many_threads_render_it() {
    // A single room and a multi-room apartment (whose rays go through a room's view).
    for name in ["FloorPlan28", "FloorPlan_Val3_1"] {
        let scene = Scene::load(name, 0).unwrap();
        let cells = scene.world.grid.cells.len() as u32;
        for (i, cell) in [0, cells / 3, cells / 2, cells - 1].into_iter().enumerate() {
            let p = scene.world.grid.pose(sim::State { cell, yaw: i as u8 % 4, pitch: 1 });
            for res in [33, 64] {
                let one = render::render_on(&scene.world, &p, res, 1);
                assert!(one.instance.iter().any(|&id| id != 0), "{name} cell {cell}: the frame hits something");
                for threads in [2, 3, 7] {
                    let many = render::render_on(&scene.world, &p, res, threads);
                    let bits = |f: &domain::Frame| f.depth.iter().map(|d| d.to_bits()).collect::<Vec<_>>();
                    let what = format!("{name} cell {cell} at {res}² on {threads} threads");
                    assert_eq!(bits(&many), bits(&one), "{what}: depth");
                    assert_eq!(many.instance, one.instance, "{what}: instance");
                    assert_eq!(many.category, one.category, "{what}: category");
                    assert_eq!(many.rgb, one.rgb, "{what}: rgb");
                }
            }
        }
    }
}
