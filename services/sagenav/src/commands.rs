//! Subcommand implementations: thin wrappers that parse, call the libraries and print.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context};
use clap::Args;
use domain::{Benchmark, Pose, Split};
use orchestrator::{
    generate_episodes, load_episodes, stratified_subset, Agent, EvalOptions, OracleAgent, RandomAgent, SageNavAgent, DEFAULT_SEED,
    EPISODES_VERSION,
};
use sim::{image, render as rendering, SceneStore, SimulatorService};

#[derive(Args)]
pub struct RenderArgs {
    /// Scene name, e.g. FloorPlan26 or FloorPlan_Val2_3.
    #[arg(long)]
    pub scene: String,
    /// Pose as x,z,yaw,pitch; default: the free cell nearest the scene's centre, yaw 0, pitch 0.
    #[arg(long)]
    pub pose: Option<String>,
    /// Square resolution in pixels.
    #[arg(long, default_value_t = 256)]
    pub resolution: u32,
    #[arg(long)]
    pub out: PathBuf,
}

/// The free cell closest to the scene's centre.
pub fn default_pose(scene: &sim::Scene) -> Pose {
    let (cx, cz) = scene.world.spec.bounds.center();
    let grid = &scene.world.grid;
    let cell = (0..grid.cells.len() as u32)
        .min_by(|&a, &b| {
            let d = |c: u32| {
                let (x, z) = grid.position(c);
                (x - cx).powi(2) + (z - cz).powi(2)
            };
            d(a).total_cmp(&d(b))
        })
        .expect("scene has free cells");
    let (x, z) = grid.position(cell);
    Pose { x, z, yaw: 0, pitch: 0 }
}

pub fn render(a: RenderArgs) -> anyhow::Result<()> {
    if a.resolution == 0 || a.resolution > sim::MAX_RESOLUTION {
        bail!("--resolution must be in 1..={}", sim::MAX_RESOLUTION);
    }
    let store = SceneStore::new();
    let scene = store.get(&a.scene)?;
    let pose = match &a.pose {
        Some(p) => Pose::parse(p)?,
        None => default_pose(&scene),
    };
    scene.state(&pose)?;
    let frame = rendering::render(&scene.world, &pose, a.resolution);
    image::write_png(&a.out, frame.width, frame.height, &frame.rgb).with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!("wrote {} ({}x{}) from {} at {pose}", a.out.display(), a.resolution, a.resolution, a.scene);
    Ok(())
}

#[derive(Args)]
pub struct MapArgs {
    #[arg(long)]
    pub scene: String,
    /// Output file; the extension (.svg or .png) picks the format.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn map(a: MapArgs) -> anyhow::Result<()> {
    let spec = sim::generate(&a.scene)?;
    let ext = a.out.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let bytes = match ext.as_str() {
        "svg" => image::map_svg(&spec, &[]).into_bytes(),
        "png" => image::map_png(&spec, &[]),
        _ => bail!("--out must end in .svg or .png, got {}", a.out.display()),
    };
    std::fs::write(&a.out, bytes).with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!("wrote {}", a.out.display());
    Ok(())
}

/// The commit this binary was built from.
pub const COMMIT: &str = env!("SAGENAV_COMMIT");

pub fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(len);
    pb.set_draw_target(indicatif::ProgressDrawTarget::stderr());
    pb.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} ({elapsed}, eta {eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum AgentKind {
    Random,
    Oracle,
    /// The learned policy (checkpoint from `models/policy/`, or --checkpoint).
    #[value(name = "sage-nav")]
    SageNav,
}

/// `eval --explore`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Explore {
    Auto,
    On,
    Off,
}

impl Explore {
    /// On or off, given what the network was trained with.
    pub fn resolve(self, trained: bool) -> bool {
        match self {
            Explore::Auto => trained,
            Explore::On => true,
            Explore::Off => false,
        }
    }
}

#[derive(Args, Clone)]
pub struct EvalArgs {
    #[arg(long, default_value = "ithor")]
    pub benchmark: Benchmark,
    #[arg(long, default_value = "test")]
    pub split: Split,
    #[arg(long, value_enum, default_value = "oracle")]
    pub agent: AgentKind,
    /// Evaluate a stratified, deterministic subset of this many episodes.
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Evaluate a fresh episode list generated with this seed (also seeds the agent).
    #[arg(long)]
    pub seed: Option<u64>,
    /// RoboTHOR: evaluate on the generated apartments `FloorPlan_GenA` to
    /// `FloorPlan_GenB` (`A-B`; in no split, 20 episodes each, drawn with --seed) instead
    /// of --split's episodes. `train --generated-apartments N` trains on 1 to N.
    #[arg(long, value_parser = parse_apartments)]
    pub generated: Option<(u32, u32)>,
    /// Keep only episodes whose target is one of the six zero-shot unseen categories.
    #[arg(long)]
    pub zero_shot: bool,
    /// sage-nav: modules the variant goes without (hgp, hsge, gafn, unseen; comma-separated).
    #[arg(long, default_value = "")]
    pub without: String,
    /// sage-nav: the checkpoint directory (default: the variant's under --policies).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// sage-nav: the directory holding one checkpoint per variant, each named
    /// `<benchmark>[-zeroshot]-<variant>` (e.g. `ithor-no-gafn`), as `models/policy/` is.
    /// With --paper every row's checkpoint is looked up here.
    #[arg(long, default_value_os_t = policy::checkpoint::models_dir().join("policy"))]
    pub policies: PathBuf,
    /// sage-nav: sample actions from the policy instead of taking the greedy one.
    #[arg(long)]
    pub sample: bool,
    /// sage-nav: greedy, except at a pose the agent has already stood in more than N
    /// times this episode, where the action is drawn from the policy (seeded, so still
    /// deterministic). Breaks the greedy policy's cycles; 0: purely greedy.
    #[arg(long, default_value_t = orchestrator::DEFAULT_ESCAPE_AFTER)]
    pub escape_after: u32,
    /// sage-nav: never repeat a MoveAhead from a cell and heading where one already had
    /// no effect this episode (the policy's next choice is taken); `false` turns it off.
    #[arg(long, default_value_t = orchestrator::DEFAULT_BLOCKED_MEMORY, action = clap::ArgAction::Set)]
    pub blocked_memory: bool,
    /// sage-nav: never turn straight back: right after a RotateLeft the policy's
    /// RotateRight is replaced by its next choice, and the other way round; `false`
    /// turns it off.
    #[arg(long, default_value_t = orchestrator::DEFAULT_HOLD_TURNS, action = clap::ArgAction::Set)]
    pub hold_turns: bool,
    /// sage-nav: at most N turns in one stay at a cell; then the policy's next choice
    /// other than a turn is taken, unless a MoveAhead from there already failed. Stops
    /// the greedy policy spinning in place; 0: no cap.
    #[arg(long, default_value_t = orchestrator::DEFAULT_TURN_CAP)]
    pub turn_cap: u32,
    /// sage-nav: give up on a plan's waypoint after the navigator's deadlock window
    /// brings no progress toward it (not a seen target's); later plans leave it out and
    /// the next waypoint or a frontier takes over; `false` turns it off.
    #[arg(long, default_value_t = orchestrator::DEFAULT_WAYPOINT_GIVE_UP, action = clap::ArgAction::Set)]
    pub give_up_waypoints: bool,
    /// sage-nav: once the target is unseen, the plan has no waypoint and every frontier
    /// left is one given up on, forget the given-up frontiers and waypoints and try them
    /// again; `false` turns it off.
    #[arg(long, default_value_t = orchestrator::DEFAULT_RETRY_GIVEN_UP, action = clap::ArgAction::Set)]
    pub retry_given_up: bool,
    /// sage-nav: the navigator's exploration (frontier waypoints once the plan has none
    /// left and the target is unseen; reached groups not planned again): `auto` (as the
    /// checkpoint was trained, its config's `explore`), `on` or `off`.
    #[arg(long, value_enum, default_value = "auto")]
    pub explore: Explore,
    /// sage-nav: the frontiers' rules with exploration on: `2` (the walk to a frontier
    /// crosses a door's cells, marked wall by the wall above the door; a frontier
    /// reached while still one is not chosen again) or `1` (before session 42).
    #[arg(long, default_value = "2")]
    pub frontiers: orchestrator::navigator::Frontiers,
    /// sage-nav: detector noise, `off` or `default`.
    #[arg(long, default_value = "default")]
    pub noise: String,
    /// sage-nav: when the policy's Done is taken: `reach[:v]` (only when the agent sees a
    /// target-like detection within the success distance, reach ≥ v, default 0.5;
    /// otherwise the best other action) or `off` (every Done, the paper's bare policy).
    #[arg(long, default_value = "reach", value_parser = policy::StopGate::parse)]
    pub stop_gate: policy::StopGate,
    /// sage-nav: say Done, whatever the policy chose, as soon as the agent sees a
    /// target-like detection this near (the stop gate's syntax: `reach[:v][@m]`);
    /// `off`: only the policy says Done.
    #[arg(long, default_value_t = orchestrator::DEFAULT_EAGER_STOP, value_parser = policy::StopGate::parse)]
    pub eager_stop: policy::StopGate,
    #[command(flatten)]
    pub planner: crate::plan_cmd::BackendArgs,
    #[command(flatten)]
    pub remote: RemoteArgs,
    /// sage-nav: the planner's modelled latency in control steps (a plan asked for at
    /// step t is used from step t + k), which keeps results independent of its speed.
    #[arg(long, default_value_t = orchestrator::planning::DEFAULT_LATENCY_STEPS)]
    pub plan_latency_steps: u32,
    /// The SQLite database each finished episode is written to. Running the same
    /// configuration again resumes: finished episodes are read back, not re-run.
    #[arg(long, default_value = "results/sagenav.sqlite", env = "SAGENAV__STORE__PATH")]
    pub db: PathBuf,
    /// Write nothing to the database and resume nothing.
    #[arg(long)]
    pub no_db: bool,
    /// Run the paper's four tables (Tables I–IV) and write them as Markdown and JSON
    /// under --out. Rows whose checkpoint is missing are reported, not run.
    #[arg(long)]
    pub paper: bool,
    /// --paper: only these tables, comma-separated (`I`, `II`, `III`, `IV`); default all.
    #[arg(long, default_value = "I,II,III,IV")]
    pub tables: String,
    /// --paper: where Table IV's checkpoints (and Table I's baseline, Table IV's ID 1) are
    /// looked up instead of --policies. Its rows compare networks, so they come from one
    /// set trained with equal budgets (e.g. `models/policy/equal-800`); the other rows
    /// use the headline checkpoints.
    #[arg(long)]
    pub ablations: Option<PathBuf>,
    /// --paper: where tables.md and tables.json go.
    #[arg(long, default_value = "results")]
    pub out: PathBuf,
    /// Print one JSON object on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// The services to use over gRPC instead of in process (`grpc://host:port` each).
#[derive(Args, Clone, Default)]
pub struct RemoteArgs {
    /// Step episodes on simulator servers. Every address the name resolves to is a
    /// replica; `up` gives each episode the next one in turn.
    #[arg(long, env = "SAGENAV__SIM__ADDR")]
    pub sim: Option<String>,
    /// sage-nav: plan with a planner server.
    #[arg(long, env = "SAGENAV__PLANNER__ADDR")]
    pub planner_addr: Option<String>,
    /// sage-nav: act with policy servers (replicas as for --sim) instead of a local checkpoint.
    #[arg(long, env = "SAGENAV__POLICY__ADDR")]
    pub policy_addr: Option<String>,
    /// sage-nav: build each episode's scene graph (and run perception) on scene-graph
    /// servers (replicas as for --sim) instead of in process.
    #[arg(long, env = "SAGENAV__SCENE_GRAPH__ADDR")]
    pub scene_graph_addr: Option<String>,
}

pub fn eval(a: EvalArgs) -> anyhow::Result<()> {
    if a.paper {
        return crate::paper::paper(&a, &crate::paper::PaperArgs { out: a.out.clone() });
    }
    let report = run_eval(&a, true)?;
    if a.json {
        println!("{}", serde_json::to_string(&report.to_json())?);
    } else {
        print!("{}", report.to_table());
    }
    Ok(())
}

/// Runs the evaluation `a` describes (through the database unless `--no-db`).
pub fn run_eval(a: &EvalArgs, progress: bool) -> anyhow::Result<orchestrator::EvalReport> {
    let seed = a.seed.unwrap_or(DEFAULT_SEED);
    let service = SimulatorService::default();
    let mut episodes = match a.generated {
        Some(_) if a.benchmark != Benchmark::Robothor => bail!("--generated: generated apartments are RoboTHOR-like; use it with --benchmark robothor"),
        Some((first, last)) => {
            let pb = progress_bar(u64::from(last - first + 1), "generating episodes");
            let eps = orchestrator::episodes::generated_episodes(service.scenes_store(), first..=last, crate::train_cmd::GENERATED_EPISODES_PER_APARTMENT, seed, |done, _| pb.set_position(done as u64))?;
            pb.finish_and_clear();
            eps
        }
        None => load_episodes_with_progress(service.scenes_store(), a.benchmark, a.split, seed)?,
    };
    if a.zero_shot {
        episodes.retain(|e| e.unseen);
    }
    if let Some(n) = a.episodes {
        episodes = stratified_subset(&episodes, n);
    }
    if episodes.is_empty() {
        bail!("no episodes selected");
    }
    let (mut agent, policy, noise): (Box<dyn Agent>, _, _) = match a.agent {
        // The reference agents read no detections.
        AgentKind::Random => (Box::new(RandomAgent::new(seed)), None, "off".to_string()),
        AgentKind::Oracle => (Box::new(OracleAgent), None, "off".to_string()),
        AgentKind::SageNav => {
            let without = policy::Without::parse(&a.without).map_err(anyhow::Error::msg)?;
            let zero_shot = a.zero_shot;
            let noise_cfg = scenegraph::NoiseConfig::named(&a.noise).with_context(|| format!("--noise takes off or default, got {:?}", a.noise))?;
            let enc: Arc<dyn scenegraph::Embedder> = Arc::new(scenegraph::TextEncoder::load_warm().context("loading MiniLM (run `sagenav models fetch`)")?);
            let deadline = std::time::Duration::from_secs(60);
            let planner: Arc<dyn orchestrator::PlanSource> = match &a.remote.planner_addr {
                Some(addr) => Arc::new(orchestrator::remote::RemotePlanner::connect(addr, deadline)?),
                None => Arc::new(a.planner.planner(enc.clone())?),
            };
            let (net, checkpoint, sha256, explore) = match &a.remote.policy_addr {
                Some(addr) => {
                    let mut remote = orchestrator::remote::RemotePolicy::new(addr, deadline);
                    let info = tokio::runtime::Builder::new_current_thread().enable_all().build()?.block_on(remote.info()).with_context(|| format!("--policy-addr {addr}"))?;
                    let served = policy::Without::parse(&info.variant.replace("no-", "").replace('-', ",")).unwrap_or_default();
                    if served.hsge != without.hsge || served.gafn != without.gafn {
                        bail!("--without {}: the policy at {addr} serves {}", without.tag(), info.variant);
                    }
                    (orchestrator::PolicyHandle::Remote(orchestrator::remote::RemotePolicy::new(addr, deadline)), addr.clone(), info.checkpoint_sha256, a.explore.resolve(info.explore))
                }
                None => {
                    let dir = a.checkpoint.clone().unwrap_or_else(|| policy::checkpoint::dir_in(&a.policies, a.benchmark.name(), without, zero_shot));
                    let ck = policy::checkpoint::load(&dir, &candle::Device::Cpu).with_context(|| {
                        let flag = if a.without.is_empty() { String::new() } else { format!(" --without {}", a.without) };
                        format!("the {} variant's checkpoint: train it with `sagenav train --benchmark {}{flag}`, or name another with --checkpoint", without.tag(), a.benchmark.name())
                    })?;
                    if ck.policy.config.without.hsge != without.hsge || ck.policy.config.without.gafn != without.gafn {
                        bail!("--without {}: checkpoint {} was trained as {}", without.tag(), dir.display(), ck.policy.config.without.tag());
                    }
                    let explore = a.explore.resolve(ck.policy.config.explore);
                    (orchestrator::PolicyHandle::Local(Arc::new(ck.policy)), dir.display().to_string(), ck.sha256, explore)
                }
            };
            let mut provenance = serde_json::json!({
                "checkpoint": checkpoint,
                "sha256": sha256,
                "variant": without.tag(),
                "planner": a.planner.backend,
                // The LLM call counts depend on it (not the plans), so it is part of the run's identity.
                "llm_cache": if a.planner.no_llm_cache { "off" } else if a.planner.llm_cache.is_some() { "file" } else { "memory" },
                "greedy": !a.sample,
                "plan_latency_steps": a.plan_latency_steps,
                "stop_gate": a.stop_gate.tag(),
            });
            if a.escape_after > 0 {
                // Only when set, so runs from before the option keep their identity.
                provenance["escape_after"] = a.escape_after.into();
            }
            if explore {
                // As escape_after: runs without it keep their identity.
                provenance["explore"] = true.into();
                if a.frontiers != orchestrator::navigator::Frontiers::V1 {
                    // Runs from before the rules' second version keep theirs.
                    provenance["frontiers"] = a.frontiers.tag().into();
                }
            }
            if a.blocked_memory {
                provenance["blocked_memory"] = true.into();
            }
            if a.hold_turns {
                provenance["hold_turns"] = true.into();
            }
            if a.eager_stop != policy::StopGate::Off {
                provenance["eager_stop"] = a.eager_stop.tag().into();
            }
            if a.turn_cap > 0 {
                provenance["turn_cap"] = a.turn_cap.into();
            }
            if a.give_up_waypoints {
                provenance["give_up_waypoints"] = true.into();
            }
            if a.retry_given_up {
                provenance["retry_given_up"] = true.into();
            }
            let timing = orchestrator::Timing::Steps(a.plan_latency_steps);
            let mut agent = SageNavAgent::with_policy(net, enc, planner, timing, without, noise_cfg, a.sample, seed).with_stop_gate(a.stop_gate).with_escape(a.escape_after).with_blocked_memory(a.blocked_memory).with_held_turns(a.hold_turns).with_eager_stop(a.eager_stop).with_turn_cap(a.turn_cap).with_waypoint_give_up(a.give_up_waypoints).with_retry_given_up(a.retry_given_up).with_exploration(explore).with_frontiers(a.frontiers);
            if let Some(addr) = &a.remote.scene_graph_addr {
                agent = agent.with_graph_server(orchestrator::remote::GraphServer::new(addr, deadline));
            }
            (Box::new(agent) as Box<dyn Agent>, Some(provenance), a.noise.clone())
        }
    };
    let options = EvalOptions {
        benchmark: a.benchmark.to_string(),
        split: a.generated.map_or_else(|| a.split.to_string(), |(first, last)| format!("generated {first}-{last}")),
        seed,
        zero_shot: a.zero_shot,
        commit: COMMIT.to_string(),
        episodes_version: EPISODES_VERSION.to_string(),
        noise,
        policy,
    };
    let pb = progress_bar(episodes.len() as u64, "eval");
    if !progress {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let store = if a.no_db { None } else { Some(orchestrator::Store::open(&a.db)?) };
    let remote_sim = match &a.remote.sim {
        Some(addr) => Some(rt.block_on(sim::grpc::SimulatorClient::connect(addr, std::time::Duration::from_secs(30))).with_context(|| format!("--sim {addr}"))?),
        None => None,
    };
    let simulator: &dyn domain::Simulator = match &remote_sim {
        Some(c) => c,
        None => &service,
    };
    let report = rt.block_on(orchestrator::evaluate_stored(simulator, agent.as_mut(), &episodes, options, store.as_ref(), |done, _| pb.set_position(done as u64)))?;
    pb.finish_and_clear();
    if report.resumed > 0 {
        eprintln!("resumed run {}: {} of {} episodes were already in {}", report.run.as_deref().unwrap_or("?"), report.resumed, episodes.len(), a.db.display());
    }
    Ok(report)
}

/// `A-B`: generated apartments A to B, `1 ≤ A ≤ B ≤ sim::MAX_GENERATED`.
fn parse_apartments(s: &str) -> Result<(u32, u32), String> {
    let (a, b) = s.split_once('-').ok_or_else(|| format!("expected FIRST-LAST (e.g. 2001-2100), got {s:?}"))?;
    let num = |t: &str| t.trim().parse::<u32>().map_err(|e| format!("{t:?}: {e}"));
    let (a, b) = (num(a)?, num(b)?);
    if a == 0 || a > b || b > sim::MAX_GENERATED {
        return Err(format!("expected 1 ≤ FIRST ≤ LAST ≤ {}, got {a}-{b}", sim::MAX_GENERATED));
    }
    Ok((a, b))
}

fn load_episodes_with_progress(store: &SceneStore, b: Benchmark, s: Split, seed: u64) -> anyhow::Result<Vec<domain::Episode>> {
    if seed == DEFAULT_SEED && !matches!(s, Split::Train) {
        return Ok(load_episodes(store, b, s, seed)?);
    }
    let pb = progress_bar(sim::split_scenes(b, s).len() as u64, "generating episodes");
    let eps = generate_episodes(store, b, s, seed, |done, _| pb.set_position(done as u64))?;
    pb.finish_and_clear();
    Ok(eps)
}

#[derive(Args)]
pub struct EpisodesArgs {
    #[arg(long)]
    pub benchmark: Benchmark,
    #[arg(long)]
    pub split: Split,
    #[arg(long, default_value_t = DEFAULT_SEED)]
    pub seed: u64,
    /// Write here instead of stdout.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn episodes(a: EpisodesArgs) -> anyhow::Result<()> {
    let store = SceneStore::new();
    let pb = progress_bar(sim::split_scenes(a.benchmark, a.split).len() as u64, "generating episodes");
    let eps = generate_episodes(&store, a.benchmark, a.split, a.seed, |done, _| pb.set_position(done as u64))?;
    pb.finish_and_clear();
    let text = orchestrator::episodes::to_jsonl(&eps);
    match a.out {
        Some(p) => {
            std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
            eprintln!("wrote {} episodes to {}", eps.len(), p.display());
        }
        None => print!("{text}"),
    }
    Ok(())
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum ServiceKind {
    Simulator,
    SceneGraph,
    Planner,
    Policy,
}

#[derive(Args)]
pub struct ServeArgs {
    /// Which service to serve.
    #[arg(value_enum)]
    pub service: ServiceKind,
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:50051", env = "SAGENAV__SERVE__ADDR")]
    pub addr: String,
    /// Observation-feature cache entries (0 disables).
    #[arg(long, default_value_t = 65_536, env = "SAGENAV__SIMULATOR__CACHE_CAPACITY")]
    pub cache_capacity: usize,
    /// The planner's language model (planner only).
    #[command(flatten)]
    pub llm: crate::plan_cmd::BackendArgs,
    /// Policy only: the checkpoint directory (default: the variant's under `models/policy/`).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Policy only: the variant to serve when no --checkpoint is given (e.g. `hsge,gafn`).
    #[arg(long, default_value = "")]
    pub without: String,
    /// Policy only: the benchmark whose checkpoint to serve when no --checkpoint is given.
    #[arg(long, default_value = "ithor")]
    pub benchmark: Benchmark,
    /// Policy only: sessions idle this many seconds are evicted.
    #[arg(long, default_value_t = 300, env = "SAGENAV__POLICY__IDLE_TIMEOUT_S")]
    pub idle_timeout_s: u64,
    /// Scene graph only: graphs untouched this many seconds are dropped (their client
    /// died mid-episode), when the next graph is made.
    #[arg(long, default_value_t = 300, env = "SAGENAV__SCENE_GRAPH__IDLE_TIMEOUT_S")]
    pub graph_idle_timeout_s: u64,
}

pub fn serve(a: ServeArgs) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(&a.addr).await.with_context(|| format!("binding {}", a.addr))?;
        let addr = listener.local_addr()?;
        match a.service {
            ServiceKind::Simulator => {
                let config = sim::SimulatorConfig { cache_capacity: a.cache_capacity, ..Default::default() };
                let service = std::sync::Arc::new(SimulatorService::new(config));
                tracing::info!(%addr, "simulator serving (gRPC, health, reflection)");
                sim::grpc::serve(listener, service, shutdown_signal()).await?;
            }
            ServiceKind::SceneGraph => {
                let encoder: std::sync::Arc<dyn scenegraph::Embedder> = std::sync::Arc::new(scenegraph::TextEncoder::load_warm()?);
                let config = scenegraph::GraphConfig::default();
                let service = std::sync::Arc::new(scenegraph::GraphService::with_idle_timeout(encoder, config, std::time::Duration::from_secs(a.graph_idle_timeout_s)));
                tracing::info!(%addr, "scene-graph serving (gRPC, health, reflection)");
                scenegraph::grpc::serve(listener, service, config.min_observations, shutdown_signal()).await?;
            }
            ServiceKind::Planner => {
                let encoder: std::sync::Arc<dyn scenegraph::Embedder> = std::sync::Arc::new(scenegraph::TextEncoder::load_warm()?);
                let planner = std::sync::Arc::new(a.llm.planner(encoder)?);
                tracing::info!(%addr, backend = planner.backend_name(), "planner serving (gRPC, health, reflection)");
                planner::grpc::serve(listener, planner, shutdown_signal()).await?;
            }
            ServiceKind::Policy => {
                let without = policy::Without::parse(&a.without).map_err(anyhow::Error::msg)?;
                let dir = a.checkpoint.clone().unwrap_or_else(|| policy::checkpoint::default_dir(a.benchmark.name(), without, false));
                let ck = policy::checkpoint::load(&dir, &candle::Device::Cpu)?;
                tracing::info!(%addr, checkpoint = %dir.display(), variant = %ck.policy.config.without.tag(), sha256 = %ck.sha256, "policy serving (gRPC, health, reflection)");
                let service = policy::grpc::PolicyGrpc::new(Arc::new(ck.policy), ck.sha256, std::time::Duration::from_secs(a.idle_timeout_s));
                policy::grpc::serve(listener, service, shutdown_signal()).await?;
            }
        }
        tracing::info!("shut down");
        anyhow::Ok(())
    })
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        if let Ok(mut s) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            s.recv().await;
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}
