//! The policy network: F_v → (HSGE, GAFN) → 2-layer LSTM → policy over the six actions
//! and a value, with the Table IV ablation switches.
//!
//! Without HSGE, E_w is the waypoint's own projection and GAFN attends over that one
//! token plus a learned null token (so attention still has two keys). Without GAFN, the
//! mean visual projection and E_w are concatenated and projected to the same 64-D.
//! Without H-GP the waypoint is the target category's embedding at no position (the
//! caller builds it with [`crate::WaypointInput::target_only`]); the network is the same.

use candle::{DType, Device, Module, Result, Tensor, D};
use candle_nn::rnn::LSTMState;
use candle_nn::VarBuilder;

use crate::f16_weights::{linear, Dense};
use serde::{Deserialize, Serialize};

use crate::gafn::{Gafn, GafnConfig, CELL_CODE};
use crate::hsge::Hsge;
use crate::lstm::Lstm;
use crate::input::{GraphInput, Memory, WaypointInput, CELLS, CELL_STATS, EGO_MAP_DIM, LAST_ACTION_DIM, POS_DIM};

/// The modules a variant goes without (Table IV; combinable).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Without {
    pub hgp: bool,
    pub hsge: bool,
    pub gafn: bool,
    pub unseen: bool,
}

impl Without {
    /// Parses `--without hgp,hsge,gafn,unseen` (empty: the full model).
    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        let mut w = Without::default();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            match part {
                "hgp" => w.hgp = true,
                "hsge" => w.hsge = true,
                "gafn" => w.gafn = true,
                "unseen" => w.unseen = true,
                other => return Err(format!("--without takes hgp, hsge, gafn or unseen, got {other:?}")),
            }
        }
        Ok(w)
    }

    /// Whether this variant has its own checkpoint: a different network (without HSGE or
    /// GAFN) or the same one trained differently (without H-GP, on the target's embedding
    /// in place of waypoints). Only `unseen`, a switch of the planner, shares the full
    /// model's weights.
    pub fn own_checkpoint(&self) -> bool {
        self.hgp || self.hsge || self.gafn
    }

    /// The checkpoint name suffix: `full`, `no-hsge`, `no-hsge-gafn`, …
    pub fn tag(&self) -> String {
        let parts: Vec<&str> = [(self.hgp, "hgp"), (self.hsge, "hsge"), (self.gafn, "gafn"), (self.unseen, "unseen")].iter().filter(|p| p.0).map(|p| p.1).collect();
        if parts.is_empty() { "full".into() } else { format!("no-{}", parts.join("-")) }
    }
}

/// Dimensions and switches; serialized beside each checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyConfig {
    /// Embedding width of the text/visual encoder (MiniLM: 384).
    pub embed_dim: usize,
    /// HSGE hidden width and R-GCN depth.
    pub hidden: usize,
    pub rgcn_layers: usize,
    /// E_w width (64 in the paper).
    pub e_w_dim: usize,
    /// GAFN width (128) and output (64).
    pub fusion_width: usize,
    pub fused_dim: usize,
    /// LSTM width (two layers).
    pub lstm_dim: usize,
    pub dropout: f32,
    pub eta: f64,
    pub kappa: f64,
    pub without: Without,
    /// Whether the network reads F_v's reach channel (`input::target_reach`). Networks
    /// trained before it (their config lacks the field) read the first four statistics.
    #[serde(default)]
    pub reach: bool,
    /// Whether the LSTM also reads the previous action and whether it had an effect
    /// ([`crate::LastAction`]; `train --last-action`). Off by default, so that configurations
    /// written before it existed load as they were; the committed iTHOR checkpoint reads it.
    #[serde(default)]
    pub last_action: bool,
    /// Whether the LSTM also reads the agent's egocentric map ([`crate::EgoMap`]; `train
    /// --ego-map`), through one ReLU layer to [`EGO_MAP_CODE`] values. Off by default,
    /// as `last_action`.
    #[serde(default)]
    pub ego_map: bool,
    /// Whether the network was trained with the navigator's exploration (`train
    /// --explore`: frontier waypoints once the plan runs out, visited groups not planned
    /// again). Not a change of shape: it says which waypoints the network learned to
    /// follow, so evaluation turns the same exploration on. Off by default, as `last_action`.
    #[serde(default)]
    pub explore: bool,
}

/// Width of the ego map's code in the LSTM's input.
pub const EGO_MAP_CODE: usize = 64;

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig { embed_dim: 384, hidden: 128, rgcn_layers: 3, e_w_dim: 64, fusion_width: 128, fused_dim: 64, lstm_dim: 256, dropout: 0.1, eta: 0.5, kappa: 2.0, without: Without::default(), reach: true, last_action: false, ego_map: false, explore: false }
    }
}

impl PolicyConfig {
    /// Node input width `[f_i; ψ(p_i)]`: 416 with MiniLM (the paper's CLIP gives 544).
    pub fn node_dim(&self) -> usize {
        self.embed_dim + POS_DIM
    }

    /// Visual cell width as given: the embedding plus every cell statistic.
    pub fn visual_dim(&self) -> usize {
        self.embed_dim + CELL_STATS
    }

    /// Visual cell width the network reads: without the reach channel, the last
    /// statistic is dropped.
    pub fn net_visual_dim(&self) -> usize {
        self.embed_dim + CELL_STATS - usize::from(!self.reach)
    }

    /// The LSTM's input width: fused features, E_w and, when read, the last action and
    /// the ego map's code.
    pub fn lstm_input_dim(&self) -> usize {
        self.fused_dim + self.e_w_width() + if self.last_action { LAST_ACTION_DIM } else { 0 } + if self.ego_map { EGO_MAP_CODE } else { 0 }
    }

    /// E_w's width: HSGE's output, or without HSGE its stand-in's (`hidden`).
    pub fn e_w_width(&self) -> usize {
        if self.without.hsge { self.hidden } else { self.e_w_dim }
    }
}

/// Recurrent state of one episode.
#[derive(Clone)]
pub struct Recurrent {
    pub layers: [LSTMState; 2],
}

impl Recurrent {
    /// The same state cut from the graph that computed it: truncated backpropagation
    /// through time starts the next window from it.
    pub fn detach(&self) -> Recurrent {
        Recurrent { layers: self.layers.clone().map(|l| LSTMState { h: l.h.detach(), c: l.c.detach() }) }
    }
}

/// One step's outputs.
pub struct StepOut {
    /// Action logits, `(1, 6)`.
    pub logits: Tensor,
    /// State value, `(1, 1)`.
    pub value: Tensor,
    pub state: Recurrent,
}

pub struct Policy {
    pub config: PolicyConfig,
    hsge: Option<Hsge>,
    waypoint_only: Option<Dense>,
    null_token: Option<Tensor>,
    gafn: Option<Gafn>,
    concat: Option<(Dense, Dense)>,
    ego_map: Option<Dense>,
    lstm: [Lstm; 2],
    pi: Dense,
    v: Dense,
    dev: Device,
}

/// One sample's inputs: F_v (`CELLS × visual_dim`, row-major), the graph, the waypoint
/// and the episode's memory (its last action is read only by networks with
/// [`PolicyConfig::last_action`], its map only by those with [`PolicyConfig::ego_map`]).
pub type StepInput<'a> = (&'a [f32], &'a GraphInput, &'a WaypointInput, Memory);

/// The six actions in logit order (`domain::Action::ALL`).
pub const ACTIONS: usize = 6;

impl Policy {
    pub fn new(config: PolicyConfig, vb: VarBuilder) -> Result<Self> {
        let c = &config;
        let dev = vb.device().clone();
        let (hsge, waypoint_only, null_token) = if c.without.hsge {
            let null = vb.get_with_hints((1, c.hidden), "null_token", candle_nn::init::DEFAULT_KAIMING_NORMAL)?;
            (None, Some(linear(c.node_dim(), c.hidden, vb.pp("waypoint_only"))?), Some(null))
        } else {
            (Some(Hsge::new(c.node_dim(), c.hidden, c.rgcn_layers, c.e_w_dim, c.dropout, vb.pp("hsge"))?), None, None)
        };
        // Without HSGE, E_w is the waypoint projection's width.
        let e_w_dim = c.e_w_width();
        let (gafn, concat) = if c.without.gafn {
            (None, Some((linear(c.net_visual_dim(), CELL_CODE, vb.pp("concat_visual"))?, linear(CELLS * CELL_CODE + e_w_dim, c.fused_dim, vb.pp("concat_out"))?)))
        } else {
            let g = GafnConfig { visual_dim: c.net_visual_dim(), cells: CELLS, token_dim: c.hidden, e_w_dim, width: c.fusion_width, out: c.fused_dim, eta: c.eta, kappa: c.kappa };
            (Some(Gafn::new(&g, vb.pp("gafn"))?), None)
        };
        let ego_map = if c.ego_map { Some(linear(EGO_MAP_DIM, EGO_MAP_CODE, vb.pp("ego_map"))?) } else { None };
        let l0 = Lstm::new(c.lstm_input_dim(), c.lstm_dim, vb.pp("lstm0"))?;
        let l1 = Lstm::new(c.lstm_dim, c.lstm_dim, vb.pp("lstm1"))?;
        Ok(Policy { hsge, waypoint_only, null_token, gafn, concat, ego_map, lstm: [l0, l1], pi: linear(c.lstm_dim, ACTIONS, vb.pp("pi"))?, v: linear(c.lstm_dim, 1, vb.pp("v"))?, config, dev })
    }

    pub fn device(&self) -> &Device {
        &self.dev
    }

    /// The state an episode starts from.
    pub fn initial_state(&self) -> Result<Recurrent> {
        Ok(Recurrent { layers: [self.lstm[0].zero_state(1)?, self.lstm[1].zero_state(1)?] })
    }

    /// The LSTM's input for one step, `(1, lstm_input_dim)`: HSGE and GAFN (or their
    /// ablation stand-ins) over one sample, and the last action if the network reads it.
    pub fn features(&self, input: StepInput<'_>, train: bool) -> Result<Tensor> {
        self.features_batch(&[input], train)
    }

    /// The LSTM's inputs for many samples at once, `(B, lstm_input_dim)`: the encoders
    /// run once over the whole batch (graphs padded to the largest).
    pub fn features_batch(&self, inputs: &[StepInput<'_>], train: bool) -> Result<Tensor> {
        let c = &self.config;
        let b = inputs.len();
        if b == 0 {
            candle::bail!("features of an empty batch");
        }
        for (visual, graph, waypoint, _) in inputs {
            if visual.len() != CELLS * c.visual_dim() {
                candle::bail!("visual has {} values, expected {} × {}", visual.len(), CELLS, c.visual_dim());
            }
            if waypoint.x.len() != c.node_dim() {
                candle::bail!("waypoint has width {}, expected {}", waypoint.x.len(), c.node_dim());
            }
            if let Some(n) = graph.nodes.iter().find(|n| n.x.len() != c.node_dim()) {
                candle::bail!("a graph node has width {}, expected {}", n.x.len(), c.node_dim());
            }
        }
        let visual: Vec<f32> = inputs.iter().flat_map(|(v, _, _, _)| v.iter().copied()).collect();
        let mut f_v = Tensor::from_vec(visual, (b, CELLS, c.visual_dim()), &self.dev)?;
        if c.net_visual_dim() < c.visual_dim() {
            f_v = f_v.narrow(2, 0, c.net_visual_dim())?.contiguous()?;
        }
        let waypoints: Vec<&WaypointInput> = inputs.iter().map(|(_, _, w, _)| *w).collect();
        let (e_w, tokens) = match (&self.hsge, &self.waypoint_only, &self.null_token) {
            (Some(h), _, _) => {
                let graphs: Vec<&GraphInput> = inputs.iter().map(|(_, g, _, _)| *g).collect();
                let o = h.forward_batch(&graphs, &waypoints, &self.dev, train)?;
                (o.e_w, o.tokens)
            }
            (None, Some(w), Some(null)) => {
                let wx: Vec<f32> = waypoints.iter().flat_map(|w| w.x.iter().copied()).collect();
                let x = w.forward(&Tensor::from_vec(wx, (b, c.node_dim()), &self.dev)?)?; // (B, hidden)
                let toks = Tensor::cat(&[&x.unsqueeze(1)?, &null.unsqueeze(0)?.broadcast_as((b, 1, c.hidden))?.contiguous()?], 1)?;
                (x, toks)
            }
            _ => candle::bail!("policy built without an encoder"),
        };
        let fused = match (&self.gafn, &self.concat) {
            (Some(g), _) => g.forward(&f_v, &tokens, &e_w)?.fused,
            (None, Some((vis, out))) => {
                let v = vis.forward(&f_v)?.reshape((b, ()))?;
                out.forward(&Tensor::cat(&[&v, &e_w], D::Minus1)?)?
            }
            _ => candle::bail!("policy built without a fusion"),
        };
        let mut parts = vec![fused, e_w];
        if c.last_action {
            let last: Vec<f32> = inputs.iter().flat_map(|(_, _, _, m)| m.last.features()).collect();
            parts.push(Tensor::from_vec(last, (b, LAST_ACTION_DIM), &self.dev)?);
        }
        if let Some(enc) = &self.ego_map {
            let map: Vec<f32> = inputs.iter().flat_map(|(_, _, _, m)| m.map.features()).collect();
            parts.push(enc.forward(&Tensor::from_vec(map, (b, EGO_MAP_DIM), &self.dev)?)?.relu()?);
        }
        Tensor::cat(&parts, D::Minus1)
    }

    /// Stacks the encoder's weights once: for a network that will only be run (a loaded
    /// checkpoint). Training a frozen network would not reach its graph encoder.
    pub fn freeze(&mut self) -> Result<()> {
        match &mut self.hsge {
            Some(h) => h.freeze(),
            None => Ok(()),
        }
    }

    /// [`Policy::freeze`], and every product's weights kept in f16 where they are f16
    /// values, as a checkpoint's are (`crate::f16_weights`): half the bytes a step reads, the
    /// same values. For a network that will only be run.
    pub fn compact(&mut self) -> Result<()> {
        if let Some(h) = &mut self.hsge {
            h.compact()?;
        }
        if let Some(g) = &mut self.gafn {
            g.compact()?;
        }
        if let Some((a, b)) = &mut self.concat {
            a.compact()?;
            b.compact()?;
        }
        for d in self.waypoint_only.iter_mut().chain(self.ego_map.iter_mut()).chain([&mut self.pi, &mut self.v]) {
            d.compact()?;
        }
        for l in &mut self.lstm {
            l.compact()?;
        }
        Ok(())
    }

    /// Of the weight products a step runs, how many read f16 weights ([`Policy::compact`])
    /// and how many there are (each LSTM layer counts two).
    pub fn f16_products(&self) -> (usize, usize) {
        let mut parts = vec![self.hsge.as_ref().map_or((0, 0), Hsge::f16_products), self.gafn.as_ref().map_or((0, 0), Gafn::f16_products)];
        let dense = self.concat.iter().flat_map(|(a, b)| [a, b]).chain(&self.waypoint_only).chain(&self.ego_map).chain([&self.pi, &self.v]);
        parts.extend(dense.map(|d| (usize::from(d.in_f16()), 1)));
        parts.extend(self.lstm.iter().map(|l| (2 * usize::from(l.in_f16()), 2)));
        parts.iter().fold((0, 0), |(h, n), (a, b)| (h + a, n + b))
    }

    /// Unrolls the recurrent core over one episode's precomputed inputs `x`, `(T, fused +
    /// e_w)`, from `state`, for training: the logits `(T, 6)`, the values `(T, 1)` and the
    /// final state, all differentiable.
    pub fn unroll(&self, x: &Tensor, state: &Recurrent) -> Result<(Tensor, Tensor, Recurrent)> {
        let (h0, s0) = self.lstm[0].sequence(x, &state.layers[0])?;
        let (h1, s1) = self.lstm[1].sequence(&h0, &state.layers[1])?;
        Ok((self.pi.forward(&h1)?, self.v.forward(&h1)?, Recurrent { layers: [s0, s1] }))
    }

    /// The recurrent core and the heads over a batch: `x` is `(B, fused + e_w)`, one
    /// state per row (each `(1, lstm)`).
    /// Outside training the outputs are detached: a state carried from step to step
    /// would otherwise keep every earlier step's backward graph alive.
    fn core(&self, x: &Tensor, states: &[&Recurrent], train: bool) -> Result<Vec<StepOut>> {
        let stack = |layer: usize, h: bool| -> Result<Tensor> {
            let parts: Vec<&Tensor> = states.iter().map(|s| if h { &s.layers[layer].h } else { &s.layers[layer].c }).collect();
            Tensor::cat(&parts, 0)
        };
        let s0 = LSTMState { h: stack(0, true)?, c: stack(0, false)? };
        let s1 = LSTMState { h: stack(1, true)?, c: stack(1, false)? };
        let s0 = self.lstm[0].step(x, &s0)?;
        let s1 = self.lstm[1].step(&s0.h, &s1)?;
        let (logits, value) = (self.pi.forward(&s1.h)?, self.v.forward(&s1.h)?);
        (0..states.len())
            .map(|i| {
                let row = |t: &Tensor| -> Result<Tensor> {
                    let r = t.narrow(0, i, 1)?;
                    Ok(if train { r } else { r.detach() })
                };
                Ok(StepOut {
                    logits: row(&logits)?,
                    value: row(&value)?,
                    state: Recurrent { layers: [LSTMState { h: row(&s0.h)?, c: row(&s0.c)? }, LSTMState { h: row(&s1.h)?, c: row(&s1.c)? }] },
                })
            })
            .collect()
    }

    /// One control step of one episode.
    pub fn step(&self, input: StepInput<'_>, state: &Recurrent, train: bool) -> Result<StepOut> {
        let x = self.features(input, train)?;
        Ok(self.core(&x, &[state], train)?.remove(0))
    }

    /// One step of many episodes, everything batched (inference; dropout off).
    ///
    /// With more than one matmul thread (`RAYON_NUM_THREADS`), the encoders run over
    /// that many contiguous parts of the batch at once, one part per thread, and the
    /// recurrent core over the whole. The encoders' products are too small for gemm to
    /// share them out well: with two threads, a batch of 16 took 14.2–15.7 ms as one
    /// batch and takes 9.3–9.7 ms in two parts (16.6–17.6 ms on one thread; `bench
    /// policy`, session 34). The parts give the numbers one batch gives.
    pub fn step_batch(&self, inputs: &[StepInput<'_>], states: &[&Recurrent]) -> Result<Vec<StepOut>> {
        use rayon::prelude::*;
        if inputs.len() != states.len() {
            candle::bail!("{} inputs but {} states", inputs.len(), states.len());
        }
        if inputs.is_empty() {
            return Ok(Vec::new());
        }
        let parts = rayon::current_num_threads().min(inputs.len());
        let x = if parts > 1 {
            let xs = inputs.par_chunks(inputs.len().div_ceil(parts)).map(|part| self.features_batch(part, false)).collect::<Result<Vec<_>>>()?;
            Tensor::cat(&xs, 0)?
        } else {
            self.features_batch(inputs, false)?
        };
        self.core(&x, states, false)
    }

    /// A zero F_v of the right size (for tests and warm-up).
    pub fn blank_visual(&self) -> Vec<f32> {
        vec![0.0; CELLS * self.config.visual_dim()]
    }
}

/// The index a uniform draw `u ∈ [0, 1)` selects from a probability vector.
pub fn sample_index(probs: &[f32], u: f32) -> usize {
    let mut acc = 0.0;
    probs
        .iter()
        .position(|p| {
            acc += p;
            u < acc
        })
        .unwrap_or(probs.len().saturating_sub(1))
}

/// The action probabilities from a step's `[1, ACTIONS]` logits.
pub fn probabilities(logits: &Tensor) -> Result<Vec<f32>> {
    candle_nn::ops::softmax(logits, 1)?.flatten_all()?.to_vec1()
}


/// A freshly initialized policy and its variables (for training or tests). The same
/// seed gives the same weights: see [`seeded`].
pub fn fresh(config: PolicyConfig, dev: &Device, seed: u64) -> Result<(Policy, candle_nn::VarMap)> {
    let vm = candle_nn::VarMap::new();
    let policy = Policy::new(config, seeded(&vm, seed, dev))?;
    Ok((policy, vm))
}

/// A `VarBuilder` that creates missing variables in `vars` from a seeded generator,
/// with the distribution each layer asks for (candle's `Init`). candle cannot seed its
/// CPU generator, so without this two fresh networks differ, and so would any result
/// that depends on initial weights. Each variable's draw is seeded by its name, so it
/// does not depend on the order layers are built in.
pub fn seeded(vars: &candle_nn::VarMap, seed: u64, dev: &Device) -> VarBuilder<'static> {
    VarBuilder::from_backend(Box::new(SeededVars { vars: vars.clone(), seed }), DType::F32, dev.clone())
}

struct SeededVars {
    vars: candle_nn::VarMap,
    seed: u64,
}

impl candle_nn::var_builder::SimpleBackend for SeededVars {
    fn get(&self, shape: candle::Shape, name: &str, init: candle_nn::Init, dtype: DType, dev: &Device) -> Result<Tensor> {
        use candle_nn::init::{Init, NormalOrUniform};
        use rand::{RngExt, SeedableRng};
        let mut data = self.vars.data().lock().expect("variable map lock poisoned");
        if let Some(v) = data.get(name) {
            if v.shape() != &shape {
                candle::bail!("shape mismatch on {name}: {shape:?} <> {:?}", v.shape());
            }
            return Ok(v.as_tensor().clone());
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.seed ^ sim::fnv1a(name.as_bytes()));
        let n = shape.elem_count();
        let mut normal = |mean: f64, std: f64| -> Vec<f32> {
            (0..n)
                .map(|_| {
                    // Box–Muller.
                    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(f64::MIN_POSITIVE), rng.random());
                    (mean + std * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
                })
                .collect()
        };
        let values: Vec<f32> = match init {
            Init::Const(c) => vec![c as f32; n],
            Init::Randn { mean, stdev } => normal(mean, stdev),
            Init::Uniform { lo, up } => (0..n).map(|_| rng.random_range(lo..up) as f32).collect(),
            Init::Kaiming { dist, fan, non_linearity } => {
                let std = non_linearity.gain() / (fan.for_shape(&shape) as f64).sqrt();
                match dist {
                    NormalOrUniform::Uniform => {
                        let b = 3f64.sqrt() * std;
                        (0..n).map(|_| rng.random_range(-b..b) as f32).collect()
                    }
                    NormalOrUniform::Normal => normal(0.0, std),
                }
            }
        };
        let var = candle::Var::from_tensor(&Tensor::from_vec(values, shape, dev)?.to_dtype(dtype)?)?;
        let t = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> Result<Tensor> {
        candle::bail!("{name}: a seeded builder creates variables, it cannot look one up without its shape")
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.vars.data().lock().expect("variable map lock poisoned").contains_key(name)
    }
}
