//! `sagenav train`: imitation (DAgger), then optional A3C fine-tuning; validation by the
//! policy alone, a learning-curve CSV, and a safetensors checkpoint with its JSON config.
//! The run's state is saved at every validation, and `train --resume DIR` continues it.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use domain::{Benchmark, Split};
use orchestrator::train::{dagger, evaluate_policy_as, DaggerConfig, Harness, RESUME_FILE};
use planner::{LlmCache, Planner, PlannerConfig};
use policy::{PolicyConfig, Without};
use scenegraph::{Embedder, TextEncoder};
use serde_json::json;
use sim::SimulatorService;

/// Episodes drawn in each generated apartment (`--generated-apartments`): few, so that a
/// run's episodes spread over many layouts.
pub const GENERATED_EPISODES_PER_APARTMENT: usize = 20;

#[derive(Args, serde::Serialize, serde::Deserialize)]
pub struct TrainArgs {
    #[arg(long, default_value = "ithor")]
    pub benchmark: Benchmark,
    /// Modules the variant goes without: hgp, hsge, gafn, unseen (comma-separated).
    #[arg(long, default_value = "")]
    pub without: String,
    /// Imitation: stop after collecting this many episodes …
    #[arg(long, default_value_t = 2000)]
    pub episodes: usize,
    /// … or after this many minutes of wall clock (the budget), whichever comes first.
    #[arg(long, default_value_t = 60.0)]
    pub minutes: f64,
    /// β, the chance the expert's action is taken, halves every this many episodes.
    #[arg(long, default_value_t = 150.0)]
    pub beta_half_life: f64,
    /// Episodes per gradient step.
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    /// Steps trained on per step collected.
    #[arg(long, default_value_t = 2.0)]
    pub replay: f64,
    /// Truncated backpropagation through time: steps per window (memory holds one
    /// window's graph). The default holds a whole iTHOR episode.
    #[arg(long, default_value_t = orchestrator::train::DEFAULT_UNROLL)]
    pub unroll: usize,
    /// Who labels the visited states: `oracle` (the shortest path everywhere; the
    /// committed checkpoints' teacher), `scan` (turn until the target is in the
    /// graph, then the shortest path) or `waypoint` (the shortest path to the active
    /// waypoint until the target is in the graph, then to the target).
    #[arg(long, default_value = "oracle")]
    pub teacher: orchestrator::train::Teacher,
    /// Learner threads.
    #[arg(long, default_value_t = 2)]
    pub learners: usize,
    /// Validate every this many collected episodes (the best weights are kept).
    #[arg(long, default_value_t = 200)]
    pub validate_every: usize,
    /// Which validation score picks the weights kept: `sr` (success rate; the committed
    /// checkpoints before session 45 were kept so) or `spl` (step SPL).
    #[arg(long, default_value = "sr")]
    #[serde(default)]
    pub select: orchestrator::train::Select,
    /// Validation episodes run by the policy alone (a stratified subset of val).
    #[arg(long, default_value_t = 40)]
    pub val_episodes: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Then fine-tune with A3C for this many seconds (0: imitation only).
    #[arg(long, default_value_t = 0.0)]
    pub a3c_seconds: f64,
    /// A3C's rollouts sample under evaluation's navigation rules (the blocked-move
    /// memory, held turns, the turn cap, the stop gate and the eager stop) and run the
    /// navigator as evaluation does; the gradient is the masked policy's. Training's own
    /// validation still runs the policy through the stop gate only.
    #[arg(long)]
    pub a3c_rules: bool,
    /// Imitation's own rollouts and its validation run under evaluation's navigation
    /// (the navigator's waypoint give-up and retry; the blocked-move memory, held turns,
    /// the turn cap, the stop gate and the eager stop), greedy, without the escape's
    /// draws. `--stop-gate` is then not used. Without it they take the greedy action
    /// through `--stop-gate` alone.
    #[arg(long)]
    #[serde(default)]
    pub dagger_rules: bool,
    /// With `--dagger-rules`, validation also escapes the greedy policy's cycles as
    /// `eval` does by default (`eval --escape-after 3`): at a pose stood in more than N
    /// times the action is drawn, with `eval`'s draws, so training's validation scores
    /// what `eval` would. 0 (the default, and how every committed checkpoint was
    /// validated) leaves the escape out.
    #[arg(long, default_value_t = 0)]
    #[serde(default)]
    pub val_escape: u32,
    /// A3C worker threads.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Start from this checkpoint directory instead of fresh weights.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// The LSTM also reads the previous action and whether it moved the agent
    /// (`policy::LastAction`). With --init from a network without it, the new inputs'
    /// weights start at zero, so training starts from exactly the old network.
    #[arg(long)]
    pub last_action: bool,
    /// The LSTM also reads the agent's egocentric map of what it has seen and where it
    /// has stood (`policy::EgoMap`), as --last-action: from --init without it, training
    /// starts from exactly the old network.
    #[arg(long)]
    pub ego_map: bool,
    /// Train with the navigator's exploration (`eval --explore`): once the plan has no
    /// waypoint left and the target is unseen, the waypoint is the nearest frontier of
    /// the agent's map, and reached groups are not planned again. With `--teacher
    /// waypoint` the teacher heads for it. Saved in the checkpoint's config, so `eval`
    /// explores with it by default.
    #[arg(long)]
    #[serde(default)]
    pub explore: bool,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// How the policy's own rollouts and validation take its Done, as `eval --stop-gate`:
    /// `reach` (the default) or `off` (every Done; the committed iTHOR checkpoint was
    /// trained so, before the gate existed).
    #[arg(long, default_value = "reach", value_parser = policy::StopGate::parse)]
    pub stop_gate: policy::StopGate,
    /// RoboTHOR: add this many generated apartments (`FloorPlan_Gen1`…, from the same
    /// generator as every RoboTHOR-like apartment, in no split) to the 60 Train ones,
    /// 20 episodes each. Validation still runs on val. 0: the benchmark's Train split only.
    #[arg(long, default_value_t = 0)]
    #[serde(default)]
    pub generated_apartments: u32,
    /// Train on the zero-shot split: the six unseen categories are never targets, in
    /// training or in validation (which picks the weights kept).
    #[arg(long)]
    pub zero_shot: bool,
    /// Checkpoint directory (policy.safetensors, config.json, curve.csv, curve.svg);
    /// default `models/policy/<benchmark>[-zeroshot]-<variant>`.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the interrupted run in this checkpoint directory, with the options it was
    /// started with (saved in its `resume.json` at every validation): the weights, Adam's
    /// moments, β, the episode count, the budget spent and the best validation go on
    /// from there. The dataset is collected afresh. Takes no other option but --json.
    #[arg(long, value_name = "DIR")]
    #[serde(skip)]
    pub resume: Option<PathBuf>,
    #[arg(long)]
    #[serde(skip)]
    pub json: bool,
}

pub fn train(mut a: TrainArgs) -> anyhow::Result<()> {
    // The collector and the learner (or A3C's workers) keep both cores busy: a render
    // shared out to the other core would only take turns with them.
    sim::render::default_render_threads(1);
    // The command as first given: a resumed run keeps it.
    let mut command = std::env::args().skip(1).collect::<Vec<_>>().join(" ");
    let resume = match a.resume.take() {
        Some(dir) => {
            let others: Vec<String> = std::env::args().skip(2).filter(|x| x != "--json" && !x.starts_with("--resume") && std::path::Path::new(x) != dir).collect();
            anyhow::ensure!(others.is_empty(), "--resume takes the run's options from {}; give no others (got {})", dir.join(RESUME_FILE).display(), others.join(" "));
            let (args, state) = orchestrator::train::load_resume(&dir)?;
            command = args["command"].as_str().map(str::to_string).with_context(|| format!("{}: field \"args.command\" is missing", dir.join(RESUME_FILE).display()))?;
            let json = a.json;
            a = serde_json::from_value(args["options"].clone()).with_context(|| format!("{}: field \"args.options\"", dir.join(RESUME_FILE).display()))?;
            a.out = Some(dir);
            a.json = json;
            eprintln!("resuming `sagenav {command}` at episode {} ({:.0} s spent)", state.progress.episodes, state.progress.seconds);
            Some(state)
        }
        None => None,
    };
    let without = Without::parse(&a.without).map_err(anyhow::Error::msg)?;
    anyhow::ensure!(a.unroll > 0, "--unroll must be at least 1 step");
    anyhow::ensure!(a.val_escape == 0 || a.dagger_rules, "--val-escape {}: the escape is part of evaluation's navigation; give --dagger-rules with it", a.val_escape);
    let sim = SimulatorService::default();
    let enc: Arc<dyn Embedder> = Arc::new(TextEncoder::load_default().context("loading MiniLM (run `sagenav models fetch`)")?);
    let planner = Planner::new(None, enc.clone(), Arc::new(LlmCache::memory()), PlannerConfig::default());
    let config = PolicyConfig { embed_dim: enc.dim(), without, last_action: a.last_action, ego_map: a.ego_map, explore: a.explore, ..PolicyConfig::default() };
    let dev = candle::Device::Cpu;
    let (net, vars) = policy::fresh(config.clone(), &dev, a.seed)?;
    let dir = a.out.clone().unwrap_or_else(|| policy::checkpoint::default_dir(a.benchmark.name(), without, a.zero_shot));
    anyhow::ensure!(
        resume.is_some() || !dir.join(RESUME_FILE).exists(),
        "{} holds an interrupted run: continue it with `sagenav train --resume {}`, or delete {} to start over",
        dir.display(),
        dir.display(),
        dir.join(RESUME_FILE).display()
    );
    // A resumed run takes its weights from the saved state, not from --init.
    if let (Some(init), None) = (&a.init, &resume) {
        policy::checkpoint::load_weights_into(init, &vars, &dev).context("--init")?;
    }
    let base_seconds = resume.as_ref().map_or(0.0, |r| r.progress.seconds);
    let saved_args = json!({ "command": command, "options": &a });
    let mut train_eps = orchestrator::load_episodes(sim.scenes_store(), a.benchmark, Split::Train, a.seed)?;
    if a.generated_apartments > 0 {
        anyhow::ensure!(a.benchmark == Benchmark::Robothor, "--generated-apartments: generated apartments are RoboTHOR-like; use it with --benchmark robothor");
        anyhow::ensure!(a.generated_apartments <= sim::MAX_GENERATED, "--generated-apartments: at most {}, got {}", sim::MAX_GENERATED, a.generated_apartments);
        let pb = crate::commands::progress_bar(u64::from(a.generated_apartments), "generating apartments");
        train_eps.extend(orchestrator::episodes::generated_episodes(sim.scenes_store(), 1..=a.generated_apartments, GENERATED_EPISODES_PER_APARTMENT, a.seed, |done, _| pb.set_position(done as u64))?);
        pb.finish_and_clear();
        eprintln!("training on {} episodes: the Train split's and {} generated apartments'", train_eps.len(), a.generated_apartments);
    }
    if a.zero_shot {
        train_eps.retain(|e| !e.unseen);
    }
    let mut val_eps = orchestrator::load_episodes(sim.scenes_store(), a.benchmark, Split::Val, orchestrator::DEFAULT_SEED)?;
    if a.zero_shot {
        // Model selection must not see the unseen categories either.
        val_eps.retain(|e| !e.unseen);
    }
    let val_eps = orchestrator::stratified_subset(&val_eps, a.val_episodes);
    // Shuffle the training episodes deterministically so consecutive episodes mix scenes.
    let mut order: Vec<usize> = (0..train_eps.len()).collect();
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(a.seed);
    for i in (1..order.len()).rev() {
        let j = rand::RngExt::random_range(&mut rng, 0..=i);
        order.swap(i, j);
    }
    let train_eps: Vec<_> = order.into_iter().map(|i| train_eps[i].clone()).collect();
    let cfg = DaggerConfig {
        max_episodes: a.episodes,
        seconds: a.minutes * 60.0,
        beta_half_life: a.beta_half_life,
        lr: a.lr,
        batch_episodes: a.batch,
        validate_every: a.validate_every,
        replay: a.replay,
        unroll_steps: a.unroll,
        learners: a.learners,
        teacher: a.teacher,
        stop_gate: a.stop_gate,
        rules: a.dagger_rules,
        select: a.select,
        val_escape: a.val_escape,
        seed: a.seed,
        ..DaggerConfig::default()
    };
    let h = Harness { sim: &sim, encoder: &enc, planner: &planner, without, explore: a.explore };
    let t0 = Instant::now();
    eprintln!("{} {}: imitation for up to {} episodes or {:.0} min; validating on {} val episodes every {}", a.benchmark, without.tag(), a.episodes, a.minutes, val_eps.len(), a.validate_every);
    let resumed_at = resume.as_ref().map(|r| r.progress.resumed_at.iter().copied().chain([r.progress.episodes]).collect::<Vec<_>>()).unwrap_or_default();
    let reports = dagger(
        h,
        &net,
        &vars,
        &train_eps,
        &val_eps,
        &cfg,
        resume,
        |r| {
            eprintln!(
                "[{:>6.0} s] episodes {:>5}  steps {:>6}  updates {:>5}  β {:.2}  loss {:.3}  rollout success {:.2}  val SR {:.1}%  SPL {:.1}  rollout {:.0} steps/s  train {:.0} steps/s",
                r.seconds, r.episodes, r.steps_collected, r.updates, r.beta, r.mean_loss, r.rollout_success, r.val_sr * 100.0, r.val_spl * 100.0, r.rollout_steps_per_s, r.train_steps_per_s
            );
        },
        |state| orchestrator::train::save_resume(&dir, &saved_args, state),
    )?;
    let a3c = if a.a3c_seconds > 0.0 {
        let cfg = orchestrator::train::A3cConfig { workers: a.workers, seconds: a.a3c_seconds, seed: a.seed, rules: a.a3c_rules, ..Default::default() };
        eprintln!("A3C: {} workers for {:.0} s{}", cfg.workers, cfg.seconds, if cfg.rules { ", sampling under the navigation rules" } else { "" });
        let r = orchestrator::train::a3c(h, &net, &vars, &train_eps, &cfg, &|r| {
            eprintln!(
                "[A3C {:>5.0} s] episodes {:>5}  steps {:>7}  updates {:>6}  success {:.2}  mean return {:.2}  {:.0} steps/s",
                r.seconds, r.episodes, r.steps, r.updates, r.successes as f64 / r.episodes.max(1) as f64, r.mean_return, r.steps_per_s
            );
        })?;
        eprintln!("A3C: {} episodes, {} updates, {:.0} steps/s, success {:.2}, mean return {:.2}", r.episodes, r.updates, r.steps_per_s, r.successes as f64 / r.episodes.max(1) as f64, r.mean_return);
        Some(r)
    } else {
        None
    };
    let train_s = base_seconds + t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let outcomes = evaluate_policy_as(h, &net, &val_eps, cfg.validation(), a.seed)?;
    let val_s = t1.elapsed().as_secs_f64();
    let score = orchestrator::train::ValScore::of(&val_eps, &outcomes);
    let sr = score.sr as f64;
    let out = json!({
        "benchmark": a.benchmark.name(),
        "variant": without.tag(),
        "zero_shot": a.zero_shot,
        "command": command,
        "resumed_at_episodes": resumed_at,
        "stage": if a3c.is_some() { "dagger+a3c" } else { "dagger" },
        // The exploration's frontier rules its episodes ran with (`eval --frontiers`).
        "frontiers": a.explore.then(|| orchestrator::navigator::Frontiers::default().tag()),
        // Imitation's rollouts and validation ran under evaluation's navigation.
        "dagger_rules": a.dagger_rules.then_some(true),
        // Validation escaped the greedy policy's cycles as `eval` does.
        "val_escape": (a.val_escape > 0).then_some(a.val_escape),
        "a3c": a3c,
        "reports": reports,
        "train_seconds": (train_s * 10.0).round() / 10.0,
        "val_episodes": outcomes.len(),
        "val_sr": (sr * 1e4).round() / 100.0,
        "val_spl": (score.spl as f64 * 1e4).round() / 100.0,
        "select": a.select,
        "val_seconds": (val_s * 10.0).round() / 10.0,
        "val_steps_per_s": (outcomes.iter().map(|o| o.steps as f64).sum::<f64>() / val_s.max(1e-9)).round(),
    });
    policy::checkpoint::save(&dir, &config, &vars, out.clone())?;
    let mut csv = String::from("seconds,episodes,steps,updates,beta,mean_loss,rollout_success,val_sr,val_spl\n");
    for r in &reports {
        csv.push_str(&format!("{:.1},{},{},{},{:.4},{:.5},{:.4},{:.4},{:.4}\n", r.seconds, r.episodes, r.steps_collected, r.updates, r.beta, r.mean_loss, r.rollout_success, r.val_sr, r.val_spl));
    }
    std::fs::write(dir.join("curve.csv"), csv)?;
    std::fs::write(dir.join("curve.svg"), learning_curve_svg(&reports))?;
    // The run is done: nothing is left to resume.
    orchestrator::train::clear_resume(&dir).with_context(|| format!("removing the resume state in {}", dir.display()))?;
    eprintln!("wrote {}", dir.display());
    if a.json {
        println!("{}", serde_json::to_string(&out)?);
    } else {
        println!("{} {}: trained {:.0} s; val SR {:.2}%, step SPL {:.2} over {} episodes", a.benchmark, without.tag(), train_s, sr * 100.0, score.spl * 100.0, outcomes.len());
    }
    Ok(())
}

/// The learning curve as SVG: validation SR and step SPL and mean training loss against episodes.
fn learning_curve_svg(reports: &[orchestrator::train::DaggerReport]) -> String {
    let (w, h, pad) = (640.0, 360.0, 48.0);
    let max_ep = reports.iter().map(|r| r.episodes).max().unwrap_or(1).max(1) as f64;
    let max_loss = reports.iter().map(|r| r.mean_loss as f64).fold(1e-6, f64::max);
    let x = |e: usize| pad + (w - 2.0 * pad) * e as f64 / max_ep;
    let y = |v: f64| h - pad - (h - 2.0 * pad) * v.clamp(0.0, 1.0);
    let line = |f: &dyn Fn(&orchestrator::train::DaggerReport) -> f64| reports.iter().map(|r| format!("{:.1},{:.1}", x(r.episodes), y(f(r)))).collect::<Vec<_>>().join(" ");
    format!(
        concat!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n",
            "<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n",
            "<line x1=\"{p}\" y1=\"{b}\" x2=\"{r}\" y2=\"{b}\" stroke=\"black\"/><line x1=\"{p}\" y1=\"{p}\" x2=\"{p}\" y2=\"{b}\" stroke=\"black\"/>\n",
            "<text x=\"{p}\" y=\"{t}\">validation SR (0–100%, blue), step SPL (0–100, green) and training loss (0–{ml:.2}, orange) against episodes collected (0–{me})</text>\n",
            "<polyline fill=\"none\" stroke=\"#1f77b4\" stroke-width=\"2\" points=\"{sr}\"/>\n",
            "<polyline fill=\"none\" stroke=\"#2ca02c\" stroke-width=\"2\" points=\"{spl}\"/>\n",
            "<polyline fill=\"none\" stroke=\"#ff7f0e\" stroke-width=\"2\" points=\"{loss}\"/>\n",
            "</svg>\n"
        ),
        w = w,
        h = h,
        p = pad,
        b = h - pad,
        r = w - pad,
        t = pad / 2.0,
        ml = max_loss,
        me = max_ep,
        sr = line(&|r| r.val_sr as f64),
        spl = line(&|r| r.val_spl as f64),
        loss = line(&|r| r.mean_loss as f64 / max_loss),
    )
}
