//! The task owns success and termination: Done ends the episode (success iff the target
//! is visible), T_max ends it as a failure, and any step afterwards is refused.

use domain::{Action, Benchmark, Episode, Split};
use orchestrator::task::Termination;
use orchestrator::{load_episodes, Task, TaskError, DEFAULT_SEED};
use sim::SimulatorService;

fn first_episode(sim: &SimulatorService) -> Episode {
    load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Test, DEFAULT_SEED).unwrap().remove(0)
}

#[tokio::test]
async fn a_step_after_done_is_refused() {
    let sim = SimulatorService::default();
    let ep = first_episode(&sim);
    let mut task = Task::start(&sim, ep).await.unwrap();
    task.step(Action::Done).await.unwrap();
    assert_eq!(task.termination(), Some(Termination::Done { success: false }), "the start is never a success state");
    let e = task.step(Action::MoveAhead).await.unwrap_err();
    assert!(matches!(e, TaskError::EpisodeOver { .. }), "{e:?}");
    assert!(e.to_string().contains("Done"));
    let (m, actions, _) = task.finish().await.unwrap();
    assert_eq!((m.success, m.steps, actions.len()), (false, 1, 1));
}

#[tokio::test]
async fn reaching_t_max_ends_the_episode_as_a_failure() {
    let sim = SimulatorService::default();
    let mut ep = first_episode(&sim);
    ep.t_max = 3;
    let mut task = Task::start(&sim, ep).await.unwrap();
    for _ in 0..3 {
        task.step(Action::RotateLeft).await.unwrap();
    }
    assert_eq!(task.termination(), Some(Termination::Timeout));
    assert!(matches!(task.step(Action::RotateLeft).await.unwrap_err(), TaskError::EpisodeOver { reason: "T_max was reached", .. }));
    let (m, _, _) = task.finish().await.unwrap();
    assert!(!m.success && m.dts > 0.0);
}

#[tokio::test]
async fn done_in_a_success_state_succeeds_with_full_spl() {
    use domain::Simulator;
    let sim = SimulatorService::default();
    let ep = first_episode(&sim);
    let mut task = Task::start(&sim, ep.clone()).await.unwrap();
    loop {
        let a = sim.shortest_path(task.session(), ep.target).await.unwrap().next_action.unwrap();
        task.step(a).await.unwrap();
        if a == Action::Done {
            break;
        }
    }
    let (m, actions, _) = task.finish().await.unwrap();
    assert!(m.success);
    assert_eq!(actions.len() as u32, ep.optimal_actions + 1);
    assert_eq!((m.spl, m.dts), (1.0, 0.0));
}
