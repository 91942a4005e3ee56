//! `sagenav bench policy`: act latency and throughput for batches of 1, 16 and 64, in
//! process and over loopback gRPC, on inputs recorded from a real episode.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use domain::{Benchmark, Split};
use orchestrator::train::{EpisodeEnv, Harness};
use planner::{LlmCache, Planner, PlannerConfig};
use policy::grpc::PolicyGrpc;
use proto::policy as pb;
use scenegraph::{Embedder, TextEncoder};
use serde_json::json;

#[derive(Args)]
pub struct PolicyBenchArgs {
    /// Checkpoint directory (default: the full iTHOR model; fresh weights if absent —
    /// speed does not depend on the weights' values).
    #[arg(long)]
    pub checkpoint: Option<std::path::PathBuf>,
    /// Seconds to measure each configuration.
    #[arg(long, default_value_t = 3.0)]
    pub seconds: f64,
    #[arg(long, value_delimiter = ',', default_value = "1,16,64")]
    pub batches: Vec<usize>,
    #[arg(long)]
    pub json: bool,
    /// Also write the recorded inputs and this network's outputs on them to a
    /// safetensors file, for checking and timing another implementation of the same
    /// network (`deploy/pytorch/bench_policy.py`).
    #[arg(long, value_name = "FILE")]
    pub export: Option<std::path::PathBuf>,
    /// Before each in-process call, untimed, write this many MiB of other memory, as a
    /// control loop's rendering and perception do between two acts: the network's
    /// weights (4.5 MB in f16, 9 MB with `--weights f32`) are then read from farther
    /// than the cache. 0: off.
    #[arg(long, default_value_t = 0)]
    pub evict_mb: usize,
    /// What the products read: the weights in f16, as a loaded checkpoint runs
    /// (`policy::f16_weights`), or the same values in f32, through candle's products.
    #[arg(long, value_enum, default_value_t = Weights::F16)]
    pub weights: Weights,
}

/// How the measured network holds its weights (`--weights`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Weights {
    F16,
    F32,
}

/// The `q` quantile of `v` (sorted in place), nearest rank; 0 for no samples.
pub(crate) fn pct(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() { 0.0 } else { v[((v.len() - 1) as f64 * q).round() as usize] }
}

/// One measured configuration: per-call latencies over `seconds`.
fn measure(seconds: f64, call: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<Vec<f64>> {
    measure_after(seconds, || {}, call)
}

/// [`measure`], running `before` untimed ahead of every call.
fn measure_after(seconds: f64, mut before: impl FnMut(), mut call: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<Vec<f64>> {
    call()?; // warm-up
    let mut lat = Vec::new();
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < seconds || lat.len() < 5 {
        before();
        let t = Instant::now();
        call()?;
        lat.push(t.elapsed().as_secs_f64() * 1000.0);
    }
    Ok(lat)
}

fn row(transport: &str, batch: usize, mut lat: Vec<f64>) -> serde_json::Value {
    let mean = lat.iter().sum::<f64>() / lat.len() as f64;
    json!({
        "transport": transport,
        "batch": batch,
        "p50_ms": (pct(&mut lat, 0.5) * 1000.0).round() / 1000.0,
        "p99_ms": (pct(&mut lat, 0.99) * 1000.0).round() / 1000.0,
        "steps_per_sec": (batch as f64 * 1000.0 / mean).round(),
    })
}

/// The checkpoint asked for, or else the full iTHOR model, or else, where `fresh_ok`
/// (a network's speed does not depend on its weights' values), fresh weights of the
/// default network, rounded to f16 as a checkpoint stores them; and what it was.
/// Without `fresh_ok` a default checkpoint that does not load is an error: what
/// episodes do depends on it. The network runs as a loaded checkpoint does, on f16
/// weights, or with `Weights::F32` on the same values in f32.
pub fn load_or_fresh(checkpoint: Option<&std::path::Path>, weights: Weights, fresh_ok: bool) -> anyhow::Result<(policy::Policy, String)> {
    let dev = candle::Device::Cpu;
    let dir = checkpoint.map(std::path::Path::to_path_buf).unwrap_or_else(|| policy::checkpoint::default_dir("ithor", policy::Without::default(), false));
    let (config, vars, what) = match policy::checkpoint::load(&dir, &dev) {
        Ok(ck) if weights == Weights::F16 => return Ok((ck.policy, format!("{} (sha256 {})", dir.display(), &ck.sha256[..12]))),
        Ok(ck) => (ck.policy.config.clone(), ck.vars, format!("{} (sha256 {}), in f32", dir.display(), &ck.sha256[..12])),
        Err(e) if checkpoint.is_none() && fresh_ok => {
            eprintln!("{e}; measuring fresh weights of the default network");
            let (net, vars) = policy::fresh(policy::PolicyConfig { embed_dim: 384, ..Default::default() }, &dev, 0)?;
            for var in vars.all_vars() {
                var.set(&var.as_tensor().to_dtype(candle::DType::F16)?.to_dtype(candle::DType::F32)?)?;
            }
            (net.config, vars, "fresh".to_string())
        }
        Err(e) if checkpoint.is_none() => anyhow::bail!("{e}; set SAGENAV_MODELS to the checkout's models/ or pass --checkpoint"),
        Err(e) => return Err(e.into()),
    };
    let mut net = policy::Policy::new(config, candle_nn::VarBuilder::from_varmap(&vars, candle::DType::F32, &dev))?;
    match weights {
        Weights::F16 => net.compact()?,
        Weights::F32 => net.freeze()?,
    }
    Ok((net, what))
}


type Recorded = (Vec<f32>, policy::GraphInput, policy::WaypointInput, policy::Memory);

/// `--export`: sample `i`'s inputs as `visual.i` `(cells, visual_dim)`, `nodes.i` `(n,
/// node_dim)`, `levels.i` `(n)` (object 0, group 1, room 2), `edges.i` `(e, 3)` (from, to,
/// relation: near 0, child-of 1, parent-of 2), `waypoint.i`, `last_action.i` and
/// `ego_map.i` (the memory's features); and what this network computes on them, each from
/// the initial state: `single.logits`/`single.value` stepping every sample alone,
/// `batch.logits` all of them as one batch, and `sequence.logits` all of them in order as
/// one episode, the recurrent state carried.
fn export(path: &std::path::Path, net: &policy::Policy, inputs: &[Recorded]) -> anyhow::Result<()> {
    use candle::Tensor;
    let dev = net.device();
    let c = &net.config;
    let mut t = std::collections::HashMap::new();
    for (i, (visual, graph, waypoint, memory)) in inputs.iter().enumerate() {
        let n = graph.nodes.len();
        t.insert(format!("visual.{i}"), Tensor::from_slice(visual, (policy::CELLS, c.visual_dim()), dev)?);
        let x: Vec<f32> = graph.nodes.iter().flat_map(|v| v.x.iter().copied()).collect();
        t.insert(format!("nodes.{i}"), Tensor::from_vec(x, (n, c.node_dim()), dev)?);
        let levels: Vec<i64> = graph.nodes.iter().map(|v| policy::hsge::level_index(v.level) as i64).collect();
        t.insert(format!("levels.{i}"), Tensor::from_vec(levels, n, dev)?);
        let edges: Vec<i64> = graph.edges.iter().flat_map(|&(from, to, r)| [from as i64, to as i64, r.index() as i64]).collect();
        t.insert(format!("edges.{i}"), Tensor::from_vec(edges, (graph.edges.len(), 3), dev)?);
        t.insert(format!("waypoint.{i}"), Tensor::from_slice(&waypoint.x, c.node_dim(), dev)?);
        t.insert(format!("last_action.{i}"), Tensor::from_slice(&memory.last.features()[..], policy::LAST_ACTION_DIM, dev)?);
        t.insert(format!("ego_map.{i}"), Tensor::from_slice(&memory.map.features()[..], policy::EGO_MAP_DIM, dev)?);
    }
    let steps: Vec<policy::StepInput<'_>> = inputs.iter().map(|x| (x.0.as_slice(), &x.1, &x.2, x.3)).collect();
    let fresh = net.initial_state()?;
    let (mut logits, mut values) = (Vec::new(), Vec::new());
    for s in &steps {
        let o = net.step_batch(std::slice::from_ref(s), &[&fresh])?.remove(0);
        logits.push(o.logits);
        values.push(o.value);
    }
    t.insert("single.logits".into(), Tensor::cat(&logits, 0)?);
    t.insert("single.value".into(), Tensor::cat(&values, 0)?);
    let batch = net.step_batch(&steps, &vec![&fresh; steps.len()])?;
    t.insert("batch.logits".into(), Tensor::cat(&batch.iter().map(|o| o.logits.clone()).collect::<Vec<_>>(), 0)?);
    let mut state = fresh;
    let mut seq = Vec::new();
    for s in &steps {
        let o = net.step_batch(std::slice::from_ref(s), &[&state])?.remove(0);
        seq.push(o.logits);
        state = o.state;
    }
    t.insert("sequence.logits".into(), Tensor::cat(&seq, 0)?);
    candle::safetensors::save(&t, path)?;
    Ok(())
}

pub fn policy_bench(a: PolicyBenchArgs) -> anyhow::Result<()> {
    let (net, weights) = load_or_fresh(a.checkpoint.as_deref(), a.weights, true)?;
    let net = Arc::new(net);
    // Real inputs: the first steps of expert-driven validation episodes.
    let sim = sim::SimulatorService::default();
    let enc: Arc<dyn Embedder> = Arc::new(TextEncoder::load_default().context("loading MiniLM (run `sagenav models fetch`)")?);
    let planner = Planner::new(None, enc.clone(), Arc::new(LlmCache::memory()), PlannerConfig::default());
    let h = Harness { sim: &sim, encoder: &enc, planner: &planner, without: net.config.without, explore: net.config.explore };
    let eps = orchestrator::load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, orchestrator::DEFAULT_SEED)?;
    let mut inputs = Vec::new();
    for ep in eps.iter().step_by(7) {
        let mut env = EpisodeEnv::new(h, ep)?;
        while !env.done && inputs.len() < 64 {
            let s = env.observe()?;
            env.step(s.expert);
            inputs.push((s.visual, s.graph, s.waypoint, s.memory));
        }
        if inputs.len() >= 64 {
            break;
        }
    }
    anyhow::ensure!(!inputs.is_empty(), "no validation episode gave an input to measure on");
    if let Some(path) = &a.export {
        export(path, &net, &inputs).with_context(|| format!("--export {}", path.display()))?;
        eprintln!("wrote {} inputs and the network's outputs on them to {}", inputs.len(), path.display());
    }
    let mean_nodes = inputs.iter().map(|i| i.1.nodes.len()).sum::<usize>() as f64 / inputs.len() as f64;
    let c = &net.config;
    let dims = json!({
        "visual": [policy::CELLS, c.visual_dim()], "node_dim": c.node_dim(), "hidden": c.hidden, "e_w": c.e_w_dim,
        "fusion": c.fusion_width, "fused": c.fused_dim, "lstm": c.lstm_dim, "variant": c.without.tag(),
        "mean_graph_nodes": (mean_nodes * 10.0).round() / 10.0, "weights": weights,
        "threads": std::env::var("CANDLE_NUM_THREADS").unwrap_or_default(),
        "matmul_threads": std::env::var("RAYON_NUM_THREADS").unwrap_or_default(),
        "evict_mb": a.evict_mb,
        "f16_products": format!("{} of {}", net.f16_products().0, net.f16_products().1),
        "build": crate::bench::build_info(),
    });
    let mut rows = Vec::new();
    for &b in &a.batches {
        let batch: Vec<policy::StepInput<'_>> = (0..b).map(|i| {
            let x = &inputs[i % inputs.len()];
            (x.0.as_slice(), &x.1, &x.2, x.3)
        }).collect();
        let mut states: Vec<policy::Recurrent> = (0..b).map(|_| net.initial_state()).collect::<candle::Result<_>>()?;
        let mut other = vec![0u8; a.evict_mb << 20];
        let mut round = 0u8;
        let lat = measure_after(a.seconds, || {
            round = round.wrapping_add(1);
            other.iter_mut().step_by(64).for_each(|x| *x = round);
            std::hint::black_box(&other);
        }, || {
            let refs: Vec<&policy::Recurrent> = states.iter().collect();
            let outs = net.step_batch(&batch, &refs)?;
            states = outs.into_iter().map(|o| o.state).collect();
            Ok(())
        })?;
        rows.push(row("inproc", b, lat));
    }
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let grpc: anyhow::Result<(Vec<serde_json::Value>, serde_json::Value)> = rt.block_on(async {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let service = PolicyGrpc::new(net.clone(), String::new(), Duration::from_secs(600));
        let server = tokio::spawn(policy::grpc::serve(listener, service, async { let _ = rx.await; }));
        let mut client = pb::policy_client::PolicyClient::connect(format!("http://{addr}")).await?.max_decoding_message_size(policy::grpc::MAX_REQUEST_BYTES).max_encoding_message_size(policy::grpc::MAX_REQUEST_BYTES);
        // What a call costs beyond the network: an empty round trip (Info), and
        // encoding plus decoding one batch-1 request in memory.
        let x = &inputs[0];
        let one = pb::ActRequest { session_id: 1, input: Some(policy::grpc::input_to_wire(&x.0, &x.1, &x.2, x.3)), sample: false };
        let mut empty = Vec::new();
        let t0 = Instant::now();
        while t0.elapsed().as_secs_f64() < a.seconds.min(1.0) || empty.len() < 5 {
            let t = Instant::now();
            client.info(pb::InfoRequest {}).await?;
            empty.push(t.elapsed().as_secs_f64() * 1000.0);
        }
        let mut codec = measure(a.seconds.min(1.0), || {
            let bytes = prost::Message::encode_to_vec(&one);
            let back = <pb::ActRequest as prost::Message>::decode(bytes.as_slice())?;
            anyhow::ensure!(back.session_id == one.session_id, "the request did not survive a round trip");
            Ok(())
        })?;
        let overhead = json!({
            "request_bytes": prost::Message::encoded_len(&one),
            "empty_call_ms": { "p50": (pct(&mut empty, 0.5) * 1000.0).round() / 1000.0, "p99": (pct(&mut empty, 0.99) * 1000.0).round() / 1000.0 },
            "encode_decode_ms": { "p50": (pct(&mut codec, 0.5) * 1000.0).round() / 1000.0 },
        });
        let mut out = Vec::new();
        for &b in &a.batches {
            let mut ids = Vec::new();
            for _ in 0..b {
                ids.push(client.open_session(pb::OpenSessionRequest {}).await?.into_inner().session_id);
            }
            let reqs: Vec<pb::ActRequest> = ids.iter().enumerate().map(|(i, &id)| {
                let x = &inputs[i % inputs.len()];
                pb::ActRequest { session_id: id, input: Some(policy::grpc::input_to_wire(&x.0, &x.1, &x.2, x.3)), sample: false }
            }).collect();
            // Measure on the runtime's own clock: each call awaited in turn.
            reqs.first().context("empty batch")?;
            let mut lat = Vec::new();
            let t0 = Instant::now();
            let mut warm = true;
            while t0.elapsed().as_secs_f64() < a.seconds || lat.len() < 5 {
                let t = Instant::now();
                if b == 1 {
                    client.act(reqs[0].clone()).await?;
                } else {
                    client.act_batch(pb::ActBatchRequest { requests: reqs.clone() }).await?;
                }
                if !warm {
                    lat.push(t.elapsed().as_secs_f64() * 1000.0);
                }
                warm = false;
            }
            for id in ids {
                client.close_session(pb::CloseSessionRequest { session_id: id }).await?;
            }
            out.push(row("grpc", b, lat));
        }
        let _ = tx.send(());
        server.await??;
        Ok((out, overhead))
    });
    let (grpc_rows, overhead) = grpc?;
    rows.extend(grpc_rows);
    if a.json {
        println!("{}", serde_json::to_string(&json!({ "dimensions": dims, "grpc_overhead": overhead, "results": rows }))?);
    } else {
        println!("policy act: {dims}\ngRPC overhead: {overhead}\n");
        println!("| transport | batch | p50 ms | p99 ms | steps/s |\n|---|---|---|---|---|");
        for r in &rows {
            println!("| {} | {} | {} | {} | {} |", r["transport"].as_str().unwrap_or(""), r["batch"], r["p50_ms"], r["p99_ms"], r["steps_per_sec"]);
        }
    }
    Ok(())
}
