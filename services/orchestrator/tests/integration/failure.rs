//! The four failure modes, on hand-made trajectories in a real scene, and counted in an
//! evaluation's JSON.

use domain::{Action, Benchmark, Split};
use orchestrator::failure::{classify, FailureMode, ENTRAPMENT_STEPS};
use orchestrator::{evaluate, load_episodes, RandomAgent, DEFAULT_SEED};
use sim::{SceneStore, SimulatorService, State};

use crate::eval::options;

#[test]
fn each_way_of_failing_is_told_apart() {
    let store = SceneStore::new();
    let eps = load_episodes(&store, Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap();
    let ep = &eps[0];
    let scene = store.get(&ep.scene).unwrap();
    let field = scene.field(ep.target);
    let in_view = (0..scene.world.grid.cells.len() as u32)
        .flat_map(|cell| (0..8u8).flat_map(move |yaw| (0..4u8).map(move |pitch| State { cell, yaw, pitch })))
        .find(|&s| field.distance(s) == Some(0))
        .map(|s| scene.world.grid.pose(s))
        .unwrap();
    assert!(field.distance(scene.state(&ep.start).unwrap()).unwrap() > 0, "the episode starts out of view");
    let stay = vec![ep.start; ENTRAPMENT_STEPS + 1];
    let turns = vec![Action::RotateLeft; ENTRAPMENT_STEPS];
    assert_eq!(classify(&scene, ep, &turns, &stay, true), None, "a success has no failure mode");
    let mut done = turns.clone();
    done.push(Action::Done);
    assert_eq!(classify(&scene, ep, &done, &stay, false), Some(FailureMode::PrematureTermination));
    assert_eq!(classify(&scene, ep, &turns, &stay, false), Some(FailureMode::Entrapment));
    let mut passed_it = stay.clone();
    passed_it[3] = in_view;
    assert_eq!(classify(&scene, ep, &turns, &passed_it, false), Some(FailureMode::DetectionError), "in view once, and no Done");
    let short = &stay[..5];
    assert_eq!(classify(&scene, ep, &turns[..4], short, false), Some(FailureMode::TargetOutsideView), "too short to call trapped, never in view");
}

#[tokio::test]
async fn an_evaluation_counts_every_failure_once() {
    let sim = SimulatorService::default();
    let eps = load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Test, DEFAULT_SEED).unwrap();
    let eps = &eps[..200];
    let r = evaluate(&sim, &mut RandomAgent::new(DEFAULT_SEED), eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap();
    let j = r.to_json();
    let modes = j["failure_modes"].as_object().unwrap();
    assert_eq!(modes.len(), 4);
    let counted: u64 = modes.values().map(|v| v.as_u64().unwrap()).sum();
    let failed = r.metrics.iter().filter(|m| !m.success).count() as u64;
    assert_eq!(counted, failed, "each failed episode has exactly one mode");
    assert!(r.metrics.iter().all(|m| m.success == m.failure.is_none()));
    assert!(modes["premature_termination"].as_u64().unwrap() > 0, "random says Done a sixth of the time: {modes:?}");
}
