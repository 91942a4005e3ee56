//! Egocentric rendering by ray casting through rapier's query pipeline: one ray per pixel
//! gives planar depth, instance id, category and a shaded colour; the frame is then
//! reduced to the [`Features`] consumers need (detections, a 7×7 semantic grid).

use domain::{Category, CellStats, Detection, Features, FloorScan, Frame, Pose, FEATURE_GRID};
use rapier3d::prelude::*;
use std::sync::OnceLock;

use crate::world::{Camera, World, MAX_RAY, TAN_HALF_FOV};

/// The variable that sets how many threads one render shares its rows over (default:
/// the machine's cores; 1 renders on the calling thread alone).
pub const RENDER_THREADS_VAR: &str = "SAGENAV_RENDER_THREADS";

static THREADS: OnceLock<usize> = OnceLock::new();

/// Threads a render uses: [`RENDER_THREADS_VAR`], or the machine's cores, unless
/// [`default_render_threads`] chose first.
pub fn render_threads() -> usize {
    *THREADS.get_or_init(|| {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        match std::env::var(RENDER_THREADS_VAR) {
            Err(_) => cores,
            Ok(v) => match v.trim().parse::<usize>() {
                Ok(n) if n >= 1 => n,
                _ => {
                    tracing::warn!(value = %v, cores, "{RENDER_THREADS_VAR} must be a whole number of at least 1; rendering on {cores} threads");
                    cores
                }
            },
        }
    })
}

/// Makes `n` the render threads' count unless [`RENDER_THREADS_VAR`] sets it, for a
/// process whose other threads already keep every core busy (training's collector and
/// learner). Call it before the first render; it returns the count in force.
pub fn default_render_threads(n: usize) -> usize {
    if std::env::var_os(RENDER_THREADS_VAR).is_none() {
        let _ = THREADS.set(n.max(1));
    }
    render_threads()
}

/// The threads that render the bands beyond the first (the caller renders that one).
fn helpers() -> &'static rayon::ThreadPool {
    static POOL: OnceLock<rayon::ThreadPool> = OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(render_threads().saturating_sub(1).max(1))
            .thread_name(|i| format!("sim-render-{i}"))
            .build()
            .expect("starting the render threads")
    })
}

/// Renders a `res`×`res` frame from `pose`.
///
/// The rows are dealt out to the render threads ([`render_threads`]); the caller
/// renders its share while the others render theirs. Every pixel is its own
/// ray, so the frame is the same, bit for bit, however it is cut. On this project's two
/// cores the rest of a control step leaves the second core idle while the first renders.
pub fn render(world: &World, pose: &Pose, res: u32) -> Frame {
    render_on(world, pose, res, render_threads())
}

/// [`render`] with its rows dealt out to `threads` threads (at least 1).
pub fn render_on(world: &World, pose: &Pose, res: u32, threads: usize) -> Frame {
    let (w, n) = (res as usize, (res * res) as usize);
    let mut frame = Frame {
        width: res,
        height: res,
        depth: vec![f32::INFINITY; n],
        instance: vec![0; n],
        category: vec![u16::MAX; n],
        rgb: vec![0; n * 3],
    };
    // Row `y` goes to band `y mod threads`: interleaved, the bands cost the same
    // (the floor and the furniture, below the horizon, take longer to hit than the walls).
    let threads = threads.min(w).max(1);
    let mut bands: Vec<Vec<Row<'_>>> = (0..threads).map(|_| Vec::with_capacity(w / threads + 1)).collect();
    let rows = frame.depth.chunks_mut(w).zip(frame.instance.chunks_mut(w)).zip(frame.category.chunks_mut(w)).zip(frame.rgb.chunks_mut(w * 3));
    for (y, (((depth, instance), category), rgb)) in rows.enumerate() {
        bands[y % threads].push(Row { y, depth, instance, category, rgb });
    }
    let first = bands.remove(0);
    if bands.is_empty() {
        render_band(world, pose, res, first);
    } else {
        helpers().in_place_scope(|s| {
            for b in bands {
                s.spawn(move |_| render_band(world, pose, res, b));
            }
            render_band(world, pose, res, first);
        });
    }
    frame
}

/// One row of a frame, as slices of its buffers.
struct Row<'a> {
    y: usize,
    depth: &'a mut [f32],
    instance: &'a mut [u32],
    category: &'a mut [u16],
    rgb: &'a mut [u8],
}

/// Casts one band's rays (the rows one thread renders) and shades what they hit.
fn render_band(world: &World, pose: &Pose, res: u32, rows: Vec<Row<'_>>) {
    let cam = Camera::for_pose(pose);
    let (qp, room) = (world.query(), world.room_view(pose.x, pose.z));
    let light = Vector::new(0.35, 0.85, 0.4).normalize();
    let inv = 2.0 * TAN_HALF_FOV / res as f32;
    for row in rows {
        let v = TAN_HALF_FOV - (row.y as f32 + 0.5) * inv;
        let ray_row = cam.forward + cam.up * v;
        for px in 0..row.depth.len() {
            let u = (px as f32 + 0.5) * inv - TAN_HALF_FOV;
            let dir = ray_row + cam.right * u;
            let len = dir.length();
            let dir = dir / len;
            let Some((id, toi, normal)) = world.cast(&qp, room.as_ref(), cam.eye, dir, MAX_RAY) else {
                continue;
            };
            let Some(obj) = world.spec.object(id) else { continue };
            // `dir` has unit length and forward·dir_raw = 1, so planar depth = toi / |dir_raw|.
            row.depth[px] = toi / len;
            row.instance[px] = id;
            row.category[px] = obj.category.code();
            let head = normal.dot(dir).abs();
            let sun = normal.dot(light).max(0.0);
            let mut shade = 0.3 + 0.45 * head + 0.3 * sun;
            if obj.category == Category::Floor {
                let p = cam.eye + dir * toi;
                if ((p.x / 0.5).floor() as i32 + (p.z / 0.5).floor() as i32) & 1 == 1 {
                    shade *= 0.93;
                }
            }
            for c in 0..3 {
                row.rgb[px * 3 + c] = (obj.color[c] as f32 * shade).clamp(0.0, 255.0) as u8;
            }
        }
    }
}

#[derive(Default, Clone, Copy)]
struct Acc {
    pixels: u32,
    bbox: [u16; 4],
    sum: [f64; 3],
    depth: f64,
    extent: [f32; 4],
}

/// Reduces a frame to features. `visible` is the state's success-test visible set.
pub fn features(world: &World, frame: &Frame, pose: &Pose, visible: &[u32]) -> Features {
    let cam = Camera::for_pose(pose);
    let res = frame.width;
    let inv = 2.0 * TAN_HALF_FOV / res as f32;
    let mut acc = vec![Acc::default(); world.spec.objects.len() + 1];
    let g = FEATURE_GRID;
    let mut cell_counts: Vec<Vec<(u16, u32)>> = vec![Vec::new(); g * g];
    let mut cell_depth = vec![(0.0f64, 0u32, f32::INFINITY); g * g];
    // Per column: farthest floor point and nearest wall point (depth, x, z).
    let mut floor_far = vec![(0.0f32, 0.0f32, 0.0f32); res as usize];
    let mut wall_near = vec![(f32::INFINITY, 0.0f32, 0.0f32); res as usize];
    let (floor, wall, door, window) = (Category::Floor.code(), Category::Wall.code(), Category::Door.code(), Category::Window.code());
    for py in 0..res {
        for px in 0..res {
            let k = (py * res + px) as usize;
            let id = frame.instance[k];
            if id == 0 {
                continue;
            }
            let depth = frame.depth[k];
            let cell = (py as usize * g / res as usize) * g + px as usize * g / res as usize;
            let code = frame.category[k];
            match cell_counts[cell].iter_mut().find(|(c, _)| *c == code) {
                Some(e) => e.1 += 1,
                None => cell_counts[cell].push((code, 1)),
            }
            let cd = &mut cell_depth[cell];
            cd.0 += depth as f64;
            cd.1 += 1;
            cd.2 = cd.2.min(depth);
            let a = &mut acc[id as usize];
            let (u, v) = ((px as f32 + 0.5) * inv - TAN_HALF_FOV, TAN_HALF_FOV - (py as f32 + 0.5) * inv);
            // Back-projection of the pixel at its planar depth.
            let p = cam.eye + (cam.forward + cam.right * u + cam.up * v) * depth;
            if code == floor && depth > floor_far[px as usize].0 {
                floor_far[px as usize] = (depth, p.x, p.z);
            } else if (code == wall || code == door || code == window) && depth < wall_near[px as usize].0 {
                wall_near[px as usize] = (depth, p.x, p.z);
            }
            if a.pixels == 0 {
                a.bbox = [px as u16, py as u16, px as u16, py as u16];
                a.extent = [p.x, p.z, p.x, p.z];
            } else {
                a.extent = [a.extent[0].min(p.x), a.extent[1].min(p.z), a.extent[2].max(p.x), a.extent[3].max(p.z)];
                a.bbox = [a.bbox[0].min(px as u16), a.bbox[1].min(py as u16), a.bbox[2].max(px as u16), a.bbox[3].max(py as u16)];
            }
            a.pixels += 1;
            a.sum[0] += p.x as f64;
            a.sum[1] += p.y as f64;
            a.sum[2] += p.z as f64;
            a.depth += depth as f64;
        }
    }
    let detections = acc
        .iter()
        .enumerate()
        .filter(|(_, a)| a.pixels > 0)
        .filter_map(|(id, a)| {
            let obj = world.spec.object(id as u32)?;
            if obj.category.is_structure() {
                return None;
            }
            let n = a.pixels as f64;
            Some(Detection {
                instance: id as u32,
                category: obj.category,
                pixels: a.pixels,
                bbox: a.bbox,
                centroid: [(a.sum[0] / n) as f32, (a.sum[1] / n) as f32, (a.sum[2] / n) as f32],
                depth_mean: (a.depth / n) as f32,
                extent: a.extent,
            })
        })
        .collect();
    let cell_pixels = {
        // Pixels per cell differ by at most one row/column when res is not a multiple of 7.
        let mut counts = vec![0u32; g * g];
        for py in 0..res as usize {
            for px in 0..res as usize {
                counts[(py * g / res as usize) * g + px * g / res as usize] += 1;
            }
        }
        counts
    };
    let cells = (0..g * g)
        .map(|c| {
            let mut cov: Vec<(Category, f32)> = cell_counts[c]
                .iter()
                .filter_map(|&(code, n)| Some((Category::from_code(code)?, n as f32 / cell_pixels[c].max(1) as f32)))
                .collect();
            cov.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            let (sum, n, min) = cell_depth[c];
            CellStats {
                coverage: cov,
                depth_mean: if n > 0 { (sum / n as f64) as f32 } else { 0.0 },
                depth_min: if n > 0 { min } else { 0.0 },
            }
        })
        .collect();
    let scan = FloorScan {
        floor: floor_far.iter().filter(|f| f.0 > 0.0).map(|f| [f.1, f.2]).collect(),
        walls: wall_near.iter().filter(|w| w.0.is_finite()).map(|w| [w.1, w.2]).collect(),
    };
    Features { resolution: res, visible: visible.to_vec(), detections, cells, scan }
}
