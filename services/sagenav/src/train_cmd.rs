//! `sagenav train`: imitation (DAgger), then optional A3C fine-tuning; validation by the
//! policy alone, a learning-curve CSV, and a safetensors checkpoint with its JSON config.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use domain::{Benchmark, Split};
use orchestrator::train::{dagger, evaluate_policy, DaggerConfig, Harness};
use planner::{LlmCache, Planner, PlannerConfig};
use policy::{PolicyConfig, Without};
use scenegraph::{Embedder, TextEncoder};
use serde_json::json;
use sim::SimulatorService;

#[derive(Args)]
pub struct TrainArgs {
    #[arg(long, default_value = "ithor")]
    pub benchmark: Benchmark,
    /// Modules the variant goes without: hgp, hsge, gafn, unseen (comma-separated).
    #[arg(long, default_value = "")]
    pub without: String,
    /// DAgger iterations.
    #[arg(long, default_value_t = 10)]
    pub iterations: usize,
    #[arg(long, default_value_t = 8)]
    pub episodes_per_iteration: usize,
    /// Validation episodes run by the policy alone after training (a stratified subset).
    #[arg(long, default_value_t = 40)]
    pub val_episodes: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Then fine-tune with A3C for this many seconds (0: imitation only).
    #[arg(long, default_value_t = 0.0)]
    pub a3c_seconds: f64,
    /// A3C worker threads.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Start from this checkpoint directory instead of fresh weights.
    #[arg(long)]
    pub init: Option<PathBuf>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Checkpoint directory (policy.safetensors, config.json, curve.csv).
    #[arg(long)]
    pub out: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

pub fn train(a: TrainArgs) -> anyhow::Result<()> {
    let without = Without::parse(&a.without).map_err(anyhow::Error::msg)?;
    let sim = SimulatorService::default();
    let enc: Arc<dyn Embedder> = Arc::new(TextEncoder::load_default().context("loading MiniLM (run `sagenav models fetch`)")?);
    let planner = Planner::new(None, enc.clone(), Arc::new(LlmCache::memory()), PlannerConfig::default());
    let config = PolicyConfig { embed_dim: enc.dim(), without, ..PolicyConfig::default() };
    let dev = candle::Device::Cpu;
    let (net, mut vars) = policy::fresh(config.clone(), &dev)?;
    if let Some(dir) = &a.init {
        let path = dir.join("policy.safetensors");
        vars.load(&path).with_context(|| format!("--init: loading {}", path.display()))?;
    }
    let train_eps = orchestrator::load_episodes(sim.scenes_store(), a.benchmark, Split::Train, a.seed)?;
    let val_eps = orchestrator::stratified_subset(&orchestrator::load_episodes(sim.scenes_store(), a.benchmark, Split::Val, orchestrator::DEFAULT_SEED)?, a.val_episodes);
    // Shuffle the training episodes deterministically so iterations mix scenes.
    let mut order: Vec<usize> = (0..train_eps.len()).collect();
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(a.seed);
    for i in (1..order.len()).rev() {
        let j = rand::RngExt::random_range(&mut rng, 0..=i);
        order.swap(i, j);
    }
    let train_eps: Vec<_> = order.into_iter().map(|i| train_eps[i].clone()).collect();
    let cfg = DaggerConfig { iterations: a.iterations, episodes_per_iteration: a.episodes_per_iteration, beta0: 1.0, decay: 0.8, lr: a.lr, seed: a.seed };
    let h = Harness { sim: &sim, encoder: &enc, planner: &planner };
    let t0 = Instant::now();
    let reports = dagger(h, &net, &vars, &train_eps, &cfg, |r| {
        eprintln!(
            "iteration {:>3}  β {:.2}  steps {:>5}  loss {:.3}  rollout {:.0} steps/s  train {:.0} steps/s  episode success {:.2}",
            r.iteration, r.beta, r.steps, r.mean_loss, r.rollout_steps_per_s, r.train_steps_per_s, r.rollout_success
        );
    })?;
    let a3c = if a.a3c_seconds > 0.0 {
        let cfg = orchestrator::train::A3cConfig { workers: a.workers, seconds: a.a3c_seconds, seed: a.seed, ..Default::default() };
        eprintln!("A3C: {} workers for {:.0} s", cfg.workers, cfg.seconds);
        let r = orchestrator::train::a3c(h, &net, &vars, &train_eps, &cfg)?;
        eprintln!("A3C: {} episodes, {} updates, {:.0} steps/s, success {:.2}, mean return {:.2}", r.episodes, r.updates, r.steps_per_s, r.successes as f64 / r.episodes.max(1) as f64, r.mean_return);
        Some(r)
    } else {
        None
    };
    let train_s = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let outcomes = evaluate_policy(h, &net, &val_eps, a.seed)?;
    let val_s = t1.elapsed().as_secs_f64();
    let sr = outcomes.iter().filter(|o| o.success).count() as f64 / outcomes.len().max(1) as f64;
    let out = json!({
        "benchmark": a.benchmark.name(),
        "variant": without.tag(),
        "stage": if a3c.is_some() { "dagger+a3c" } else { "dagger" },
        "a3c": a3c,
        "iterations": reports,
        "train_seconds": (train_s * 10.0).round() / 10.0,
        "val_episodes": outcomes.len(),
        "val_sr": (sr * 1e4).round() / 100.0,
        "val_seconds": (val_s * 10.0).round() / 10.0,
        "val_steps_per_s": (outcomes.iter().map(|o| o.steps as f64).sum::<f64>() / val_s.max(1e-9)).round(),
    });
    if let Some(dir) = &a.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        vars.save(dir.join("policy.safetensors"))?;
        std::fs::write(dir.join("config.json"), serde_json::to_string_pretty(&json!({"policy": config, "training": out}))?)?;
        let mut csv = String::from("iteration,beta,steps,mean_loss,rollout_success\n");
        for r in &reports {
            csv.push_str(&format!("{},{:.4},{},{:.5},{:.4}\n", r.iteration, r.beta, r.steps, r.mean_loss, r.rollout_success));
        }
        std::fs::write(dir.join("curve.csv"), csv)?;
        eprintln!("wrote {}", dir.display());
    }
    if a.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("{} {}: DAgger {} iterations in {:.0} s; val SR {:.2}% over {} episodes", a.benchmark, without.tag(), a.iterations, train_s, sr * 100.0, outcomes.len());
    }
    Ok(())
}
