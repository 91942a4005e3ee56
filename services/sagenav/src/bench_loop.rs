//! `sagenav bench loop`: the control loop's step latency while the planner is normal,
//! made slow, or down. Plans come from a background worker (as in `up`), so the figures
//! show what planning costs the loop: with the LLM on the same two cores, that is CPU
//! contention, not waiting.

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use domain::{Benchmark, Split};
use orchestrator::planning::{Down, Slow};
use orchestrator::{evaluate, EvalOptions, PlanSource, PlanWorker, SageNavAgent, Timing};
use scenegraph::{Embedder, NoiseConfig, TextEncoder};
use serde_json::json;

#[derive(Args)]
pub struct LoopBenchArgs {
    /// Validation episodes run per planner condition (a stratified subset).
    #[arg(long, default_value_t = 6)]
    pub episodes: usize,
    /// How long the slow planner takes per plan, milliseconds.
    #[arg(long, default_value_t = 2000)]
    pub slow_ms: u64,
    /// Checkpoint directory (default: the full iTHOR model, or fresh weights if absent).
    #[arg(long)]
    pub checkpoint: Option<std::path::PathBuf>,
    #[command(flatten)]
    pub planner: crate::plan_cmd::BackendArgs,
    #[arg(long)]
    pub json: bool,
}

fn pct(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() { 0.0 } else { sorted[((sorted.len() - 1) as f64 * q).round() as usize] }
}

pub fn loop_bench(a: LoopBenchArgs) -> anyhow::Result<()> {
    let (net, weights) = crate::bench_policy::load_or_fresh(a.checkpoint.as_deref())?;
    let net = Arc::new(net);
    let sim = sim::SimulatorService::default();
    let enc: Arc<dyn Embedder> = Arc::new(TextEncoder::load_default().context("loading MiniLM (run `sagenav models fetch`)")?);
    let planner = Arc::new(a.planner.planner(enc.clone())?);
    let eps = orchestrator::stratified_subset(&orchestrator::load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, orchestrator::DEFAULT_SEED)?, a.episodes);
    let conditions: [(&str, Arc<dyn PlanSource>); 3] = [
        ("normal", planner.clone()),
        ("slow", Arc::new(Slow(planner.clone(), Duration::from_millis(a.slow_ms)))),
        ("down", Arc::new(Down)),
    ];
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let mut rows = Vec::new();
    for (name, source) in conditions {
        eprintln!("bench loop: planner {name}, {} episodes", eps.len());
        let mut agent = SageNavAgent::new(net.clone(), enc.clone(), planner.clone(), Timing::Async(PlanWorker::spawn(source)), net.config.without, NoiseConfig::default_level(), false, orchestrator::DEFAULT_SEED);
        let options = EvalOptions {
            benchmark: "ithor".into(),
            split: "val".into(),
            seed: orchestrator::DEFAULT_SEED,
            zero_shot: false,
            commit: String::new(),
            episodes_version: orchestrator::EPISODES_VERSION.into(),
            noise: "default".into(),
            policy: None,
        };
        let report = rt.block_on(evaluate(&sim, &mut agent, &eps, options, |_, _| {}))?;
        let mut lat = report.step_latency_ms.clone();
        lat.sort_by(f64::total_cmp);
        let plans: Vec<&orchestrator::PlanRecord> = report.traces.iter().flatten().flat_map(|t| &t.plans).collect();
        let planned_steps = report.traces.iter().flatten().flat_map(|t| &t.step_plans).filter(|p| p.is_some()).count();
        rows.push(json!({
            "transport": "inproc",
            "planner": name,
            "p50_ms": (pct(&lat, 0.5) * 1000.0).round() / 1000.0,
            "p99_ms": (pct(&lat, 0.99) * 1000.0).round() / 1000.0,
            "steps": lat.len(),
            "steps_with_a_plan": planned_steps,
            "plans_requested": plans.len(),
            "plans_applied": plans.iter().filter(|p| p.applied_at.is_some()).count(),
            "plans_failed": plans.iter().filter(|p| p.error.is_some()).count(),
            "llm_invocations": plans.iter().map(|p| p.llm_invocations).sum::<u32>(),
        }));
    }
    let setup = json!({ "weights": weights, "backend": a.planner.backend, "episodes": eps.len(), "slow_ms": a.slow_ms, "llm_threads": std::env::var("CANDLE_NUM_THREADS").unwrap_or_default() });
    if a.json {
        println!("{}", serde_json::to_string(&json!({ "setup": setup, "results": rows }))?);
    } else {
        println!("control loop, one step = observe + perceive + act + simulate: {setup}\n");
        println!("| transport | planner | p50 ms | p99 ms | steps | steps with a plan | plans applied / failed | LLM calls |\n|---|---|---|---|---|---|---|---|");
        for r in &rows {
            println!(
                "| {} | {} | {} | {} | {} | {} | {} / {} | {} |",
                r["transport"].as_str().unwrap_or(""), r["planner"].as_str().unwrap_or(""), r["p50_ms"], r["p99_ms"], r["steps"], r["steps_with_a_plan"], r["plans_applied"], r["plans_failed"], r["llm_invocations"]
            );
        }
    }
    Ok(())
}
