//! The reference agents bound the benchmark: the oracle scores SR = SPL = 100 (so the
//! oracles and metrics agree), random stays near the paper's Random row, and an
//! evaluation is a pure function of its inputs outside `timing`.

use domain::{Benchmark, Split};
use orchestrator::{evaluate, load_episodes, stratified_subset, EvalOptions, OracleAgent, RandomAgent, DEFAULT_SEED};
use sim::SimulatorService;

pub(crate) fn options(b: Benchmark) -> EvalOptions {
    EvalOptions { benchmark: b.to_string(), split: "test".into(), seed: DEFAULT_SEED, zero_shot: false, commit: "test".into(), episodes_version: "v1".into(), noise: "off".into(), policy: None }
}

#[tokio::test]
async fn the_oracle_is_perfect_on_both_test_sets() {
    let sim = SimulatorService::default();
    for b in [Benchmark::Ithor, Benchmark::Robothor] {
        let eps = load_episodes(sim.scenes_store(), b, Split::Test, DEFAULT_SEED).unwrap();
        let r = evaluate(&sim, &mut OracleAgent, &eps, options(b), |_, _| {}).await.unwrap();
        let all = r.to_json()["all"].clone();
        assert_eq!((all["sr"].as_f64(), all["spl"].as_f64(), all["dts"].as_f64()), (Some(100.0), Some(100.0), Some(0.0)), "{b}");
        assert_eq!(r.metrics.len(), 1000);
    }
}

#[tokio::test]
async fn random_rarely_succeeds() {
    let sim = SimulatorService::default();
    let eps = load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Test, DEFAULT_SEED).unwrap();
    let r = evaluate(&sim, &mut RandomAgent::new(DEFAULT_SEED), &eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap();
    let j = r.to_json();
    let sr = j["all"]["sr"].as_f64().unwrap();
    assert!(sr < 10.0 && sr > 0.0, "random SR {sr}");
    let [lo, hi] = [j["all"]["sr_ci95"][0].as_f64().unwrap(), j["all"]["sr_ci95"][1].as_f64().unwrap()];
    assert!(lo < sr && sr < hi && hi - lo < 5.0, "SR {sr} in [{lo}, {hi}] over 1,000 episodes");
    // Per category: every episode counted once, and the successes add up to the total's.
    let cats = j["per_category"].as_object().unwrap();
    assert!(cats.len() > 10);
    let n: u64 = cats.values().map(|c| c["episodes"].as_u64().unwrap()).sum();
    assert_eq!(n, 1000);
    let wins: f64 = cats.values().map(|c| c["sr"].as_f64().unwrap() * c["episodes"].as_f64().unwrap() / 100.0).sum();
    assert!((wins - sr * 10.0).abs() < 0.5, "{wins} vs {}", sr * 10.0);
}

#[tokio::test]
async fn two_runs_agree_outside_timing() {
    let sim = SimulatorService::default();
    let eps = stratified_subset(&load_episodes(sim.scenes_store(), Benchmark::Robothor, Split::Test, DEFAULT_SEED).unwrap(), 50);
    let mut runs = Vec::new();
    for _ in 0..2 {
        let r = evaluate(&sim, &mut RandomAgent::new(3), &eps, options(Benchmark::Robothor), |_, _| {}).await.unwrap();
        let mut j = r.to_json();
        assert!(j["timing"]["step_latency_ms"]["p99"].is_number());
        j.as_object_mut().unwrap().remove("timing");
        runs.push(j);
    }
    assert_eq!(runs[0], runs[1]);
}

/// What the tests of a learned agent share: the simulator, the text encoder, a planner
/// without an LLM, the network, and `n` stratified iTHOR val episodes.
struct Rig {
    sim: SimulatorService,
    enc: std::sync::Arc<dyn scenegraph::Embedder>,
    planner: std::sync::Arc<planner::Planner>,
    net: std::sync::Arc<policy::Policy>,
    eps: Vec<domain::Episode>,
}

impl Rig {
    /// `net` is given the text encoder's width.
    fn new(net: impl FnOnce(usize) -> std::sync::Arc<policy::Policy>, n: usize) -> Self {
        use std::sync::Arc;
        let sim = SimulatorService::default();
        let enc: Arc<dyn scenegraph::Embedder> = Arc::new(scenegraph::TextEncoder::load_default().unwrap());
        let planner = Arc::new(planner::Planner::new(None, enc.clone(), Arc::new(planner::LlmCache::memory()), planner::PlannerConfig::default()));
        let eps = stratified_subset(&load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), n);
        let net = net(enc.dim());
        Rig { sim, enc, planner, net, eps }
    }

    /// A small fresh network whose action logits carry `bias`.
    fn biased(bias: [f32; 6], n: usize) -> Self {
        let net = move |dim| {
            let (net, vm) = policy::fresh(crate::small_policy(dim), &candle::Device::Cpu, 0).unwrap();
            vm.data().lock().unwrap()["pi.bias"].set(&candle::Tensor::new(&bias, &candle::Device::Cpu).unwrap()).unwrap();
            std::sync::Arc::new(net)
        };
        Rig::new(net, n)
    }

    fn harness(&self) -> orchestrator::train::Harness<'_> {
        orchestrator::train::Harness { sim: &self.sim, encoder: &self.enc, planner: &self.planner, without: Default::default(), explore: false }
    }

    /// The evaluated agent on this network, with its defaults.
    fn agent(&self) -> orchestrator::SageNavAgent {
        orchestrator::SageNavAgent::new(self.net.clone(), self.enc.clone(), self.planner.clone(), orchestrator::Timing::default(), Default::default(), scenegraph::NoiseConfig::default_level(), false, DEFAULT_SEED)
    }
}

/// The learned agent, evaluated through the task like the reference agents, sees exactly
/// what training's control loop sees: on the same weights its episodes end as
/// `train::evaluate_policy`'s do, step for step, with the stop gate off and on.
#[tokio::test]
async fn the_sage_nav_agent_acts_as_the_training_loop_does() {
    // A network that wants to stop everywhere: Done's logit raised well above the rest.
    let rig = Rig::biased([0.0, 0.0, 0.0, 0.0, 0.0, 20.0], 4);
    let mut runs = Vec::new();
    for gate in [policy::StopGate::Off, policy::StopGate::REACH] {
        let trained = orchestrator::train::evaluate_policy(rig.harness(), &rig.net, &rig.eps, gate, DEFAULT_SEED).unwrap();
        let mut agent = rig.agent().with_stop_gate(gate);
        let r = evaluate(&rig.sim, &mut agent, &rig.eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap();
        assert_eq!(r.agent, "sage-nav");
        let got: Vec<(u32, bool)> = r.metrics.iter().map(|m| (m.steps, m.success)).collect();
        let want: Vec<(u32, bool)> = trained.iter().map(|o| (o.steps, o.success)).collect();
        assert_eq!(got, want, "{gate:?}");
        runs.push((got, agent.vetoed_dones()));
    }
    let ((off, off_vetoed), (gated, gated_vetoed)) = (&runs[0], &runs[1]);
    assert_eq!(*off_vetoed, 0, "the gate off refuses nothing");
    assert!(off.iter().all(|&(steps, _)| steps == 1), "ungated, this network stops at once: {off:?}");
    assert!(*gated_vetoed > 0, "the gate refused its unbacked Done");
    assert!(gated.iter().any(|&(steps, _)| steps > 1), "the agent took more than one step somewhere");
}

/// `train --dagger-rules`: imitation's rollouts under [`Rollout::Evaluation`] end every
/// episode as the evaluated agent does with its default navigation and no escape, step
/// for step. The network prefers turning left everywhere, so the turn cap and the held
/// turns decide its moves; through the stop gate alone it ends the episodes otherwise.
#[tokio::test]
async fn dagger_rollouts_under_the_rules_act_as_the_evaluated_agent_does() {
    use orchestrator::train::{evaluate_policy_as, Rollout};
    let rig = Rig::biased([0.0, 3.0, 0.0, 0.0, 0.0, 0.0], 3);
    let ruled = evaluate_policy_as(rig.harness(), &rig.net, &rig.eps, Rollout::Evaluation, DEFAULT_SEED).unwrap();
    let gated = evaluate_policy_as(rig.harness(), &rig.net, &rig.eps, Rollout::Gate(policy::StopGate::REACH), DEFAULT_SEED).unwrap();
    let mut agent = rig.agent().with_default_navigation().with_escape(0);
    let r = evaluate(&rig.sim, &mut agent, &rig.eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap();
    let got: Vec<(u32, bool)> = r.metrics.iter().map(|m| (m.steps, m.success)).collect();
    let want: Vec<(u32, bool)> = ruled.iter().map(|o| (o.steps, o.success)).collect();
    assert_eq!(got, want);
    assert!(agent.capped_turns() > 0, "the turn cap decided some of the moves");
    let bare: Vec<(u32, bool)> = gated.iter().map(|o| (o.steps, o.success)).collect();
    assert_ne!(bare, want, "through the stop gate alone the episodes end otherwise");
}

/// `train --dagger-rules` gives waypoints up as evaluation does: with the shipped iTHOR
/// weights, whose actions follow the waypoint they are given, the ruled rollouts end as
/// the evaluated agent's episodes do, and otherwise than an agent that never gives a
/// waypoint up (so these episodes reach the give-up).
#[tokio::test]
async fn dagger_rollouts_under_the_rules_give_waypoints_up_as_the_evaluated_agent_does() {
    use orchestrator::train::{evaluate_policy_as, Rollout};
    let rig = Rig::new(|_| crate::shipped_ithor_policy(), 20);
    let ruled = evaluate_policy_as(rig.harness(), &rig.net, &rig.eps, Rollout::Evaluation, DEFAULT_SEED).unwrap();
    let want: Vec<(u32, bool)> = ruled.iter().map(|o| (o.steps, o.success)).collect();
    let run = |keep: bool| {
        let rig = &rig;
        async move {
            let mut agent = rig.agent().with_default_navigation().with_escape(0);
            if keep {
                agent = agent.with_waypoint_give_up(false).with_retry_given_up(false);
            }
            let r = evaluate(&rig.sim, &mut agent, &rig.eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap();
            r.metrics.iter().map(|m| (m.steps, m.success)).collect::<Vec<(u32, bool)>>()
        }
    };
    assert_eq!(run(false).await, want);
    assert_ne!(run(true).await, want, "never giving a waypoint up, some episode ends otherwise");
}

/// `train --val-escape N`: validation under [`Rollout::Escaping`] ends every episode as
/// `eval`'s default agent with that escape does, step for step: on a network that keeps
/// turning and on the shipped iTHOR weights, with the default escape and with one that
/// draws at every pose stood in twice. Without the escape some of the latter's episodes
/// end otherwise, so the draws decide something there.
#[tokio::test]
async fn validation_with_the_escape_ends_episodes_as_the_evaluated_agent_does() {
    use orchestrator::train::{evaluate_policy_as, Outcome, Rollout};
    let ends = |o: Vec<Outcome>| o.iter().map(|o| (o.steps, o.success)).collect::<Vec<(u32, bool)>>();
    for (shipped, rig) in [(false, Rig::biased([0.0, 3.0, 0.0, 0.0, 0.0, 0.0], 3)), (true, Rig::new(|_| crate::shipped_ithor_policy(), 20))] {
        let greedy = ends(evaluate_policy_as(rig.harness(), &rig.net, &rig.eps, Rollout::Evaluation, 4).unwrap());
        for after in [1, orchestrator::DEFAULT_ESCAPE_AFTER] {
            let validated = ends(evaluate_policy_as(rig.harness(), &rig.net, &rig.eps, Rollout::Escaping { after, seed: DEFAULT_SEED }, 4).unwrap());
            let mut agent = rig.agent().with_default_navigation().with_escape(after);
            let r = evaluate(&rig.sim, &mut agent, &rig.eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap();
            let evaluated: Vec<(u32, bool)> = r.metrics.iter().map(|m| (m.steps, m.success)).collect();
            assert_eq!(validated, evaluated, "escape after {after}");
            if shipped && after == 1 {
                assert_ne!(greedy, evaluated, "without the escape some episode ends otherwise");
            }
        }
    }
}

/// `with_escape`: a greedy network that prefers turning left everywhere never leaves its
/// cell. With the escape, its actions at poses it has stood in before are drawn from the
/// same probabilities, which moves it; and the draws are seeded, so a second run of the
/// same episodes ends exactly as the first.
#[tokio::test]
async fn the_escape_breaks_a_greedy_cycle_and_stays_deterministic() {
    // RotateLeft about 0.8 likely everywhere: the greedy choice, but not the only draw.
    let rig = Rig::biased([0.0, 3.0, 0.0, 0.0, 0.0, 0.0], 3);
    let run = |after: u32| {
        let rig = &rig;
        async move {
            let mut agent = rig.agent().with_stop_gate(policy::StopGate::REACH).with_escape(after);
            evaluate(&rig.sim, &mut agent, &rig.eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap().metrics
        }
    };
    let greedy = run(0).await;
    for (m, ep) in greedy.iter().zip(rig.eps.iter()) {
        assert_eq!((m.path_m, m.steps), (0.0, ep.t_max), "greedy, it turns in place until the clock runs out: {m:?}");
    }
    let escaped = run(1).await;
    assert!(escaped.iter().any(|m| m.path_m > 0.0), "the draws at revisited poses moved it somewhere: {escaped:?}");
    assert_eq!(escaped, run(1).await, "seeded draws: the same episodes end the same way");
}

/// Runs `agent` through each episode's task and returns what it did: the actions and the
/// pose before each of them, then the final one.
async fn trajectories(sim: &SimulatorService, agent: &mut impl orchestrator::Agent, eps: &[domain::Episode]) -> Vec<(Vec<domain::Action>, Vec<domain::Pose>)> {
    let mut out = Vec::new();
    for ep in eps {
        agent.reset(ep);
        let mut task = orchestrator::Task::start(sim, ep.clone()).await.unwrap();
        while !task.is_over() {
            let a = agent.act(sim, task.session(), ep).await.unwrap();
            task.step(a).await.unwrap();
        }
        let (_, actions, poses) = task.finish().await.unwrap();
        out.push((actions, poses));
    }
    out
}

/// The shipped iTHOR checkpoint, greedy, repeats a MoveAhead that just failed and turns
/// straight back after a turn. With the blocked-move memory and held turns it does
/// neither, on the same episodes.
#[tokio::test]
async fn the_agent_neither_repeats_a_failed_move_nor_undoes_a_turn() {
    use domain::Action;
    use std::sync::Arc;
    let sim = SimulatorService::default();
    let enc: Arc<dyn scenegraph::Embedder> = Arc::new(scenegraph::TextEncoder::load_default().unwrap());
    let planner = Arc::new(planner::Planner::new(None, enc.clone(), Arc::new(planner::LlmCache::memory()), planner::PlannerConfig::default()));
    let net = crate::shipped_ithor_policy();
    let eps = stratified_subset(&load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), 12);
    // (MoveAheads from a cell and heading where one had already failed, turns undone).
    let count = |on: bool| {
        let (sim, eps, net, enc, planner) = (&sim, &eps, net.clone(), enc.clone(), planner.clone());
        async move {
            let mut agent = orchestrator::SageNavAgent::new(net, enc, planner, orchestrator::Timing::default(), Default::default(), scenegraph::NoiseConfig::default_level(), false, DEFAULT_SEED)
                .with_stop_gate(policy::StopGate::REACH)
                .with_blocked_memory(on)
                .with_held_turns(on);
            let (mut repeats, mut undone) = (0, 0);
            for (actions, poses) in trajectories(sim, &mut agent, eps).await {
                let mut failed = std::collections::HashSet::new();
                for (i, a) in actions.iter().enumerate() {
                    let from = (poses[i].grid(), poses[i].yaw);
                    if *a == Action::MoveAhead {
                        repeats += failed.contains(&from) as u32;
                        if poses[i + 1] == poses[i] {
                            failed.insert(from);
                        }
                    }
                    let undo = i > 0 && matches!((actions[i - 1], *a), (Action::RotateLeft, Action::RotateRight) | (Action::RotateRight, Action::RotateLeft));
                    undone += undo as u32;
                }
            }
            (repeats, undone)
        }
    };
    let (repeats, undone) = count(false).await;
    assert!(repeats > 0 && undone > 0, "without them the greedy policy does both: {repeats} repeated failed moves, {undone} turns undone");
    assert_eq!(count(true).await, (0, 0), "with them, neither");
}

/// `with_turn_cap`: the shipped iTHOR checkpoint, greedy, sometimes turns in place past
/// every heading. Capped at 7 turns in a stay at a cell, it turns there again only at a
/// heading from which a MoveAhead has already failed.
#[tokio::test]
async fn the_turn_cap_moves_the_agent_on_after_it_has_faced_every_heading() {
    use domain::Action;
    use std::sync::Arc;
    let sim = SimulatorService::default();
    let enc: Arc<dyn scenegraph::Embedder> = Arc::new(scenegraph::TextEncoder::load_default().unwrap());
    let planner = Arc::new(planner::Planner::new(None, enc.clone(), Arc::new(planner::LlmCache::memory()), planner::PlannerConfig::default()));
    let net = crate::shipped_ithor_policy();
    let eps = stratified_subset(&load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), 16);
    const CAP: u32 = 7;
    // (turns past the cap in a stay from a heading not known to be blocked, steps the cap ruled).
    let count = |cap: u32| {
        let (sim, eps, net, enc, planner) = (&sim, &eps, net.clone(), enc.clone(), planner.clone());
        async move {
            let mut agent = orchestrator::SageNavAgent::new(net, enc, planner, orchestrator::Timing::default(), Default::default(), scenegraph::NoiseConfig::default_level(), false, DEFAULT_SEED)
                .with_default_navigation()
                .with_turn_cap(cap);
            let mut over = 0;
            for (actions, poses) in trajectories(sim, &mut agent, eps).await {
                let (mut failed, mut stay) = (std::collections::HashSet::new(), (poses[0].grid(), 0));
                for (i, a) in actions.iter().enumerate() {
                    let from = (poses[i].grid(), poses[i].yaw);
                    if stay.0 != from.0 {
                        stay = (from.0, 0);
                    }
                    if matches!(a, Action::RotateLeft | Action::RotateRight) {
                        over += (stay.1 >= CAP && !failed.contains(&from)) as u32;
                        stay.1 += 1;
                    }
                    if *a == Action::MoveAhead && poses[i + 1] == poses[i] {
                        failed.insert(from);
                    }
                }
            }
            (over, agent.capped_turns())
        }
    };
    let (over, capped) = count(0).await;
    assert!(over > 0 && capped == 0, "uncapped, the greedy policy turns on past every heading: {over} such turns");
    let (over, capped) = count(CAP).await;
    assert_eq!(over, 0, "capped, it turns past the cap only where the move ahead failed");
    assert!(capped > 0, "and the cap ruled some step");
}

/// `with_eager_stop`: the shipped iTHOR checkpoint often walks on with the target in
/// sight and within reach. Told to say Done there, the agent acts exactly as before up
/// to that step and ends the episode at it, so no episode gets longer and some end sooner.
#[tokio::test]
async fn the_eager_stop_ends_an_episode_where_the_target_is_seen_within_reach() {
    use std::sync::Arc;
    let sim = SimulatorService::default();
    let enc: Arc<dyn scenegraph::Embedder> = Arc::new(scenegraph::TextEncoder::load_default().unwrap());
    let planner = Arc::new(planner::Planner::new(None, enc.clone(), Arc::new(planner::LlmCache::memory()), planner::PlannerConfig::default()));
    let net = crate::shipped_ithor_policy();
    let eps = stratified_subset(&load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), 16);
    let run = |eager: policy::StopGate| {
        let (sim, eps, net, enc, planner) = (&sim, &eps, net.clone(), enc.clone(), planner.clone());
        async move {
            let mut agent = orchestrator::SageNavAgent::new(net, enc, planner, orchestrator::Timing::default(), Default::default(), scenegraph::NoiseConfig::default_level(), false, DEFAULT_SEED)
                .with_default_navigation()
                .with_eager_stop(eager);
            let r = evaluate(sim, &mut agent, eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap();
            let steps: Vec<Vec<Option<u32>>> = r.traces.into_iter().map(|t| t.unwrap().step_plans).collect();
            (steps, agent.eager_dones())
        }
    };
    let (plain, none) = run(policy::StopGate::Off).await;
    assert_eq!(none, 0, "off, the agent says Done only when the policy does");
    let (eager, dones) = run(policy::StopGate::REACH).await;
    let mut shorter = 0;
    for (i, (e, p)) in eager.iter().zip(&plain).enumerate() {
        assert!(e.len() <= p.len() && p[..e.len()] == e[..], "episode {i}: the same steps up to the eager Done, none after it ({} vs {})", e.len(), p.len());
        shorter += (e.len() < p.len()) as u64;
    }
    assert!(shorter > 0, "some episode ended sooner");
    assert!(shorter <= dones && dones <= eps.len() as u64, "each sooner end is an eager Done: {shorter} sooner, {dones} eager");
}
