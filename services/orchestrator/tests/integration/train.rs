//! The imitation stage: the control loop records the expert's action at every step, an
//! expert-driven rollout (β = 1) succeeds, and DAgger's learners, training on the
//! aggregated episodes, lower the cross-entropy against the expert.

use std::sync::Arc;

use candle::Device;
use domain::{Benchmark, Split};
use orchestrator::train::{batch_gradients, dagger, episode_loss_sum, run_episode, DaggerConfig, EpisodeEnv, EpisodeRecord, Harness};
use planner::{LlmCache, Planner, PlannerConfig};
use rand::SeedableRng;
use scenegraph::Embedder;
use sim::SimulatorService;

/// The simulator, MiniLM and the heuristic planner every test here drives episodes with.
fn parts() -> (SimulatorService, Arc<dyn Embedder>, Planner) {
    let enc: Arc<dyn Embedder> = Arc::new(scenegraph::TextEncoder::load_default().unwrap());
    let planner = Planner::new(None, enc.clone(), Arc::new(LlmCache::memory()), PlannerConfig::default());
    (SimulatorService::default(), enc, planner)
}

#[test]
fn imitation_lowers_the_loss_against_the_expert() {
    let (sim, enc, planner) = parts();
    let cfg = crate::small_policy(enc.dim());
    let (net, vars) = policy::fresh(cfg, &Device::Cpu, 0).unwrap();
    let eps = orchestrator::load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, orchestrator::DEFAULT_SEED).unwrap();
    let ep = eps.iter().find(|e| e.optimal_actions >= 4 && e.optimal_actions <= 10).unwrap().clone();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut rec = EpisodeRecord { goal: Arc::from(Vec::new()), steps: Vec::new() };
    let h = Harness { sim: &sim, encoder: &enc, planner: &planner, without: Default::default(), explore: false };
    let o = run_episode(h, &net, &ep, orchestrator::train::Teacher::Oracle, 1.0, policy::StopGate::Off, &mut rng, Some(&mut rec)).unwrap();
    assert!(o.success, "the expert succeeds");
    assert_eq!(rec.steps.len() as u32, o.steps);
    assert_eq!(rec.goal.len(), enc.dim(), "the record keeps the target's embedding");
    assert_eq!(rec.steps.last().unwrap().expert, 5, "the expert's last action is Done");
    let loss = |rec: &EpisodeRecord| episode_loss_sum(&net, enc.as_ref(), rec).unwrap().to_scalar::<f32>().unwrap() / rec.steps.len() as f32;
    let before = loss(&rec);
    // β stays ≈ 1 (the expert drives); the collector waits while the learner trains 5
    // steps per step collected, so the amount of training does not depend on the clock.
    let dc = DaggerConfig { max_episodes: 12, seconds: 300.0, beta_half_life: 1e9, lr: 3e-3, batch_episodes: 1, replay: 5.0, learners: 1, validate_every: 0, teacher: orchestrator::train::Teacher::Oracle, ..DaggerConfig::default() };
    let reports = dagger(h, &net, &vars, std::slice::from_ref(&ep), std::slice::from_ref(&ep), &dc, None, |_| {}, |_| Ok(())).unwrap();
    let after = loss(&rec);
    assert_eq!(reports.len(), 1, "one report: the final validation");
    assert_eq!(reports[0].episodes, 12);
    assert!(reports[0].updates >= 12, "{:?}", reports[0]);
    assert!(after < 0.5 * before, "loss {before} → {after}");
}

/// A run stopped after a save resumes there: the episode count, β, the updates and the
/// clock go on from the saved state, the reports made before the stop are kept, and a
/// finished run's state gives back its weights without training.
#[test]
fn a_stopped_run_resumes_from_its_last_save() {
    use orchestrator::train::{clear_resume, load_resume, save_resume, RESUME_FILE};
    use std::sync::atomic::{AtomicUsize, Ordering};
    let (sim, enc, planner) = parts();
    let cfg = crate::small_policy(enc.dim());
    let h = Harness { sim: &sim, encoder: &enc, planner: &planner, without: Default::default(), explore: false };
    let all = orchestrator::load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, orchestrator::DEFAULT_SEED).unwrap();
    let eps: Vec<_> = all.iter().filter(|e| e.optimal_actions >= 4 && e.optimal_actions <= 10).take(3).cloned().collect();
    let dc = DaggerConfig { max_episodes: 6, seconds: 300.0, beta_half_life: 2.0, lr: 3e-3, batch_episodes: 1, replay: 2.0, learners: 1, validate_every: 2, teacher: orchestrator::train::Teacher::Oracle, ..DaggerConfig::default() };
    let dir = std::env::temp_dir().join(format!("sagenav-resume-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let args = serde_json::json!({ "command": "train --test" });
    let weights = |vars: &candle_nn::VarMap| -> Vec<(String, Vec<f32>)> {
        let mut w: Vec<_> = vars.data().lock().unwrap().iter().map(|(n, v)| (n.clone(), v.as_tensor().flatten_all().unwrap().to_vec1().unwrap())).collect();
        w.sort_by(|a, b| a.0.cmp(&b.0));
        w
    };

    // The first run ends at its second save, as a killed process would.
    let (net, vars) = policy::fresh(cfg.clone(), &Device::Cpu, 0).unwrap();
    let saves = AtomicUsize::new(0);
    let e = dagger(h, &net, &vars, &eps, &eps[..1], &dc, None, |_| {}, |state| {
        if saves.fetch_add(1, Ordering::Relaxed) == 1 {
            return Err(domain::ServiceError::Unavailable("killed".into()));
        }
        save_resume(&dir, &args, state)
    })
    .unwrap_err();
    assert!(e.to_string().contains("killed"), "{e}");
    let (saved_args, state) = load_resume(&dir).unwrap();
    assert_eq!(saved_args, args);
    let before = state.progress.clone();
    assert_eq!((before.episodes, before.reports.len(), before.finished), (2, 1, false));
    assert!(before.updates > 0 && before.seconds > 0.0, "{before:?}");
    assert_eq!(state.part("weights").len(), vars.all_vars().len());
    assert_eq!(state.part("m").len(), vars.all_vars().len());

    // Resumed in another process's network (other initial weights).
    let (net2, vars2) = policy::fresh(cfg.clone(), &Device::Cpu, 7).unwrap();
    let reports = dagger(h, &net2, &vars2, &eps, &eps[..1], &dc, Some(state), |_| {}, |s| save_resume(&dir, &args, s)).unwrap();
    assert_eq!(reports.iter().map(|r| r.episodes).collect::<Vec<_>>(), vec![2, 4, 6, 6], "the reports go on from episode 2");
    assert_eq!(reports[0].seconds, before.reports[0].seconds, "the report made before the stop is kept");
    assert!((reports[1].beta - 0.25).abs() < 1e-6, "β at episode 4 is 0.5^(4/2): {}", reports[1].beta);
    assert!(reports[1].seconds > before.seconds, "the clock goes on: {:?}", reports[1]);
    // The first minibatch of the refilled dataset is collected freely, then the learner
    // trains before the collector goes on.
    assert!(reports[3].updates > before.updates, "the updates go on: {:?}", reports[3]);
    let (_, end) = load_resume(&dir).unwrap();
    assert!(end.progress.finished);
    assert_eq!((end.progress.episodes, end.progress.resumed_at.clone()), (6, vec![2]));
    let tensor_files = std::fs::read_dir(&dir).unwrap().filter(|f| f.as_ref().unwrap().file_name().to_string_lossy().ends_with(".safetensors")).count();
    assert_eq!(tensor_files, 1, "older tensor files are removed");

    // A finished run's state: its (best) weights, its reports, no training, no save.
    let (net3, vars3) = policy::fresh(cfg, &Device::Cpu, 9).unwrap();
    let again = dagger(h, &net3, &vars3, &eps, &eps[..1], &dc, Some(end), |_| panic!("no report"), |_| panic!("no save")).unwrap();
    assert_eq!(again.len(), reports.len());
    assert_eq!(weights(&vars3), weights(&vars2));
    clear_resume(&dir).unwrap();
    assert!(!dir.join(RESUME_FILE).exists());
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0, "nothing of the resume state is left");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The scan teacher says what the agent can know: it turns left in place until the
/// target is in the agent's graph (a full turn at most), then follows the shortest
/// path, and ends in success. So does the waypoint teacher without H-GP, which never
/// has a waypoint to head for.
#[test]
fn the_scan_teacher_turns_until_the_target_is_in_the_graph_then_takes_the_shortest_path() {
    use domain::Action;
    use orchestrator::train::{Teacher, SCAN_TURNS};
    let (sim, enc, planner) = parts();
    let eps = orchestrator::load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, orchestrator::DEFAULT_SEED).unwrap();
    for (teacher, without) in [(Teacher::Scan, policy::Without::default()), (Teacher::Waypoint, policy::Without::parse("hgp").unwrap())] {
        let h = Harness { sim: &sim, encoder: &enc, planner: &planner, without, explore: false };
        let mut found_mid_scan = 0;
        for ep in eps.iter().filter(|e| e.optimal_actions >= 3).take(12) {
            let mut env = EpisodeEnv::new(h, ep).unwrap().with_teacher(teacher);
            let mut turns_before = 0;
            let mut found = false;
            while !env.done {
                let seen = env.observe().unwrap();
                if seen.target_seen || seen.oracle == Action::Done || turns_before >= SCAN_TURNS {
                    assert_eq!(seen.expert, seen.oracle, "{}: after the scan, the shortest path", ep.id);
                    found |= seen.target_seen && turns_before < SCAN_TURNS;
                } else {
                    assert_eq!(seen.expert, Action::RotateLeft, "{}: before the target is seen, a turn", ep.id);
                    turns_before += 1;
                }
                env.step(seen.expert);
            }
            assert!(env.success, "{}: the scan teacher reaches the target", ep.id);
            found_mid_scan += usize::from(found);
        }
        assert!(found_mid_scan > 0, "{teacher:?}: some target was found before a full turn");
    }
}

/// The waypoint teacher follows the plan the agent is given: before the target is in
/// the graph, each label is a step along a shortest path to within reach of the active
/// waypoint (a turn while there is none); after, the shortest-path expert's action.
#[test]
fn the_waypoint_teacher_heads_for_the_active_waypoint_until_the_target_is_in_the_graph() {
    use domain::Action;
    use orchestrator::navigator::WAYPOINT_REACHED_M;
    use orchestrator::train::Teacher;
    use sim::oracle::{transition, DistanceField};
    let (sim, enc, planner) = parts();
    let h = Harness { sim: &sim, encoder: &enc, planner: &planner, without: Default::default(), explore: false };
    let eps = orchestrator::load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, orchestrator::DEFAULT_SEED).unwrap();
    let (mut toward, mut waiting, mut after, mut successes, mut episodes) = (0, 0, 0, 0, 0);
    for ep in eps.iter().filter(|e| e.optimal_actions >= 6).take(12) {
        let mut env = EpisodeEnv::new(h, ep).unwrap().with_teacher(Teacher::Waypoint);
        while !env.done {
            let seen = env.observe().unwrap();
            if seen.target_seen || seen.oracle == Action::Done {
                assert_eq!(seen.expert, seen.oracle, "{}: once the target is in the graph, the shortest path", ep.id);
                after += 1;
            } else if let Some(p) = env.waypoint() {
                let world = &env.scene().world;
                let s = env.state();
                let field = DistanceField::to_point(world, p[0], p[2], WAYPOINT_REACHED_M);
                match field.distance(s) {
                    Some(d) if d > 0 => assert_eq!(field.distance(transition(world, s, seen.expert).0), Some(d - 1), "{}: {:?} heads for the waypoint", ep.id, seen.expert),
                    // Unreachable, or a plan that arrived this step starts within reach
                    // (the navigator drops it on the next step): a turn.
                    _ => assert_eq!(seen.expert, Action::RotateLeft),
                }
                toward += 1;
            } else {
                assert_eq!(seen.expert, Action::RotateLeft, "{}: no waypoint yet, a turn", ep.id);
                waiting += 1;
            }
            env.step(seen.expert);
        }
        successes += usize::from(env.success);
        episodes += 1;
    }
    assert!(toward > 0 && waiting > 0 && after > 0, "every rule was exercised: {toward} toward, {waiting} waiting, {after} after");
    assert!(successes * 4 >= episodes * 3, "the teacher succeeds on most episodes: {successes} of {episodes}");
}

/// The map teacher heads for the same waypoints over the agent's own map: on seen space
/// its labels mostly agree with the true map's, it never repeats a failed move, and it
/// succeeds as the waypoint teacher does.
#[test]
fn the_map_teacher_heads_for_the_waypoint_over_the_agents_map() {
    use domain::Action;
    use orchestrator::train::Teacher;
    let (sim, enc, planner) = parts();
    let h = Harness { sim: &sim, encoder: &enc, planner: &planner, without: Default::default(), explore: false };
    let eps = orchestrator::load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, orchestrator::DEFAULT_SEED).unwrap();
    let (mut toward, mut agree, mut successes, mut episodes) = (0, 0, 0, 0);
    for ep in eps.iter().filter(|e| e.optimal_actions >= 6).take(12) {
        let mut env = EpisodeEnv::new(h, ep).unwrap().with_teacher(Teacher::Map);
        let mut failed = std::collections::HashSet::new();
        while !env.done {
            let seen = env.observe().unwrap();
            if let Some((true_map, own_map)) = env.waypoint_labels() {
                assert_eq!(seen.expert, own_map, "{}: the map teacher labels with its own map's path", ep.id);
                toward += 1;
                agree += usize::from(true_map == own_map);
            }
            let s = env.state();
            if seen.expert == Action::MoveAhead {
                assert!(!failed.contains(&(s.cell, s.yaw)), "{}: a failed move repeated", ep.id);
            }
            env.step(seen.expert);
            if seen.expert == Action::MoveAhead && env.state() == s {
                failed.insert((s.cell, s.yaw));
            }
        }
        successes += usize::from(env.success);
        episodes += 1;
    }
    assert!(toward > 0, "the teacher headed for a waypoint");
    assert!(agree * 10 >= toward * 8, "over seen space the two maps mostly agree: {agree} of {toward}");
    assert!(successes * 4 >= episodes * 3, "the teacher succeeds on most episodes: {successes} of {episodes}");
}

/// The navigator's exploration: in RoboTHOR's apartments the plan names only groups
/// already seen, so without it a teacher that follows the agent's waypoints is sent
/// round the first room's groups. With it, reached groups are not planned again, and
/// once the plan has nothing left and the target is unseen, the waypoint is the nearest
/// frontier of the agent's map: the teacher sees more targets, and sooner.
#[test]
fn exploration_lets_the_waypoint_teacher_find_more_targets_sooner() {
    use orchestrator::train::Teacher;
    let (sim, enc, planner) = parts();
    let eps = orchestrator::load_episodes(sim.scenes_store(), Benchmark::Robothor, Split::Val, orchestrator::DEFAULT_SEED).unwrap();
    let far: Vec<_> = eps.iter().filter(|e| e.optimal_actions >= 30).take(8).collect();
    // Episodes whose target got into the graph, and the steps searched before (all of
    // an episode's where it never did).
    let run = |explore: bool| {
        let h = Harness { sim: &sim, encoder: &enc, planner: &planner, without: Default::default(), explore };
        let (mut found, mut searched) = (0, 0);
        for ep in &far {
            let mut env = EpisodeEnv::new(h, ep).unwrap().with_teacher(Teacher::Waypoint);
            let mut seen = false;
            while !env.done && !seen {
                let s = env.observe().unwrap();
                seen = s.target_seen;
                searched += usize::from(!seen);
                env.step(s.expert);
            }
            found += usize::from(seen);
        }
        (found, searched)
    };
    let (off, off_steps) = run(false);
    let (on, on_steps) = run(true);
    assert!(on > off, "with exploration the teacher sees the target in more of {} far episodes: {on} against {off}", far.len());
    assert!(on_steps < off_steps, "and searches less: {on_steps} steps against {off_steps}");
}

/// The frontiers' second rules (session 42). In these four apartments the start room's
/// only doors were seen through, so their cells were marked wall (the wall above a
/// door) as well as free: the first rules' walk never left the room, and the teacher
/// went back and forth between two frontiers beside furniture, or turned with none.
/// With the second, the walk crosses the doors and the teacher finds the target.
#[test]
fn the_frontier_walk_crosses_doors_seen_through() {
    use orchestrator::navigator::Frontiers;
    use orchestrator::train::Teacher;
    let (sim, enc, planner) = parts();
    let eps = orchestrator::load_episodes(sim.scenes_store(), Benchmark::Robothor, Split::Val, orchestrator::DEFAULT_SEED).unwrap();
    let ids = ["robothor-val-0006", "robothor-val-0007", "robothor-val-0015", "robothor-val-0111"];
    let h = Harness { sim: &sim, encoder: &enc, planner: &planner, without: Default::default(), explore: true };
    // Episodes whose target got into the graph within 150 steps.
    let found = |frontiers: Frontiers| {
        ids.iter()
            .filter(|id| {
                let ep = eps.iter().find(|e| e.id == **id).expect("a val episode");
                let mut env = EpisodeEnv::new(h, ep).unwrap().with_default_navigation().with_frontiers(frontiers).with_teacher(Teacher::Waypoint);
                while !env.done && env.t < 150 {
                    let s = env.observe().unwrap();
                    if s.target_seen {
                        return true;
                    }
                    env.step(s.expert);
                }
                false
            })
            .count()
    };
    let (v1, v2) = (found(Frontiers::V1), found(Frontiers::V2));
    assert!(v2 >= 3 && v2 > v1, "the target seen within 150 steps in {v2} of {} episodes with the second rules, {v1} with the first", ids.len());
}

#[test]
fn the_reward_pays_for_progress_and_success_and_charges_for_time() {
    let (sim, enc, planner) = parts();
    let eps = orchestrator::load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, orchestrator::DEFAULT_SEED).unwrap();
    let ep = eps.iter().find(|e| e.optimal_actions >= 4).unwrap();
    // The expert: every step pays at least the time penalty back; Done pays 5.
    let mut env = EpisodeEnv::new(Harness { sim: &sim, encoder: &enc, planner: &planner, without: Default::default(), explore: false }, ep).unwrap();
    let mut total = 0.0;
    while !env.done {
        let seen = env.observe().unwrap();
        total += env.step(seen.expert);
    }
    assert!(env.success);
    assert!(total > 5.0 - 0.01 * ep.optimal_actions as f32, "{total}");
    // Done away from the target ends the episode with the time penalty only.
    let mut env = EpisodeEnv::new(Harness { sim: &sim, encoder: &enc, planner: &planner, without: Default::default(), explore: false }, ep).unwrap();
    env.observe().unwrap();
    assert_eq!(env.step(domain::Action::Done), -0.01);
    assert!(env.done && !env.success);
    // Turning in place earns nothing but the penalty.
    let mut env = EpisodeEnv::new(Harness { sim: &sim, encoder: &enc, planner: &planner, without: Default::default(), explore: false }, ep).unwrap();
    env.observe().unwrap();
    assert!((env.step(domain::Action::RotateLeft) + 0.01).abs() < 1e-6);
}

#[test]
fn a3c_workers_update_the_shared_network() {
    let (sim, enc, planner) = parts();
    let cfg = crate::small_policy(enc.dim());
    let (net, vars) = policy::fresh(cfg, &Device::Cpu, 0).unwrap();
    let before: Vec<f32> = vars.data().lock().unwrap()["pi.weight"].as_tensor().flatten_all().unwrap().to_vec1().unwrap();
    let eps = orchestrator::load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, orchestrator::DEFAULT_SEED).unwrap();
    let h = Harness { sim: &sim, encoder: &enc, planner: &planner, without: Default::default(), explore: false };
    let a3c = orchestrator::train::A3cConfig { workers: 2, seconds: 3.0, lr: 1e-3, ..Default::default() };
    let r = orchestrator::train::a3c(h, &net, &vars, &eps[..4], &a3c, &|_| {}).unwrap();
    assert!(r.updates >= 2 && r.steps >= r.updates, "{r:?}");
    let after: Vec<f32> = vars.data().lock().unwrap()["pi.weight"].as_tensor().flatten_all().unwrap().to_vec1().unwrap();
    assert_ne!(before, after, "the shared weights moved");
    // Sampling under the navigation rules trains too.
    let ruled = orchestrator::train::A3cConfig { rules: true, ..a3c };
    let r = orchestrator::train::a3c(h, &net, &vars, &eps[..4], &ruled, &|_| {}).unwrap();
    assert!(r.updates >= 2 && r.steps >= r.updates, "{r:?}");
    let last: Vec<f32> = vars.data().lock().unwrap()["pi.weight"].as_tensor().flatten_all().unwrap().to_vec1().unwrap();
    assert_ne!(after, last, "the shared weights moved under the rules");
}

/// Truncated backpropagation through time: windows that hold the whole episode give
/// exactly the full unroll's gradient; shorter windows carry the exact state forward
/// (the same loss) but cut the gradient at their borders (a different one).
#[test]
fn windows_carry_the_state_and_cut_only_the_gradient() {
    let (sim, enc, planner) = parts();
    let cfg = crate::small_policy(enc.dim());
    let (net, vars) = policy::fresh(cfg, &Device::Cpu, 3).unwrap();
    let eps = orchestrator::load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, orchestrator::DEFAULT_SEED).unwrap();
    let ep = eps.iter().find(|e| e.optimal_actions >= 8 && e.optimal_actions <= 14).unwrap().clone();
    let h = Harness { sim: &sim, encoder: &enc, planner: &planner, without: Default::default(), explore: false };
    let mut rec = EpisodeRecord { goal: Arc::from(Vec::new()), steps: Vec::new() };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    run_episode(h, &net, &ep, orchestrator::train::Teacher::Oracle, 1.0, policy::StopGate::Off, &mut rng, Some(&mut rec)).unwrap();
    let len = rec.steps.len();
    assert!(len >= 8, "{len} steps");
    let batch = vec![Arc::new(rec)];
    let all = vars.all_vars();
    let full_loss = episode_loss_sum(&net, enc.as_ref(), &batch[0]).unwrap();
    let full = (full_loss.clone() / len as f64).unwrap().backward().unwrap();
    let grad = |g: &candle::backprop::GradStore| -> Vec<f32> { all.iter().flat_map(|v| g.get(v.as_tensor()).map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap()).unwrap_or_default()).collect() };
    let max_diff = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    let want = grad(&full);
    let (whole, whole_loss) = batch_gradients(&net, enc.as_ref(), &batch, len, &all).unwrap().unwrap();
    assert!((whole_loss - full_loss.to_scalar::<f32>().unwrap() as f64).abs() < 1e-4);
    assert_eq!(grad(&whole).len(), want.len());
    assert!(max_diff(&grad(&whole), &want) < 1e-6, "one window is the full unroll");
    let (cut, cut_loss) = batch_gradients(&net, enc.as_ref(), &batch, 3, &all).unwrap().unwrap();
    assert!((cut_loss - whole_loss).abs() < 1e-3 * whole_loss.abs().max(1.0), "the state is carried exactly: {cut_loss} vs {whole_loss}");
    let d = max_diff(&grad(&cut), &want);
    assert!(d > 1e-6, "windows of 3 cut the gradient through the LSTM ({d})");
    assert!(grad(&cut).iter().all(|g| g.is_finite()));
}

#[test]
fn each_step_sees_the_last_action_and_whether_it_moved_the_agent() {
    use domain::Action;
    use policy::LastAction;
    let (sim, enc, planner) = parts();
    let h = Harness { sim: &sim, encoder: &enc, planner: &planner, without: Default::default(), explore: false };
    let eps = orchestrator::load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, orchestrator::DEFAULT_SEED).unwrap();
    let mut blocked = 0;
    for ep in eps.iter().take(6) {
        let mut env = EpisodeEnv::new(h, ep).unwrap();
        assert_eq!(env.observe().unwrap().memory.last, LastAction::default(), "{}: nothing before the first step", ep.id);
        env.step(Action::RotateLeft);
        assert_eq!(env.observe().unwrap().memory.last, LastAction { action: Some(1), no_effect: false }, "{}: a turn changes the pose", ep.id);
        // Walk ahead until a wall stops the agent: that MoveAhead had no effect.
        for _ in 0..40 {
            let before = env.state();
            env.step(Action::MoveAhead);
            if env.done {
                break;
            }
            let seen = env.observe().unwrap();
            assert_eq!(seen.memory.last, LastAction { action: Some(0), no_effect: env.state() == before }, "{}", ep.id);
            // The agent stands in a cell of its own map that it has visited.
            let here = seen.memory.map.at(0, 0).unwrap();
            assert!(here.visits >= 1 && here.free, "{}: the agent's own cell {here:?}", ep.id);
            if env.state() == before {
                // The map now marks the cell it could not enter as blocked.
                let ahead = seen.memory.map.at(1, 0).unwrap();
                assert!(ahead.blocked, "{}: the cell ahead {ahead:?}", ep.id);
                blocked += 1;
                break;
            }
        }
    }
    assert!(blocked > 0, "some walk ended against an obstacle");
}
