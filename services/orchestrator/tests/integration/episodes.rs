//! The committed episode lists are exactly what the generator produces with the default
//! seed; another seed gives a fresh list over the same scenes; subsets are stratified.

use std::collections::{BTreeMap, BTreeSet};

use domain::{Benchmark, Split};
use orchestrator::episodes::{parse_episodes, stratum, to_jsonl};
use orchestrator::{generate_episodes, load_episodes, stratified_subset, DEFAULT_SEED};
use sim::SceneStore;

fn committed(b: &str, s: &str) -> String {
    let path = format!("{}/../../episodes/v1/{b}-{s}.jsonl", env!("CARGO_MANIFEST_DIR"));
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

#[test]
fn regenerating_with_the_default_seed_is_byte_identical() {
    let store = SceneStore::new();
    for (b, s) in [(Benchmark::Ithor, Split::Val), (Benchmark::Ithor, Split::Test), (Benchmark::Robothor, Split::Val), (Benchmark::Robothor, Split::Test)] {
        let eps = generate_episodes(&store, b, s, DEFAULT_SEED, |_, _| {}).unwrap();
        assert_eq!(to_jsonl(&eps), committed(b.name(), s.name()), "{b}-{s} drifted from the committed file");
    }
}

#[test]
fn list_sizes_and_balance_follow_the_protocol() {
    let ithor = parse_episodes(&committed("ithor", "test")).unwrap();
    assert_eq!(ithor.len(), 1000);
    let mut per_type = BTreeMap::new();
    for e in &ithor {
        *per_type.entry(e.room_type).or_insert(0) += 1;
        let expect = if e.room_type == domain::RoomType::LivingRoom { 200 } else { 100 };
        assert_eq!(e.t_max, expect);
        assert_eq!(e.unseen, e.target.is_zero_shot_unseen());
        assert!(e.optimal_actions > 0, "no episode starts already done");
    }
    assert!(per_type.values().all(|&n| n == 250), "{per_type:?}");
    let robothor = parse_episodes(&committed("robothor", "test")).unwrap();
    assert_eq!(robothor.len(), 1000);
    let scenes: BTreeSet<&str> = robothor.iter().map(|e| e.scene.as_str()).collect();
    assert_eq!(scenes.len(), 10);
    assert!(scenes.iter().all(|s| s.starts_with("FloorPlan_Val2_") || s.starts_with("FloorPlan_Val3_")));
    assert!(robothor.iter().all(|e| e.t_max == 500));
}

#[test]
fn robothor_paths_are_at_least_four_times_ithors() {
    let mean = |b, s| {
        let e = parse_episodes(&committed(b, s)).unwrap();
        e.iter().map(|e| e.optimal_actions as f64).sum::<f64>() / e.len() as f64
    };
    let ratio = mean("robothor", "test") / mean("ithor", "test");
    assert!(ratio >= 4.0, "RoboTHOR/iTHOR optimal path ratio {ratio:.2}");
}

#[test]
fn another_seed_gives_fresh_episodes_over_the_same_scenes() {
    let store = SceneStore::new();
    let a = load_episodes(&store, Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap();
    let b = load_episodes(&store, Benchmark::Ithor, Split::Val, 7).unwrap();
    assert_eq!(a.len(), b.len());
    let sa: BTreeSet<&str> = a.iter().map(|e| e.scene.as_str()).collect();
    let sb: BTreeSet<&str> = b.iter().map(|e| e.scene.as_str()).collect();
    assert_eq!(sa, sb);
    let same = a.iter().zip(&b).filter(|(x, y)| x.start == y.start && x.target == y.target).count();
    assert!(same < a.len() / 10, "{same} of {} episodes unchanged", a.len());
}

#[test]
fn generated_apartments_give_robothor_episodes_outside_every_split() {
    let store = SceneStore::new();
    let eps = orchestrator::episodes::generated_episodes(&store, 1..=3, 5, 5, |_, _| {}).unwrap();
    assert_eq!(eps.len(), 15);
    assert_eq!(eps, orchestrator::episodes::generated_episodes(&store, 1..=3, 5, 5, |_, _| {}).unwrap(), "deterministic");
    let scenes: BTreeSet<&str> = eps.iter().map(|e| e.scene.as_str()).collect();
    assert_eq!(scenes, BTreeSet::from(["FloorPlan_Gen1", "FloorPlan_Gen2", "FloorPlan_Gen3"]));
    assert_eq!(eps[0].id, "robothor-gen-0000");
    let later = orchestrator::episodes::generated_episodes(&store, 3..=4, 5, 5, |_, _| {}).unwrap();
    let key = |e: &domain::Episode| (e.scene.clone(), e.start, e.target);
    assert_eq!(later[..5].iter().map(key).collect::<Vec<_>>(), eps[10..].iter().map(key).collect::<Vec<_>>(), "an apartment's episodes do not depend on the range it is drawn in");
    // Drawn as RoboTHOR's are: 500 steps, mostly far from the target (an apartment that
    // cannot supply such starts relaxes the distance).
    assert!(eps.iter().all(|e| e.t_max == 500 && e.optimal_actions > 0));
    let far = eps.iter().filter(|e| e.optimal_actions >= orchestrator::episodes::ROBOTHOR_MIN_ACTIONS).count();
    assert!(far * 2 >= eps.len(), "{far} of {} start far from the target", eps.len());
    for s in [Split::Train, Split::Val, Split::Test] {
        let split = load_episodes(&store, Benchmark::Robothor, s, DEFAULT_SEED).unwrap();
        assert!(split.iter().all(|e| !e.scene.starts_with(sim::GENERATED_PREFIX)), "{s} holds a generated apartment");
    }
}

#[test]
fn stratified_subsets_are_equal_per_stratum_and_deterministic() {
    let eps = parse_episodes(&committed("robothor", "test")).unwrap();
    let sub = stratified_subset(&eps, 25);
    assert_eq!(sub, stratified_subset(&eps, 25));
    assert_eq!(sub.len(), 25);
    let mut counts = BTreeMap::new();
    for e in &sub {
        *counts.entry(stratum(e)).or_insert(0) += 1;
    }
    // 25 over 10 apartments: five get 3, five get 2.
    let mut v: Vec<i32> = counts.values().copied().collect();
    v.sort();
    assert_eq!(v, [2, 2, 2, 2, 2, 3, 3, 3, 3, 3]);
    let ithor = parse_episodes(&committed("ithor", "test")).unwrap();
    let sub = stratified_subset(&ithor, 40);
    for t in domain::RoomType::ALL {
        assert_eq!(sub.iter().filter(|e| e.room_type == t).count(), 10);
    }
    // Each room type's share is spread over its scenes, not taken from its first one.
    let scenes = |sub: &[domain::Episode], t: domain::RoomType| sub.iter().filter(|e| e.room_type == t).map(|e| e.scene.clone()).collect::<BTreeSet<_>>().len();
    let all = ithor.iter().map(|e| e.scene.clone()).collect::<BTreeSet<_>>().len();
    for t in domain::RoomType::ALL {
        assert_eq!(scenes(&sub, t), all / 4, "{t:?}");
    }
    let small = stratified_subset(&ithor, 8);
    for t in domain::RoomType::ALL {
        assert_eq!(scenes(&small, t), 2, "{t:?}");
    }
}
