//! `sagenav bench …`: throughput and latency measurements, printed as a table or JSON.

use std::time::{Duration, Instant};

use clap::{Args, Subcommand};
use domain::{Action, ObserveOptions, Simulator};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;
use sim::{SimulatorConfig, SimulatorService};

#[derive(Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub what: BenchKind,
}

#[derive(Subcommand)]
pub enum BenchKind {
    /// Simulator steps per second with a full observation per step, from one caller (a render shares its rows over `SAGENAV_RENDER_THREADS`, default the cores).
    Sim(SimBenchArgs),
    /// Scene-graph integration and retrieval latency as the graph grows to 10,000 nodes.
    SceneGraph(SceneGraphBenchArgs),
    /// How far Greedy-TSPP falls from the exact optimum on random instances.
    Tspp(TsppBenchArgs),
    /// Plan latency per backend and the LLM cache hit rate over a benchmark's episodes.
    Planner(crate::plan_cmd::PlannerBenchArgs),
    /// Policy act latency and throughput, batches of 1, 16 and 64, in process and over gRPC.
    Policy(crate::bench_policy::PolicyBenchArgs),
    /// Control-loop step latency with the planner normal, slow and down.
    Loop(crate::bench_loop::LoopBenchArgs),
    /// Imitation training throughput: trained steps per second on one learner.
    Train(crate::bench_train::TrainBenchArgs),
}

#[derive(Args)]
pub struct TsppBenchArgs {
    /// Instances per size.
    #[arg(long, default_value_t = 200)]
    pub instances: usize,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct SceneGraphBenchArgs {
    /// The room whose exploration is replayed, tile after tile.
    #[arg(long, default_value = "FloorPlan26")]
    pub scene: String,
    /// Stop once the graph holds this many nodes.
    #[arg(long, default_value_t = 10_000)]
    pub nodes: usize,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
pub struct SimBenchArgs {
    /// Scene to walk in.
    #[arg(long, default_value = "FloorPlan26")]
    pub scene: String,
    /// Seconds to measure each configuration.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: BenchArgs) -> anyhow::Result<()> {
    match a.what {
        BenchKind::Sim(s) => sim_bench(s),
        BenchKind::SceneGraph(s) => scene_graph_bench(s),
        BenchKind::Tspp(t) => tspp_bench(t),
        BenchKind::Planner(p) => crate::plan_cmd::planner_bench(p),
        BenchKind::Policy(p) => crate::bench_policy::policy_bench(p),
        BenchKind::Loop(l) => crate::bench_loop::loop_bench(l),
        BenchKind::Train(t) => crate::bench_train::train_bench(t),
    }
}

/// A deterministic random walk of movement actions (no Done).
fn walk(n: usize, seed: u64) -> Vec<Action> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| match rng.random_range(0..10) {
            0..=4 => Action::MoveAhead,
            5 | 6 => Action::RotateLeft,
            7 => Action::RotateRight,
            8 => Action::LookUp,
            _ => Action::LookDown,
        })
        .collect()
}

fn sim_bench(a: SimBenchArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().build()?;
    let budget = Duration::from_secs_f64(a.seconds);
    let mut rows = Vec::new();
    for res in [64u32, 128] {
        // Rapier's own rate on the same scene: one bare cast_ray per pixel, no shading.
        let raw = raw_cast_rate(&a.scene, res, budget)?;
        for cached in [false, true] {
            let config = SimulatorConfig { cache_capacity: if cached { 1 << 20 } else { 0 }, ..Default::default() };
            let service = SimulatorService::new(config);
            let scene = service.scenes_store().get(&a.scene)?;
            let start = crate::commands::default_pose(&scene);
            scene.visibility(); // built once per scene; not part of a step
            let options = ObserveOptions { resolution: res, frame: !cached };
            let actions = walk(4_000, 7);
            let (steps, elapsed) = rt.block_on(async {
                let s = service.open(&a.scene, start).await?;
                if cached {
                    // Warm: the measured pass revisits exactly these states.
                    for &act in &actions {
                        service.step(s, act).await?;
                        service.observe(s, options).await?;
                    }
                    service.reset(s, &a.scene, start).await?;
                }
                let t = Instant::now();
                let mut steps = 0u64;
                while t.elapsed() < budget {
                    for &act in &actions {
                        service.step(s, act).await?;
                        let obs = service.observe(s, options).await?;
                        std::hint::black_box(&obs);
                        steps += 1;
                    }
                    if cached {
                        service.reset(s, &a.scene, start).await?;
                    }
                }
                anyhow::Ok((steps, t.elapsed().as_secs_f64()))
            })?;
            let sps = steps as f64 / elapsed;
            let rays = if cached { 0.0 } else { sps * (res * res) as f64 };
            let stats = service.cache_stats();
            rows.push(json!({
                "resolution": res,
                "cached": cached,
                "render_threads": sim::render::render_threads(),
                "steps_per_sec": sps.round(),
                "rays_per_sec": rays.round(),
                "raw_cast_ray_per_sec": raw.round(),
                "cache_hit_rate": if stats.hits + stats.misses > 0 { (stats.hits as f64 / (stats.hits + stats.misses) as f64 * 1e4).round() / 1e4 } else { 0.0 },
            }));
        }
    }
    if a.json {
        println!("{}", serde_json::to_string(&rows)?);
    } else {
        println!("scene {} — one caller, each render on {} threads, a full observation (depth + segmentation + RGB) per uncached step;", a.scene, sim::render::render_threads());
        println!("cached steps return the state's features from the LRU cache (frames are never cached)\n");
        println!("| resolution | cached | steps/s | rays/s | raw cast_ray/s |");
        println!("|---|---|---|---|---|");
        for r in &rows {
            println!("| {} | {} | {} | {} | {} |", r["resolution"], r["cached"], r["steps_per_sec"], r["rays_per_sec"], r["raw_cast_ray_per_sec"]);
        }
    }
    Ok(())
}

/// Bare `cast_ray` calls per second over the camera rays of poses along the walk.
fn raw_cast_rate(scene: &str, res: u32, budget: Duration) -> anyhow::Result<f64> {
    let store = sim::SceneStore::new();
    let scene = store.get(scene)?;
    let world = &scene.world;
    let qp = world.query();
    let poses: Vec<domain::Pose> = (0..world.grid.cells.len() as u32).step_by(7).map(|c| world.grid.pose(sim::State { cell: c, yaw: (c % 8) as u8, pitch: 1 })).collect();
    let t = Instant::now();
    let mut rays = 0u64;
    let mut hits = 0u64;
    while t.elapsed() < budget {
        for p in &poses {
            let cam = sim::Camera::for_pose(p);
            for py in 0..res {
                let v = 1.0 - (py as f32 + 0.5) * 2.0 / res as f32;
                for px in 0..res {
                    let u = (px as f32 + 0.5) * 2.0 / res as f32 - 1.0;
                    let dir = (cam.forward + cam.up * v + cam.right * u).normalize();
                    if world.cast_id(&qp, cam.eye, dir, 40.0).is_some() {
                        hits += 1;
                    }
                    rays += 1;
                }
            }
        }
    }
    std::hint::black_box(hits);
    Ok(rays as f64 / t.elapsed().as_secs_f64())
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() { 0.0 } else { v[((v.len() - 1) as f64 * q).round() as usize] }
}

/// Replays one room's systematic exploration on translated copies ("tiles") of the room,
/// so the graph grows by a real room's worth of objects per tile; measures one 64×64
/// observation's perception + integration at each size, and subgraph retrieval.
fn scene_graph_bench(a: SceneGraphBenchArgs) -> anyhow::Result<()> {
    use scenegraph::{GraphConfig, NoiseConfig, Perceiver, SceneGraph, SubgraphConfig, TextEncoder};
    let enc: std::sync::Arc<dyn scenegraph::Embedder> = std::sync::Arc::new(TextEncoder::load_default()?);
    let service = SimulatorService::default();
    let scene = service.scenes_store().get(&a.scene)?;
    let states = orchestrator::explore::lattice(&scene, 2);
    let options = ObserveOptions { resolution: 64, frame: false };
    let mut obs = Vec::new();
    for s in &states {
        obs.push((scene.world.grid.pose(*s), service.observe_state(&scene, *s, options)?.0));
    }
    // Warm the embedding cache: embeddings are computed once per category or instruction,
    // never per step.
    let instructions = ["Toaster", "Fridge", "a place to sleep", "Sink", "Television"];
    for c in domain::Category::ALL {
        enc.embed(c.name())?;
    }
    for i in instructions {
        enc.embed(i)?;
    }
    let mut graph = SceneGraph::new(GraphConfig::default(), enc);
    let mut perceiver = Perceiver::new(NoiseConfig::off(), 1);
    let mut rows = Vec::new();
    let mut next_report = 0usize;
    let span = scene.world.spec.bounds.width().max(scene.world.spec.bounds.depth()) + 4.0;
    for tile in 0.. {
        let (ox, oz) = ((tile % 20) as f32 * span, (tile / 20) as f32 * span);
        let mut lat = Vec::with_capacity(obs.len());
        for (pose, f) in &obs {
            let mut p = *pose;
            p.x += ox;
            p.z += oz;
            let t = Instant::now();
            let mut dets = perceiver.detect(f, pose);
            for d in &mut dets {
                d.centroid[0] += ox;
                d.centroid[2] += oz;
                d.extent = [d.extent[0] + ox, d.extent[1] + oz, d.extent[2] + ox, d.extent[3] + oz];
            }
            let scan = domain::FloorScan {
                floor: f.scan.floor.iter().map(|q| [q[0] + ox, q[1] + oz]).collect(),
                walls: f.scan.walls.iter().map(|q| [q[0] + ox, q[1] + oz]).collect(),
            };
            graph.integrate(&p, &dets, &scan)?;
            lat.push(t.elapsed().as_secs_f64() * 1e6);
        }
        let n = graph.len();
        if n >= next_report || n >= a.nodes {
            let t = Instant::now();
            graph.refresh_rooms();
            let rooms_ms = t.elapsed().as_secs_f64() * 1e3;
            let mut sub = Vec::new();
            for target in instructions {
                let t = Instant::now();
                std::hint::black_box(graph.subgraph(target, &SubgraphConfig::default())?);
                sub.push(t.elapsed().as_secs_f64() * 1e6);
            }
            rows.push(json!({
                "nodes": n,
                "observations": obs.len(),
                "integrate_p50_us": pct(&mut lat, 0.5).round(),
                "integrate_p99_us": pct(&mut lat, 0.99).round(),
                "subgraph_p99_us": pct(&mut sub, 0.99).round(),
                "rooms_refresh_ms": (rooms_ms * 10.0).round() / 10.0,
            }));
            next_report = if next_report == 0 { 1000 } else { next_report * 3 };
        }
        if n >= a.nodes {
            break;
        }
    }
    if a.json {
        println!("{}", serde_json::to_string(&rows)?);
    } else {
        println!("scene graph, replaying {} ({} observations per tile), one thread\n", a.scene, obs.len());
        println!("| nodes | integrate p50 µs | integrate p99 µs | subgraph p99 µs | rooms refresh ms |");
        println!("|---|---|---|---|---|");
        for r in &rows {
            println!("| {} | {} | {} | {} | {} |", r["nodes"], r["integrate_p50_us"], r["integrate_p99_us"], r["subgraph_p99_us"], r["rooms_refresh_ms"]);
        }
    }
    Ok(())
}

/// Greedy-TSPP against Held–Karp on random instances: candidates uniform over an 8 m
/// square, relevance uniform in [0, 1), 8-D embeddings uniform in [−1, 1), default weights.
fn tspp_bench(a: TsppBenchArgs) -> anyhow::Result<()> {
    use planner::{exact, greedy, path_weight, Candidate, TsppConfig};
    let cfg = TsppConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut rows = Vec::new();
    for n in [3usize, 5, 8, 10, 12] {
        let (mut gaps, mut optimal, mut greedy_us, mut exact_us) = (Vec::new(), 0usize, 0.0, 0.0);
        for _ in 0..a.instances {
            let cands: Vec<Candidate> = (0..n)
                .map(|i| Candidate {
                    id: i as u64 + 1,
                    position: [rng.random_range(0.0..8.0), 0.0, rng.random_range(0.0..8.0)],
                    relevance: rng.random_range(0.0..1.0),
                    levels: [(0..8).map(|_| rng.random_range(-1.0..1.0)).collect(), vec![], vec![]],
                })
                .collect();
            let start = [4.0, 0.0, 4.0];
            let t = Instant::now();
            let g = path_weight(&cfg, start, &cands, &greedy(&cfg, start, &cands));
            greedy_us += t.elapsed().as_secs_f64() * 1e6;
            let t = Instant::now();
            let o = path_weight(&cfg, start, &cands, &exact(&cfg, start, &cands));
            exact_us += t.elapsed().as_secs_f64() * 1e6;
            // Gap in units of W; relative gaps explode when the optimum is near zero.
            gaps.push((o - g) as f64);
            if o - g < 1e-4 {
                optimal += 1;
            }
        }
        let k = a.instances as f64;
        rows.push(json!({
            "candidates": n,
            "instances": a.instances,
            "greedy_optimal_share": (optimal as f64 / k * 1e4).round() / 1e4,
            "mean_gap_w": (gaps.iter().sum::<f64>() / k * 1e4).round() / 1e4,
            "p99_gap_w": (pct(&mut gaps, 0.99) * 1e4).round() / 1e4,
            "greedy_us": (greedy_us / k * 10.0).round() / 10.0,
            "exact_us": (exact_us / k).round(),
        }));
    }
    if a.json {
        println!("{}", serde_json::to_string(&rows)?);
    } else {
        println!("| candidates | greedy optimal | mean gap (W) | p99 gap (W) | greedy µs | exact µs |");
        println!("|---|---|---|---|---|---|");
        for r in &rows {
            println!("| {} | {} | {} | {} | {} | {} |", r["candidates"], r["greedy_optimal_share"], r["mean_gap_w"], r["p99_gap_w"], r["greedy_us"], r["exact_us"]);
        }
    }
    Ok(())
}

/// What a benchmark's figures were measured with: the commit and the build profile.
pub fn build_info() -> serde_json::Value {
    serde_json::json!({ "commit": crate::commands::COMMIT, "profile": if cfg!(debug_assertions) { "dev" } else { "release" } })
}
