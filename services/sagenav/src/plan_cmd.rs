//! `sagenav plan` and `sagenav prior-accuracy`: the planner on explored scene graphs.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context};
use clap::Args;
use domain::{Benchmark, Category, Split};
use orchestrator::prior::{evaluate_case, hidden_graph, record, targets_in, wilson95, PriorCase};
use planner::llm::embedded::EmbeddedBackend;
use planner::llm::openai::{OpenAiBackend, OpenAiConfig};
use planner::llm::SharedBackend;
use planner::{LlmCache, PlanRequest, Planner, PlannerConfig};
use scenegraph::{Embedder, Level, NoiseConfig, Perceiver, SubgraphConfig, TextEncoder};
use serde_json::json;
use sim::{split_scenes, SimulatorService};

/// Which language model the planner uses.
#[derive(Args, Clone, Debug)]
pub struct BackendArgs {
    /// `embedded` (Gemma 3 270M in process), `openai` (an OpenAI-compatible server at
    /// --llm-url) or `heuristic` (no LLM: graph scores only).
    #[arg(long, visible_alias = "planner", default_value = "embedded", env = "SAGENAV__PLANNER__BACKEND")]
    pub backend: String,
    /// Base URL of the OpenAI-compatible server.
    #[arg(long, env = "SAGENAV__PLANNER__LLM_URL")]
    pub llm_url: Option<String>,
    /// Model name sent to the OpenAI-compatible server.
    #[arg(long, default_value = "default", env = "SAGENAV__PLANNER__LLM_MODEL")]
    pub llm_model: String,
    /// Deadline of each LLM call, milliseconds.
    #[arg(long, default_value_t = 20_000, env = "SAGENAV__PLANNER__LLM_TIMEOUT_MS")]
    pub llm_timeout_ms: u64,
    /// Persist the LLM cache here (JSON lines) so later runs start warm.
    #[arg(long, env = "SAGENAV__PLANNER__CACHE")]
    pub llm_cache: Option<PathBuf>,
    /// Cache nothing: every summary and prior is asked of the model again.
    #[arg(long, conflicts_with = "llm_cache")]
    pub no_llm_cache: bool,
}

impl BackendArgs {
    pub fn backend(&self) -> anyhow::Result<Option<SharedBackend>> {
        Ok(match self.backend.as_str() {
            "heuristic" => None,
            "embedded" => Some(Arc::new(EmbeddedBackend::load_default().context("loading the embedded LLM (run `sagenav models fetch`)")?)),
            "openai" => {
                let url = self.llm_url.clone().context("--backend openai needs --llm-url (or SAGENAV__PLANNER__LLM_URL)")?;
                let mut cfg = OpenAiConfig::new(url);
                cfg.model = self.llm_model.clone();
                cfg.timeout = Duration::from_millis(self.llm_timeout_ms);
                Some(Arc::new(OpenAiBackend::new(cfg).map_err(|e| anyhow::anyhow!("--llm-url: {e}"))?))
            }
            other => bail!("--backend must be embedded, openai or heuristic, got {other:?}"),
        })
    }

    pub fn cache(&self) -> anyhow::Result<Arc<LlmCache>> {
        Ok(Arc::new(match &self.llm_cache {
            _ if self.no_llm_cache => LlmCache::disabled(),
            Some(p) => LlmCache::open(p).with_context(|| format!("opening the LLM cache {}", p.display()))?,
            None => LlmCache::memory(),
        }))
    }

    pub fn planner(&self, encoder: Arc<dyn Embedder>) -> anyhow::Result<Planner> {
        Ok(Planner::new(self.backend()?, encoder, self.cache()?, PlannerConfig::default()))
    }
}

#[derive(Args)]
pub struct PlanArgs {
    #[arg(long)]
    pub scene: String,
    /// Target category (THOR name, e.g. AlarmClock).
    #[arg(long)]
    pub target: String,
    #[command(flatten)]
    pub llm: BackendArgs,
    /// Hide the target from the graph, so the plan must reason about where it is.
    #[arg(long)]
    pub hide_target: bool,
    #[arg(long)]
    pub json: bool,
}

fn encoder() -> anyhow::Result<Arc<dyn Embedder>> {
    Ok(Arc::new(TextEncoder::load_default().context("loading MiniLM (run `sagenav models fetch`)")?))
}

pub fn plan(a: PlanArgs) -> anyhow::Result<()> {
    let target: Category = a.target.parse().map_err(|e| anyhow::anyhow!("--target: {e}"))?;
    let sim = SimulatorService::default();
    let scene = sim.scenes_store().get(&a.scene).map_err(|e| anyhow::anyhow!("--scene: {e}"))?;
    let enc = encoder()?;
    let planner = a.llm.planner(enc.clone())?;
    let mut perceiver = Perceiver::new(NoiseConfig::off(), sim::fnv1a(a.scene.as_bytes()));
    let recorded = record(&sim, &scene, &mut perceiver, 2)?;
    let mut graph = hidden_graph(&recorded, &scene, a.hide_target.then_some(target), enc.clone())?;
    let sub = graph.subgraph(target.name(), &SubgraphConfig::default())?;
    let q = enc.embed(target.name())?;
    let (ax, az) = scene.world.spec.bounds.center();
    let visited = BTreeSet::new();
    let (plan, acct) = planner.plan(&PlanRequest { target, target_embedding: &q, subgraph: &sub, agent: [ax, 0.0, az], visited: &visited });
    let levels: BTreeMap<u64, (Level, Option<Category>)> = sub.nodes.iter().map(|n| (n.node.id, (n.node.level, n.node.category))).collect();
    let level_name = |l: Level| match l {
        Level::Object => "object",
        Level::Group => "group",
        Level::Room => "room",
    };
    let waypoints: Vec<_> = plan
        .waypoints
        .iter()
        .filter(|w| !w.is_virtual)
        .map(|w| {
            let (level, cat) = w.node.and_then(|id| levels.get(&id).copied()).unwrap_or((Level::Group, None));
            json!({"id": w.node, "category": cat.map(|c| c.name().to_string()).unwrap_or_else(|| w.label.clone()), "position": w.position, "level": level_name(level)})
        })
        .collect();
    let virtual_target = plan.waypoints.iter().zip(&plan.regions).find(|(w, _)| w.is_virtual).map(|(w, _)| {
        let best = plan.prior.iter().max_by(|x, y| x.1.total_cmp(y.1)).map(|(&id, &p)| (id, p));
        json!({"position": w.position, "cluster": best.map(|b| b.0), "phi": best.map(|b| b.1), "summary": best.and_then(|b| plan.summaries.get(&b.0))})
    });
    let out = json!({
        "scene": a.scene,
        "target": target.name(),
        "backend": plan.backend,
        "waypoints": waypoints,
        "virtual_target": virtual_target,
        "summaries": plan.summaries,
        "prior": plan.prior,
        "llm_invocations": acct.llm_invocations,
        "cache_hits": acct.cache_hits,
        "invalid_replies": acct.invalid_replies,
        "fallback": acct.fallback,
        "latency_ms": (acct.latency_ms * 100.0).round() / 100.0,
    });
    if a.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("{} in {} — backend {}, {} LLM invocations, {} cache hits, {:.1} ms", target, a.scene, plan.backend, acct.llm_invocations, acct.cache_hits, acct.latency_ms);
        if let Some(f) = &acct.fallback {
            println!("fallback: {f}");
        }
        if let Some(v) = &virtual_target {
            println!("virtual target at {} (cluster {}, φ {:.3}, {})", v["position"], v["cluster"], v["phi"].as_f64().unwrap_or(0.0), v["summary"]);
        }
        for (i, w) in plan.waypoints.iter().enumerate() {
            let summary = plan.regions.get(i).copied().flatten().and_then(|g| plan.summaries.get(&g)).map(|s| format!(" [{s}]")).unwrap_or_default();
            println!("  {:>2}. {:<28} at ({:.2}, {:.2}){summary}", i + 1, w.label, w.position[0], w.position[2]);
        }
    }
    Ok(())
}

#[derive(Args)]
pub struct PriorArgs {
    #[command(flatten)]
    pub llm: BackendArgs,
    /// Benchmarks to cover (default both).
    #[arg(long, value_delimiter = ',', default_value = "ithor,robothor")]
    pub benchmark: Vec<Benchmark>,
    #[arg(long, default_value = "test")]
    pub split: Split,
    /// Only the first N scenes of each benchmark (for quick checks).
    #[arg(long)]
    pub scenes: Option<usize>,
    #[arg(long)]
    pub json: bool,
}

pub fn prior_accuracy(a: PriorArgs) -> anyhow::Result<()> {
    let sim = SimulatorService::default();
    let enc = encoder()?;
    let planner = a.llm.planner(enc.clone())?;
    let mut cases: Vec<(Benchmark, PriorCase)> = Vec::new();
    for &b in &a.benchmark {
        let mut scenes = split_scenes(b, a.split);
        if let Some(n) = a.scenes {
            scenes.truncate(n);
        }
        let pb = crate::commands::progress_bar(scenes.len() as u64, &format!("{b} scenes"));
        for name in &scenes {
            let scene = sim.scenes_store().get(name)?;
            let mut perceiver = Perceiver::new(NoiseConfig::off(), sim::fnv1a(name.as_bytes()));
            let recorded = record(&sim, &scene, &mut perceiver, 2)?;
            for target in targets_in(&scene) {
                let mut graph = hidden_graph(&recorded, &scene, Some(target), enc.clone())?;
                cases.push((b, evaluate_case(&planner, &mut graph, &scene, target, enc.as_ref())?));
            }
            pb.inc(1);
        }
        pb.finish_and_clear();
    }
    let summarize = |cs: &[&PriorCase]| {
        let k = cs.iter().filter(|c| c.correct).count();
        let n = cs.len();
        let r4 = |v: f64| (v * 1e4).round() / 1e4;
        let ci = wilson95(k, n);
        json!({"cases": n, "correct": k, "accuracy": if n > 0 { r4(k as f64 / n as f64) } else { 0.0 }, "ci95": [r4(ci[0]), r4(ci[1])]})
    };
    let all: Vec<&PriorCase> = cases.iter().map(|c| &c.1).collect();
    let mut per_target = serde_json::Map::new();
    for t in Category::targets() {
        let cs: Vec<&PriorCase> = all.iter().copied().filter(|c| c.target == *t).collect();
        if !cs.is_empty() {
            per_target.insert(t.name().to_string(), summarize(&cs));
        }
    }
    let mut per_benchmark = serde_json::Map::new();
    for &b in &a.benchmark {
        let cs: Vec<&PriorCase> = cases.iter().filter(|c| c.0 == b).map(|c| &c.1).collect();
        per_benchmark.insert(b.name().to_string(), summarize(&cs));
    }
    let lat: Vec<f64> = all.iter().map(|c| c.latency_ms).collect();
    let total = summarize(&all);
    let out = json!({
        "backend": planner.backend_name(),
        "split": a.split.name(),
        "cases": total["cases"],
        "accuracy": total["accuracy"],
        "ci95": total["ci95"],
        "per_benchmark": per_benchmark,
        "per_target": per_target,
        "fallbacks": all.iter().filter(|c| c.fallback.is_some()).count(),
        "llm_invocations": all.iter().map(|c| c.llm_invocations as u64).sum::<u64>(),
        "cache_hits": all.iter().map(|c| c.cache_hits as u64).sum::<u64>(),
        "mean_plan_ms": if lat.is_empty() { 0.0 } else { (lat.iter().sum::<f64>() / lat.len() as f64 * 100.0).round() / 100.0 },
    });
    if a.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("unseen-target prior, backend {}: accuracy {} over {} cases (95% CI {})", out["backend"], out["accuracy"], out["cases"], out["ci95"]);
        for (b, s) in &per_benchmark {
            println!("  {b:<9} {} of {} ({}; 95% CI {})", s["correct"], s["cases"], s["accuracy"], s["ci95"]);
        }
        for (t, s) in &per_target {
            println!("  {t:<14} {:>3}/{:<3} {}", s["correct"], s["cases"], s["accuracy"]);
        }
    }
    Ok(())
}

#[derive(Args)]
pub struct PlannerBenchArgs {
    /// Backends to measure, in order; `openai` needs --llm-url.
    #[arg(long, value_delimiter = ',', default_value = "heuristic,embedded")]
    pub backends: Vec<String>,
    #[arg(long, default_value = "ithor")]
    pub benchmark: Benchmark,
    #[arg(long, default_value = "test")]
    pub split: Split,
    /// Only the first N episodes (a stratified subset; default all).
    #[arg(long)]
    pub episodes: Option<usize>,
    #[command(flatten)]
    pub llm: BackendArgs,
    #[arg(long)]
    pub json: bool,
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// One plan per episode, at its start pose, over its scene's explored graph with the
/// target hidden (the planner's first request of every episode), with each backend's
/// cache starting empty.
pub fn planner_bench(a: PlannerBenchArgs) -> anyhow::Result<()> {
    let sim = SimulatorService::default();
    let enc = encoder()?;
    let mut eps = orchestrator::load_episodes(sim.scenes_store(), a.benchmark, a.split, orchestrator::DEFAULT_SEED)?;
    if let Some(n) = a.episodes {
        eps = orchestrator::stratified_subset(&eps, n);
    }
    // Graphs per (scene, target), built once and shared by every backend.
    let pb = crate::commands::progress_bar(eps.len() as u64, "building graphs");
    let mut graphs: BTreeMap<(String, Category), scenegraph::Subgraph> = BTreeMap::new();
    let mut recorded: BTreeMap<String, Vec<orchestrator::prior::Recorded>> = BTreeMap::new();
    for e in &eps {
        let k = (e.scene.clone(), e.target);
        if !graphs.contains_key(&k) {
            let scene = sim.scenes_store().get(&e.scene)?;
            if !recorded.contains_key(&e.scene) {
                let mut perceiver = Perceiver::new(NoiseConfig::off(), sim::fnv1a(e.scene.as_bytes()));
                recorded.insert(e.scene.clone(), record(&sim, &scene, &mut perceiver, 2)?);
            }
            let mut g = hidden_graph(&recorded[&e.scene], &scene, Some(e.target), enc.clone())?;
            graphs.insert(k, g.subgraph(e.target.name(), &SubgraphConfig::default())?);
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    let mut rows = Vec::new();
    for name in &a.backends {
        let mut args = a.llm.clone();
        args.backend = name.clone();
        args.llm_cache = None;
        let planner = args.planner(enc.clone())?;
        let pb = crate::commands::progress_bar(eps.len() as u64, &format!("planning ({name})"));
        let (mut lat, mut inv, mut hits, mut fallbacks) = (Vec::new(), 0u64, 0u64, 0usize);
        for e in &eps {
            let sub = &graphs[&(e.scene.clone(), e.target)];
            let q = enc.embed(e.target.name())?;
            let visited = BTreeSet::new();
            let (_plan, acct) = planner.plan(&PlanRequest { target: e.target, target_embedding: &q, subgraph: sub, agent: [e.start.x, 0.0, e.start.z], visited: &visited });
            lat.push(acct.latency_ms);
            inv += acct.llm_invocations as u64;
            hits += acct.cache_hits as u64;
            fallbacks += usize::from(acct.fallback.is_some());
            pb.inc(1);
        }
        pb.finish_and_clear();
        let mut sorted = lat.clone();
        sorted.sort_by(f64::total_cmp);
        let r2 = |v: f64| (v * 100.0).round() / 100.0;
        rows.push(json!({
            "backend": name,
            "plans": eps.len(),
            "latency_ms": {"mean": r2(lat.iter().sum::<f64>() / lat.len().max(1) as f64), "p50": r2(quantile(&sorted, 0.5)), "p99": r2(quantile(&sorted, 0.99)), "max": r2(sorted.last().copied().unwrap_or(0.0))},
            "llm_invocations": inv,
            "cache_hits": hits,
            "cache_hit_rate": if inv + hits > 0 { (hits as f64 / (inv + hits) as f64 * 1e4).round() / 1e4 } else { 0.0 },
            "fallbacks": fallbacks,
        }));
    }
    let out = json!({"benchmark": a.benchmark.name(), "split": a.split.name(), "episodes": eps.len(), "graphs": graphs.len(), "backends": rows});
    if a.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("planner over {} {} episodes ({} distinct scene/target graphs)", a.benchmark, a.split, graphs.len());
        println!("{:<10} {:>9} {:>9} {:>9} {:>11} {:>10} {:>9}", "backend", "mean ms", "p50 ms", "p99 ms", "invocations", "cache hits", "hit rate");
        for r in &rows {
            let l = &r["latency_ms"];
            println!("{:<10} {:>9} {:>9} {:>9} {:>11} {:>10} {:>9}", r["backend"].as_str().unwrap_or(""), l["mean"], l["p50"], l["p99"], r["llm_invocations"], r["cache_hits"], r["cache_hit_rate"]);
        }
    }
    Ok(())
}
