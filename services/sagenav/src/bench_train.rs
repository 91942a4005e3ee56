//! `sagenav bench train`: the imitation learner's throughput. One learner's work per
//! batch, as `sagenav train` does it: the cross-entropy over a batch of recorded episodes
//! through the encoders and the LSTM, its backward pass in windows, and one AdamW update.

use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use domain::{Benchmark, Split};
use orchestrator::train::{batch_gradients, run_episode, EpisodeRecord, Harness, Teacher};
use planner::{LlmCache, Planner, PlannerConfig};
use rand::SeedableRng;
use scenegraph::{Embedder, TextEncoder};
use serde_json::json;

#[derive(Args)]
pub struct TrainBenchArgs {
    /// The network's configuration comes from this checkpoint (default: the full iTHOR
    /// model); its weights are fresh, as a training run's are.
    #[arg(long)]
    pub checkpoint: Option<std::path::PathBuf>,
    /// The variant to train (as `train --without`); default the checkpoint's.
    #[arg(long)]
    pub without: Option<String>,
    /// Expert-driven training episodes recorded to train on.
    #[arg(long, default_value_t = 16)]
    pub episodes: usize,
    /// Episodes per gradient step (`train --batch`).
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Seconds to measure.
    #[arg(long, default_value_t = 20.0)]
    pub seconds: f64,
    #[arg(long)]
    pub json: bool,
}

pub fn train_bench(a: TrainBenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.episodes > 0 && a.batch > 0, "--episodes and --batch must be at least 1");
    let (loaded, weights) = crate::bench_policy::load_or_fresh(a.checkpoint.as_deref(), crate::bench_policy::Weights::F32, true)?;
    let mut config = loaded.config.clone();
    if let Some(w) = &a.without {
        config.without = policy::Without::parse(w).map_err(|e| anyhow::anyhow!("--without: {e}"))?;
    }
    let dev = candle::Device::Cpu;
    let (net, vars) = policy::fresh(config.clone(), &dev, 1)?;
    let sim = sim::SimulatorService::default();
    let enc: Arc<dyn Embedder> = Arc::new(TextEncoder::load_default().context("loading MiniLM (run `sagenav models fetch`)")?);
    let planner = Planner::new(None, enc.clone(), Arc::new(LlmCache::memory()), PlannerConfig::default());
    let h = Harness { sim: &sim, encoder: &enc, planner: &planner, without: config.without, explore: config.explore };
    let eps = orchestrator::load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Train, 1)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut records = Vec::new();
    for ep in eps.iter().step_by((eps.len() / a.episodes).max(1)).take(a.episodes) {
        let mut r = EpisodeRecord { goal: Arc::from(Vec::new()), steps: Vec::new() };
        run_episode(h, &net, ep, Teacher::Waypoint, 1.0, policy::StopGate::REACH, &mut rng, Some(&mut r))?;
        records.push(Arc::new(r));
    }
    let recorded: usize = records.iter().map(|r| r.steps.len()).sum();
    let all_vars = vars.all_vars();
    let mut opt = <candle_nn::AdamW as candle_nn::Optimizer>::new(all_vars.clone(), candle_nn::ParamsAdamW { lr: 1e-4, weight_decay: 0.0, ..Default::default() })?;
    let mut batch_ms = Vec::new();
    let (mut steps, mut next) = (0usize, 0usize);
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < a.seconds || batch_ms.len() < 3 {
        let batch: Vec<Arc<EpisodeRecord>> = (0..a.batch).map(|i| records[(next + i) % records.len()].clone()).collect();
        next += a.batch;
        let t = Instant::now();
        let (grads, _) = batch_gradients(&net, enc.as_ref(), &batch, orchestrator::train::DEFAULT_UNROLL, &all_vars)?.context("a batch without steps")?;
        candle_nn::Optimizer::step(&mut opt, &grads)?;
        batch_ms.push(t.elapsed().as_secs_f64() * 1000.0);
        steps += batch.iter().map(|e| e.steps.len()).sum::<usize>();
    }
    let seconds: f64 = batch_ms.iter().sum::<f64>() / 1000.0;
    let mut sorted = batch_ms.clone();
    let mut at = |q: f64| (crate::bench_policy::pct(&mut sorted, q) * 10.0).round() / 10.0;
    let out = json!({
        "variant": config.without.tag(),
        "config_from": weights,
        "episodes": records.len(),
        "mean_episode_steps": (recorded as f64 / records.len() as f64 * 10.0).round() / 10.0,
        "batch": a.batch,
        "batches": batch_ms.len(),
        "batch_ms": {"p50": at(0.5), "p99": at(0.99)},
        "train_steps_per_sec": (steps as f64 / seconds * 10.0).round() / 10.0,
        "matmul_threads": std::env::var("RAYON_NUM_THREADS").unwrap_or_default(),
        "build": crate::bench::build_info(),
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{}: {:.1} trained steps/s on one learner ({} batches of {} episodes, {:.1} steps per episode; batch p50 {} ms, p99 {} ms)",
            out["variant"].as_str().unwrap_or(""),
            out["train_steps_per_sec"].as_f64().unwrap_or(0.0),
            out["batches"],
            a.batch,
            out["mean_episode_steps"].as_f64().unwrap_or(0.0),
            out["batch_ms"]["p50"],
            out["batch_ms"]["p99"]
        );
    }
    Ok(())
}
