//! Fixed, seeded episode lists per benchmark and split (DESIGN.md §3). The default seed's
//! lists for val and test are committed under `episodes/v1/` and embedded in the binary;
//! `generate_episodes` reproduces them byte for byte, and another seed gives a fresh list
//! over the same scenes.

use std::collections::HashSet;

use domain::{Benchmark, Category, Episode, Pose, RoomType, ServiceError, Split};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim::oracle::largest_component;
use sim::{split_scenes, Scene, SceneStore, State};

/// Version of the committed episode lists (the directory under `episodes/`).
pub const EPISODES_VERSION: &str = "v1";
/// Seed of the committed lists.
pub const DEFAULT_SEED: u64 = 1;

const ITHOR_VAL: &str = include_str!("../../../episodes/v1/ithor-val.jsonl");
const ITHOR_TEST: &str = include_str!("../../../episodes/v1/ithor-test.jsonl");
const ROBOTHOR_VAL: &str = include_str!("../../../episodes/v1/robothor-val.jsonl");
const ROBOTHOR_TEST: &str = include_str!("../../../episodes/v1/robothor-test.jsonl");

/// Episodes per scene: iTHOR 250 per room type spread over its scenes, RoboTHOR 100 per apartment.
fn per_scene(benchmark: Benchmark, split: Split) -> usize {
    match benchmark {
        Benchmark::Ithor => 250 / split_scenes(benchmark, split).len().div_ceil(4).max(1),
        Benchmark::Robothor => 100,
    }
}

/// RoboTHOR-like episodes start at least this many actions from the target, as
/// RoboTHOR's cross-room episodes do (DESIGN.md §3: paths ≈5.5× iTHOR's).
pub const ROBOTHOR_MIN_ACTIONS: u32 = 26;

/// T_max: 200 steps in iTHOR living rooms, 100 in other iTHOR rooms, 500 in RoboTHOR.
pub fn t_max(benchmark: Benchmark, room: RoomType) -> u32 {
    match (benchmark, room) {
        (Benchmark::Robothor, _) => 500,
        (Benchmark::Ithor, RoomType::LivingRoom) => 200,
        (Benchmark::Ithor, _) => 100,
    }
}

/// Parses a JSONL episode list.
pub fn parse_episodes(text: &str) -> Result<Vec<Episode>, ServiceError> {
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| ServiceError::invalid(format!("episodes[{i}]"), e.to_string())))
        .collect()
}

/// Serialises episodes as JSONL, one per line.
pub fn to_jsonl(episodes: &[Episode]) -> String {
    let mut s = String::new();
    for e in episodes {
        s.push_str(&serde_json::to_string(e).expect("episodes serialise"));
        s.push('\n');
    }
    s
}

/// The committed list of a split, or a freshly generated one for another seed.
pub fn load_episodes(store: &SceneStore, benchmark: Benchmark, split: Split, seed: u64) -> Result<Vec<Episode>, ServiceError> {
    let committed = match (benchmark, split) {
        (Benchmark::Ithor, Split::Val) => Some(ITHOR_VAL),
        (Benchmark::Ithor, Split::Test) => Some(ITHOR_TEST),
        (Benchmark::Robothor, Split::Val) => Some(ROBOTHOR_VAL),
        (Benchmark::Robothor, Split::Test) => Some(ROBOTHOR_TEST),
        _ => None,
    };
    match committed {
        Some(text) if seed == DEFAULT_SEED && !text.trim().is_empty() => parse_episodes(text),
        _ => generate_episodes(store, benchmark, split, seed, |_, _| {}),
    }
}

/// Generates a split's episodes; `progress(done, total)` is called after each scene.
pub fn generate_episodes(
    store: &SceneStore,
    benchmark: Benchmark,
    split: Split,
    seed: u64,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<Episode>, ServiceError> {
    episodes_over(store, benchmark, &split.to_string(), &split_scenes(benchmark, split), per_scene(benchmark, split), seed, &mut progress)
}

/// Episodes over the generated apartments `FloorPlan_Gen{k}` for `k` in `apartments`
/// ([`sim::generated_apartments`]), `per_apartment` each, drawn as RoboTHOR's are and
/// numbered `robothor-gen-NNNN`. They belong to no split: training may add them, and an
/// evaluation may use those a training run did not.
pub fn generated_episodes(store: &SceneStore, apartments: std::ops::RangeInclusive<u32>, per_apartment: usize, seed: u64, mut progress: impl FnMut(usize, usize)) -> Result<Vec<Episode>, ServiceError> {
    let names: Vec<String> = sim::generated_apartments(*apartments.end()).into_iter().skip(apartments.start().saturating_sub(1) as usize).collect();
    episodes_over(store, Benchmark::Robothor, "gen", &names, per_apartment, seed, &mut progress)
}

/// `n` episodes per scene of `scenes`, ids `{benchmark}-{label}-{number}`.
fn episodes_over(store: &SceneStore, benchmark: Benchmark, label: &str, scenes: &[String], n: usize, seed: u64, progress: &mut dyn FnMut(usize, usize)) -> Result<Vec<Episode>, ServiceError> {
    let mut out = Vec::with_capacity(scenes.len() * n);
    for (k, name) in scenes.iter().enumerate() {
        let scene = store.get(name)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ sim::fnv1a(format!("{benchmark}/{label}/{name}").as_bytes()));
        for ep in scene_episodes(&scene, benchmark, n, &mut rng) {
            let id = format!("{benchmark}-{label}-{:04}", out.len());
            out.push(Episode { id, ..ep });
        }
        progress(k + 1, scenes.len());
    }
    Ok(out)
}

fn scene_episodes(scene: &Scene, benchmark: Benchmark, n: usize, rng: &mut ChaCha8Rng) -> Vec<Episode> {
    let spec = &scene.world.spec;
    let grid = &scene.world.grid;
    let component = largest_component(&scene.world);
    let in_component: HashSet<u32> = component.iter().copied().collect();
    // Targets: every category the scene's rooms call for that is present and can be seen
    // from somewhere the agent can get to.
    let mut targets: Vec<Category> = spec.rooms.iter().flat_map(|r| r.room_type.targets().iter().copied()).collect();
    targets.sort();
    targets.dedup();
    targets.retain(|&c| {
        let f = scene.field(c);
        component.iter().any(|&cell| (0..32).any(|k| f.actions[cell as usize * 32 + k] == 0))
    });
    let mut out = Vec::with_capacity(n);
    if targets.is_empty() {
        return out;
    }
    let mut attempts = 0;
    while out.len() < n && attempts < n * 400 {
        attempts += 1;
        let target = targets[rng.random_range(0..targets.len())];
        let cell = component[rng.random_range(0..component.len())];
        let yaw = rng.random_range(0..8u8);
        let pitch = if rng.random_bool(0.5) { 1 } else { 2 }; // pitch 0 or 30
        let state = State { cell, yaw, pitch };
        let field = scene.field(target);
        let Some(d) = field.distance(state) else { continue };
        if d == 0 || !in_component.contains(&cell) {
            continue;
        }
        let pose = grid.pose(state);
        let room = spec.room_at(pose.x, pose.z).unwrap_or(0);
        // RoboTHOR: start in a room without the target, far from it; a scene that cannot
        // supply enough such starts relaxes the distance in steps.
        if benchmark == Benchmark::Robothor && attempts < n * 160 {
            let min = [ROBOTHOR_MIN_ACTIONS, 20, 14, 0][attempts / (n * 40)];
            let target_here = spec.objects.iter().any(|o| o.category == target && o.room == room);
            if target_here || d < min {
                continue;
            }
        }
        let room_type = spec.rooms[room].room_type;
        out.push(Episode {
            id: String::new(),
            scene: spec.name.clone(),
            room_type,
            target,
            start: pose,
            t_max: t_max(benchmark, if benchmark == Benchmark::Ithor { spec.rooms[0].room_type } else { room_type }),
            optimal_actions: d,
            geodesic_m: field.metres[cell as usize],
            unseen: target.is_zero_shot_unseen(),
        });
    }
    out
}

/// The stratum an episode is balanced over: its room type in iTHOR, its apartment in RoboTHOR.
pub fn stratum(e: &Episode) -> String {
    if e.scene.starts_with("FloorPlan_") { e.scene.clone() } else { e.room_type.name().to_string() }
}

/// A deterministic subset of `n` episodes with an equal share per stratum (the first
/// strata take one more when `n` does not divide evenly). Within a stratum the share is
/// spread over its scenes, a scene's episodes in list order: taking a room type's first
/// episodes would take them all from its first scene (the lists run scene by scene), and
/// a validation set of four rooms says little about the other sixteen.
pub fn stratified_subset(episodes: &[Episode], n: usize) -> Vec<Episode> {
    if n >= episodes.len() {
        return episodes.to_vec();
    }
    let mut strata: Vec<String> = Vec::new();
    for e in episodes {
        let s = stratum(e);
        if !strata.contains(&s) {
            strata.push(s);
        }
    }
    let g = strata.len();
    let mut out = Vec::with_capacity(n);
    for (k, s) in strata.iter().enumerate() {
        let quota = n / g + usize::from(k < n % g);
        out.extend(spread_over_scenes(episodes.iter().filter(|e| &stratum(e) == s)).into_iter().take(quota).cloned());
    }
    // Keep the list's own order.
    let ids: HashSet<&str> = out.iter().map(|e| e.id.as_str()).collect();
    episodes.iter().filter(|e| ids.contains(e.id.as_str())).cloned().collect()
}

/// Round-robin over the scenes (in order of first appearance): each scene's first
/// episode, then each one's second, and so on.
fn spread_over_scenes<'a>(episodes: impl Iterator<Item = &'a Episode>) -> Vec<&'a Episode> {
    let mut by_scene: Vec<(&str, Vec<&'a Episode>)> = Vec::new();
    for e in episodes {
        match by_scene.iter_mut().find(|(s, _)| *s == e.scene) {
            Some((_, v)) => v.push(e),
            None => by_scene.push((e.scene.as_str(), vec![e])),
        }
    }
    let longest = by_scene.iter().map(|(_, v)| v.len()).max().unwrap_or(0);
    (0..longest).flat_map(|k| by_scene.iter().filter_map(move |(_, v)| v.get(k).copied())).collect()
}

/// One episode outside the fixed lists (`POST /api/episodes`): from `start`, or from a
/// start drawn with `seed` where the target can be reached. The errors name the field.
pub fn single_episode(scene: &Scene, target: Category, start: Option<Pose>, seed: u64) -> Result<Episode, ServiceError> {
    let spec = &scene.world.spec;
    if !spec.objects.iter().any(|o| o.category == target) {
        return Err(ServiceError::invalid("target", format!("{target} is not in {}", spec.name)));
    }
    let field = scene.field(target);
    let state = match start {
        Some(pose) => {
            let s = scene.state(&pose).map_err(|e| ServiceError::invalid("start", e.to_string()))?;
            if field.distance(s).is_none() {
                return Err(ServiceError::invalid("start", format!("no {target} can be reached from {pose}")));
            }
            s
        }
        None => {
            let component = largest_component(&scene.world);
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ sim::fnv1a(format!("{}/{target}", spec.name).as_bytes()));
            (0..4000)
                .map(|_| State { cell: component[rng.random_range(0..component.len())], yaw: rng.random_range(0..8u8), pitch: 1 })
                .find(|&s| field.distance(s).is_some_and(|d| d > 0))
                .ok_or_else(|| ServiceError::invalid("target", format!("no start in {} reaches {target}", spec.name)))?
        }
    };
    let pose = scene.world.grid.pose(state);
    let benchmark = if spec.name.starts_with("FloorPlan_") { Benchmark::Robothor } else { Benchmark::Ithor };
    let room = spec.room_at(pose.x, pose.z).unwrap_or(0);
    let room_type = spec.rooms[room].room_type;
    Ok(Episode {
        id: format!("{}-{target}-{}", spec.name, sim::fnv1a(format!("{pose}/{seed}").as_bytes()) % 1_000_000),
        scene: spec.name.clone(),
        room_type,
        target,
        start: pose,
        t_max: t_max(benchmark, if benchmark == Benchmark::Ithor { spec.rooms[0].room_type } else { room_type }),
        optimal_actions: field.distance(state).unwrap_or(0),
        geodesic_m: field.metres[state.cell as usize],
        unseen: target.is_zero_shot_unseen(),
    })
}
