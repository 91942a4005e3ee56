//! Bad input gets a clear error naming the field, and leaves the session as it was.

use domain::{Action, Category, ObserveOptions, Pose, ServiceError, Simulator};
use sim::SimulatorService;

fn field_of(e: ServiceError) -> String {
    match e {
        ServiceError::InvalidArgument { field, .. } => field,
        other => panic!("expected InvalidArgument, got {other:?}"),
    }
}

async fn open_somewhere(sim: &SimulatorService, scene: &str) -> (u64, Pose) {
    let s = sim.scenes_store().get(scene).unwrap();
    let p = s.world.grid.pose(sim::State { cell: 0, yaw: 0, pitch: 1 });
    (sim.open(scene, p).await.unwrap(), p)
}

#[tokio::test]
async fn an_unknown_scene_is_not_found() {
    let sim = SimulatorService::default();
    let e = sim.open("FloorPlan999", Pose { x: 1.0, z: 1.0, yaw: 0, pitch: 0 }).await.unwrap_err();
    assert!(matches!(e, ServiceError::NotFound { kind: "scene", .. }), "{e:?}");
}

#[tokio::test]
async fn nan_and_off_grid_poses_name_their_field() {
    let sim = SimulatorService::default();
    let ok = Pose { x: 1.0, z: 1.0, yaw: 0, pitch: 0 };
    assert_eq!(field_of(sim.open("FloorPlan1", Pose { x: f32::NAN, ..ok }).await.unwrap_err()), "pose.x");
    assert_eq!(field_of(sim.open("FloorPlan1", Pose { z: 1.1, ..ok }).await.unwrap_err()), "pose.z");
    assert_eq!(field_of(sim.open("FloorPlan1", Pose { yaw: 10, ..ok }).await.unwrap_err()), "pose.yaw");
    assert_eq!(field_of(sim.open("FloorPlan1", Pose { pitch: 90, ..ok }).await.unwrap_err()), "pose.pitch");
    // Outside the room entirely.
    assert_eq!(field_of(sim.open("FloorPlan1", Pose { x: 50.0, ..ok }).await.unwrap_err()), "pose");
}

#[tokio::test]
async fn a_bad_reset_leaves_the_session_where_it_was() {
    let sim = SimulatorService::default();
    let (s, p) = open_somewhere(&sim, "FloorPlan2").await;
    assert!(sim.reset(s, "FloorPlan2", Pose { x: f32::INFINITY, ..p }).await.is_err());
    assert!(sim.reset(s, "NoSuchScene", p).await.is_err());
    let obs = sim.observe(s, ObserveOptions::default()).await.unwrap();
    assert_eq!(obs.pose, p);
}

#[tokio::test]
async fn bad_resolution_target_and_session_are_rejected() {
    let sim = SimulatorService::default();
    let (s, _) = open_somewhere(&sim, "FloorPlan3").await;
    assert_eq!(field_of(sim.observe(s, ObserveOptions { resolution: 0, frame: false }).await.unwrap_err()), "resolution");
    assert_eq!(field_of(sim.observe(s, ObserveOptions { resolution: 5000, frame: true }).await.unwrap_err()), "resolution");
    assert_eq!(field_of(sim.shortest_path(s, Category::Wall).await.unwrap_err()), "target");
    assert!(matches!(sim.step(s + 1000, Action::MoveAhead).await.unwrap_err(), ServiceError::NotFound { kind: "session", .. }));
    sim.close(s).await.unwrap();
    assert!(matches!(sim.close(s).await.unwrap_err(), ServiceError::NotFound { .. }));
}

#[test]
fn unknown_actions_and_categories_do_not_parse() {
    assert_eq!(field_of("Fly".parse::<Action>().unwrap_err()), "action");
    assert_eq!(field_of("Spaceship".parse::<Category>().unwrap_err()), "category");
}
