//! `sagenav bench loop`: the control loop's step latency while the planner is normal,
//! made slow, or down. Plans come from a background worker (as in `up`), so the figures
//! show what planning costs the loop: with the LLM on the same two cores, that is CPU
//! contention, not waiting.
//!
//! A step is one action's cycle: perceive and act on the observation in hand, then the
//! simulator's step, which (over gRPC) brings the next observation. An episode's first
//! observation comes with its setup (`Agent::begin`, as a reset brings it), timed apart
//! in each row's `"setup"`, with the simulator session, the scene graph and the policy
//! session.
//!
//! The embedded planner's first plans are slow: each new phrase costs a calibration
//! over the 22 reference targets (about 25 s in all at the start of a run), longer than
//! a whole condition. Unwarmed, the normal planner spends every condition on its first
//! plan and none arrives. So by default the backend is warmed first, untimed: the same
//! episodes are played once with plans computed in line, which leaves the backend's
//! calibration warm. Every timed condition still starts with its planner's cache
//! empty, so plans are asked of the backend and arrive while the loop runs.
//!
//! The conditions are interleaved: the episodes are split into `--rounds` parts, and
//! each round plays its part under all six conditions (three planners, two
//! transports) in a rotated order, each condition keeping its agent, planner and
//! simulator from round to round. Run one after another, a condition's p99 moved by as
//! much between two runs as the conditions differed within one (session 30), because
//! the host's speed drifts over minutes. Between parts the bench waits, untimed, for
//! the condition's planning thread to finish or drop what it was asked.

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use domain::{Benchmark, Split};
use orchestrator::planning::{Down, Slow};
use orchestrator::remote::{GraphServer, RemotePlanner, RemotePolicy};
use orchestrator::{evaluate, EvalOptions, PlanSource, PlanWorker, PolicyHandle, SageNavAgent, Timing};
use scenegraph::{Embedder, NoiseConfig, TextEncoder};
use serde_json::json;

#[derive(Args)]
pub struct LoopBenchArgs {
    /// Validation episodes run per planner condition (a stratified subset).
    #[arg(long, default_value_t = 40)]
    pub episodes: usize,
    /// How long the slow planner takes per plan, milliseconds.
    #[arg(long, default_value_t = 2000)]
    pub slow_ms: u64,
    /// Checkpoint directory (default: the full iTHOR model; an error if it is absent).
    #[arg(long)]
    pub checkpoint: Option<std::path::PathBuf>,
    /// Play the episodes once, untimed and with plans computed in line, before the
    /// timed conditions, so that the backend's calibration is warm (module doc).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub warm: bool,
    /// Parts the episodes are split into; each round plays one part under every
    /// condition, in a rotated order (module doc).
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// What the policy's products read: f16 weights, as a loaded checkpoint runs, or
    /// the same values in f32 (`bench policy --weights`).
    #[arg(long, value_enum, default_value_t = crate::bench_policy::Weights::F16)]
    pub weights: crate::bench_policy::Weights,
    #[command(flatten)]
    pub planner: crate::plan_cmd::BackendArgs,
    /// Also write every timed step to this CSV file, one row per step of every
    /// condition: `transport,planner,episode,step,total_ms,observe_ms,perceive_ms,act_ms,simulate_ms`,
    /// to see which steps make the p99.
    #[arg(long, value_name = "FILE")]
    pub steps: Option<std::path::PathBuf>,
    #[arg(long)]
    pub json: bool,
}

/// The planner conditions, in the order they run.
const CONDITIONS: [&str; 3] = ["normal", "slow", "down"];

pub fn loop_bench(a: LoopBenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.rounds >= 1, "--rounds must be at least 1 (got 0)");
    let (net, weights) = crate::bench_policy::load_or_fresh(a.checkpoint.as_deref(), a.weights, false)?;
    let net = Arc::new(net);
    let sim = sim::SimulatorService::default();
    let enc: Arc<dyn Embedder> = Arc::new(TextEncoder::load_warm().context("loading MiniLM (run `sagenav models fetch`)")?);
    // Each condition plans with a planner of its own, so every one starts with the LLM
    // cache empty (unless --llm-cache names a file); the model is loaded once.
    let backend = a.planner.backend()?;
    let fresh_planner = || -> anyhow::Result<Arc<planner::Planner>> { Ok(Arc::new(planner::Planner::new(backend.clone(), enc.clone(), a.planner.cache()?, planner::PlannerConfig::default()))) };
    let inproc_agent = |planner: Arc<planner::Planner>, timing: Timing| SageNavAgent::new(net.clone(), enc.clone(), planner, timing, net.config.without, NoiseConfig::default_level(), false, orchestrator::DEFAULT_SEED).with_default_navigation().with_exploration(net.config.explore);
    let eps = orchestrator::stratified_subset(&orchestrator::load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, orchestrator::DEFAULT_SEED)?, a.episodes);
    anyhow::ensure!(a.rounds <= eps.len(), "--rounds {} is more than the {} episodes", a.rounds, eps.len());
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let warm_s = if a.warm {
        eprintln!("bench loop: warming the planner on {} episodes (untimed, plans in line)", eps.len());
        let t = std::time::Instant::now();
        let mut agent = inproc_agent(fresh_planner()?, Timing::default());
        rt.block_on(evaluate(&sim::SimulatorService::default(), &mut agent, &eps, eval_options(), |_, _| {}))?;
        Some((t.elapsed().as_secs_f64() * 10.0).round() / 10.0)
    } else {
        None
    };
    // Every condition has a simulator of its own, so each renders its observations
    // cold: one shared would have served the later conditions from the first one's
    // render cache (in session 24's runs, observe took 0.72 ms at p50 in the first
    // condition and 0.004 ms in the others).
    let mut conditions = Vec::new();
    // In process: every part a library call; plans from a worker thread.
    for planner_name in CONDITIONS {
        let planner = fresh_planner()?;
        let source: Arc<dyn PlanSource> = match planner_name {
            "normal" => planner.clone(),
            "slow" => Arc::new(Slow(planner.clone(), Duration::from_millis(a.slow_ms))),
            _ => Arc::new(Down),
        };
        let worker = PlanWorker::spawn(source);
        let agent = inproc_agent(planner, Timing::Async(worker.clone())).with_stage_times();
        conditions.push(Condition::new("inproc", planner_name, Box::new(sim::SimulatorService::default()), agent, worker));
    }
    // Over loopback gRPC: the simulator, the scene graph (with perception), the planner
    // and the policy each behind its own server, on a runtime of their own.
    let servers = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let serve_on = |what: &'static str| -> anyhow::Result<(tokio::net::TcpListener, String)> {
        let l = servers.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).with_context(|| format!("binding the {what} server"))?;
        let addr = format!("http://{}", l.local_addr()?);
        Ok((l, addr))
    };
    let until = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|v| *v).await;
    };
    let (l, graph_addr) = serve_on("scene graph")?;
    let graphs = Arc::new(scenegraph::GraphService::new(enc.clone(), scenegraph::GraphConfig::default()));
    servers.spawn(scenegraph::grpc::serve(l, graphs, scenegraph::GraphConfig::default().min_observations, until(stopped.clone())));
    let (l, policy_addr) = serve_on("policy")?;
    servers.spawn(policy::grpc::serve(l, policy::grpc::PolicyGrpc::new(net.clone(), String::new(), Duration::from_secs(600)), until(stopped.clone())));
    let deadline = Duration::from_secs(30);
    for planner_name in CONDITIONS {
        // A simulator server of its own (cold renders, as above), and a planner server
        // of its own with an empty cache; down's address has nothing behind it.
        let (l, sim_addr) = serve_on("simulator")?;
        servers.spawn(sim::grpc::serve(l, Arc::new(sim::SimulatorService::default()), until(stopped.clone())));
        let planner = fresh_planner()?;
        let planner_addr = if planner_name == "down" {
            format!("http://{}", std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?)
        } else {
            let (l, addr) = serve_on("planner")?;
            servers.spawn(planner::grpc::serve(l, planner.clone(), until(stopped.clone())));
            addr
        };
        let remote_sim = rt.block_on(sim::grpc::SimulatorClient::connect(&sim_addr, deadline))?;
        let remote = RemotePlanner::connect(&planner_addr, deadline)?;
        let source: Arc<dyn PlanSource> = if planner_name == "slow" { Arc::new(Slow(remote, Duration::from_millis(a.slow_ms))) } else { Arc::new(remote) };
        let worker = PlanWorker::spawn(source);
        let agent = SageNavAgent::with_policy(PolicyHandle::Remote(RemotePolicy::new(&policy_addr, deadline)), enc.clone(), planner, Timing::Async(worker.clone()), net.config.without, NoiseConfig::default_level(), false, orchestrator::DEFAULT_SEED)
            .with_default_navigation()
            .with_exploration(net.config.explore)
            .with_graph_server(GraphServer::new(&graph_addr, deadline))
            .with_stage_times();
        conditions.push(Condition::new("grpc", planner_name, Box::new(remote_sim), agent, worker));
    }
    // The episodes in `rounds` interleaved parts. Each round plays its part under every
    // condition, so that a drift of the host's speed over the run falls on all of them
    // alike rather than on whichever ran last; the order rotates from round to round.
    let parts: Vec<Vec<domain::Episode>> = (0..a.rounds).map(|r| eps.iter().skip(r).step_by(a.rounds).cloned().collect()).collect();
    for (r, part) in parts.iter().enumerate() {
        for i in round_order(r, CONDITIONS.len()) {
            let c = &mut conditions[i];
            eprintln!("bench loop: round {}/{}, {}, planner {}, {} episodes", r + 1, a.rounds, c.transport, c.planner, part.len());
            c.play(&rt, part)?;
        }
    }
    let rows = conditions.iter().map(Condition::summary).collect::<anyhow::Result<Vec<_>>>()?;
    if let Some(path) = &a.steps {
        let mut out = String::from("transport,planner,episode,step,total_ms,observe_ms,perceive_ms,act_ms,simulate_ms\n");
        for c in &conditions {
            c.write_steps(&mut out)?;
        }
        std::fs::write(path, out).with_context(|| format!("writing --steps {}", path.display()))?;
        eprintln!("bench loop: wrote every timed step to {}", path.display());
    }
    let _ = stop.send(true);
    let setup = json!({ "weights": weights, "backend": a.planner.backend, "episodes": eps.len(), "rounds": a.rounds, "stop_gate": policy::StopGate::REACH.tag(), "eager_stop": orchestrator::DEFAULT_EAGER_STOP.tag(), "turn_cap": orchestrator::DEFAULT_TURN_CAP, "give_up_waypoints": orchestrator::DEFAULT_WAYPOINT_GIVE_UP, "retry_given_up": orchestrator::DEFAULT_RETRY_GIVEN_UP, "slow_ms": a.slow_ms, "warm_s": warm_s, "llm_threads": std::env::var("CANDLE_NUM_THREADS").unwrap_or_default(), "matmul_threads": std::env::var("RAYON_NUM_THREADS").unwrap_or_default(), "f16_products": format!("{} of {}", net.f16_products().0, net.f16_products().1), "build": crate::bench::build_info() });
    if a.json {
        println!("{}", serde_json::to_string(&json!({ "setup": setup, "results": rows }))?);
    } else {
        println!("control loop, one step = observe + perceive + act + simulate: {setup}\n");
        println!("| transport | planner | p50 ms | p99 ms | observe / perceive / act / simulate p50 ms | CPU ms per step | steps | steps with a plan | plans applied / failed | LLM calls |\n|---|---|---|---|---|---|---|---|---|---|");
        for r in &rows {
            let st = |k: &str| r["stages"][k]["p50_ms"].to_string();
            println!(
                "| {} | {} | {} | {} | {} / {} / {} / {} | {} | {} | {} | {} / {} | {} |",
                r["transport"].as_str().unwrap_or(""), r["planner"].as_str().unwrap_or(""), r["p50_ms"], r["p99_ms"], st("observe"), st("perceive"), st("act"), st("simulate"), r["cpu_ms_per_step"], r["steps"], r["steps_with_a_plan"], r["plans_applied"], r["plans_failed"], r["llm_invocations"]
            );
        }
    }
    Ok(())
}

/// The order round `r` plays the conditions in, indices into the in-process block
/// followed by the gRPC block of `per` each: the transports alternate which goes
/// first, and within each the planner conditions are rotated by `r`.
fn round_order(r: usize, per: usize) -> Vec<usize> {
    let block = |t: usize| (0..per).map(move |k| t * per + (k + r) % per);
    let (first, second) = if r % 2 == 0 { (0, 1) } else { (1, 0) };
    block(first).chain(block(second)).collect()
}

/// One planner condition on one transport: its simulator, agent and planning thread,
/// kept from round to round, and what its parts measured.
struct Condition {
    transport: &'static str,
    planner: &'static str,
    sim: Box<dyn domain::Simulator>,
    agent: SageNavAgent,
    worker: PlanWorker,
    latency_ms: Vec<f64>,
    plans: Vec<orchestrator::PlanRecord>,
    planned_steps: usize,
    setup_ms: Vec<f64>,
    /// Each timed step's episode and index in it.
    step_of: Vec<(String, u32)>,
    cpu_s: Option<f64>,
    wall_s: f64,
}

impl Condition {
    fn new(transport: &'static str, planner: &'static str, sim: Box<dyn domain::Simulator>, agent: SageNavAgent, worker: PlanWorker) -> Self {
        Condition { transport, planner, sim, agent, worker, latency_ms: Vec::new(), plans: Vec::new(), planned_steps: 0, setup_ms: Vec::new(), step_of: Vec::new(), cpu_s: Some(0.0), wall_s: 0.0 }
    }

    /// Plays `eps`, then waits (untimed) until the planning thread has finished or
    /// abandoned what it was asked, so that none of it runs in the next condition's time.
    fn play(&mut self, rt: &tokio::runtime::Runtime, eps: &[domain::Episode]) -> anyhow::Result<()> {
        let (cpu0, wall0) = (process_cpu_s(), std::time::Instant::now());
        let report = rt.block_on(evaluate(self.sim.as_ref(), &mut self.agent, eps, eval_options(), |_, _| {}))?;
        self.cpu_s = self.cpu_s.zip(process_cpu_s().zip(cpu0).map(|(b, a)| b - a)).map(|(sum, d)| sum + d);
        self.wall_s += wall0.elapsed().as_secs_f64();
        self.latency_ms.extend(&report.step_latency_ms);
        self.setup_ms.extend(&report.setup_ms);
        for m in &report.metrics {
            self.step_of.extend((0..m.steps).map(|k| (m.episode.clone(), k)));
        }
        self.plans.extend(report.traces.iter().flatten().flat_map(|t| t.plans.iter().cloned()));
        self.planned_steps += report.traces.iter().flatten().flat_map(|t| &t.step_plans).filter(|p| p.is_some()).count();
        self.worker.idle();
        Ok(())
    }

    /// Step `i`'s simulator step: what the agent's stages leave of the step's time.
    fn simulate_ms(&self, i: usize) -> f64 {
        let st = &self.agent.stage_times()[i];
        self.latency_ms[i] - st.observe_ms - st.perceive_ms - st.act_ms
    }

    /// Appends one CSV row per timed step (see `--steps`).
    fn write_steps(&self, out: &mut String) -> anyhow::Result<()> {
        use std::fmt::Write;
        let stages = self.agent.stage_times();
        anyhow::ensure!(stages.len() == self.latency_ms.len() && self.step_of.len() == self.latency_ms.len(), "{} stage records and {} step indices for {} steps", stages.len(), self.step_of.len(), self.latency_ms.len());
        for (i, (st, (episode, k))) in stages.iter().zip(&self.step_of).enumerate() {
            writeln!(out, "{},{},{episode},{k},{:.3},{:.3},{:.3},{:.3},{:.3}", self.transport, self.planner, self.latency_ms[i], st.observe_ms, st.perceive_ms, st.act_ms, self.simulate_ms(i))?;
        }
        Ok(())
    }

    /// The condition's row: step latency, where it went, and its plans.
    fn summary(&self) -> anyhow::Result<serde_json::Value> {
        // Where the steps' time went; the simulator's step is what the agent's act leaves.
        let stages = self.agent.stage_times();
        anyhow::ensure!(stages.len() == self.latency_ms.len(), "{} stage records for {} steps", stages.len(), self.latency_ms.len());
        let stage = |f: &dyn Fn(usize) -> f64| {
            let (p50, p99) = p50_p99((0..stages.len()).map(f).collect());
            json!({ "p50_ms": p50, "p99_ms": p99 })
        };
        let stage_json = json!({
            "observe": stage(&|i| stages[i].observe_ms),
            "perceive": stage(&|i| stages[i].perceive_ms),
            "act": stage(&|i| stages[i].act_ms),
            "simulate": stage(&|i| self.simulate_ms(i)),
        });
        let (p50, p99) = p50_p99(self.latency_ms.clone());
        let (setup_p50, setup_p99) = p50_p99(self.setup_ms.clone());
        let steps = self.latency_ms.len();
        Ok(json!({
            "transport": self.transport,
            "planner": self.planner,
            "p50_ms": p50,
            "p99_ms": p99,
            "steps": steps,
            "steps_with_a_plan": self.planned_steps,
            "plans_requested": self.plans.len(),
            "plans_applied": self.plans.iter().filter(|p| p.applied_at.is_some()).count(),
            "plans_failed": self.plans.iter().filter(|p| p.error.is_some()).count(),
            "llm_invocations": self.plans.iter().map(|p| p.llm_invocations).sum::<u32>(),
            "stages": stage_json,
            // Each episode's setup before its first step, apart from the steps: the
            // simulator session, the agent's graph and policy session, the first observation.
            "setup": { "p50_ms": setup_p50, "p99_ms": setup_p99, "episodes": self.setup_ms.len() },
            // The process's CPU time (every thread: loop, servers, planning) per step; the
            // host's scheduling and steal move latency far more than they move this.
            "cpu_ms_per_step": self.cpu_s.map(|c| (c * 1000.0 / steps.max(1) as f64 * 1000.0).round() / 1000.0),
            "wall_s": (self.wall_s * 100.0).round() / 100.0,
        }))
    }
}

/// The p50 and p99 of `v`, milliseconds rounded to microseconds (0 when empty).
fn p50_p99(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let r = |q| (orchestrator::eval::percentile(&v, q) * 1000.0).round() / 1000.0;
    (r(0.5), r(0.99))
}

/// The bench's episodes are iTHOR val's, with default noise.
fn eval_options() -> EvalOptions {
    EvalOptions {
        benchmark: "ithor".into(),
        split: "val".into(),
        seed: orchestrator::DEFAULT_SEED,
        zero_shot: false,
        commit: String::new(),
        episodes_version: orchestrator::EPISODES_VERSION.into(),
        noise: "default".into(),
        policy: None,
    }
}

/// User plus system CPU seconds of this process so far, from `/proc/self/stat` (Linux;
/// `None` elsewhere or if it cannot be read).
fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name, which is in parentheses and may hold spaces.
    let rest = &stat[stat.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of the whole line: 12 and 13 after the name.
    let ticks = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    // USER_HZ is 100 on every Linux architecture Rust targets.
    Some(ticks / 100.0)
}

#[cfg(test)]
mod tests {
    use super::round_order;

    #[test]
    fn every_round_plays_each_condition_once_and_the_order_rotates() {
        let rounds: Vec<Vec<usize>> = (0..3).map(|r| round_order(r, 3)).collect();
        for order in &rounds {
            let mut sorted = order.clone();
            sorted.sort();
            assert_eq!(sorted, vec![0, 1, 2, 3, 4, 5], "round order {order:?}");
        }
        assert_eq!(rounds[0], vec![0, 1, 2, 3, 4, 5]);
        assert_eq!(rounds[1], vec![4, 5, 3, 1, 2, 0], "round 2 starts with gRPC, one planner on");
        // Over three rounds each planner condition leads its transport once.
        let leads: Vec<usize> = rounds.iter().map(|o| o.iter().copied().find(|&i| i < 3).unwrap()).collect();
        assert_eq!(leads, vec![0, 1, 2]);
    }
}
