//! HSGE, the hierarchical scene-graph encoder (SAGE-Nav §IV-C, DESIGN.md §6).
//!
//! Per level (object, group, room) a 3-layer R-GCN — conv → LayerNorm → ReLU → Dropout —
//! with the residual `W_res·x_v`. Each level's encoder passes messages over the whole
//! compact subgraph, every relation type with its own weights (Near, ChildOf, ParentOf,
//! and a self-loop), so objects hear their group and groups their room, and pools only
//! its own level's nodes. Waypoint attention `α_v ∝ exp(x_wᵀ h_v)` over the level's
//! nodes, `h̃_v = h_v + α_v·x_w`; level-wise mean pooling; the three pools concatenated
//! and an MLP give the 64-D E_w. GAFN attends over four tokens: the three level pools and
//! the waypoint's own projection.
//!
//! **One pass for every level and every sample.** The three level encoders and a whole
//! batch of graphs run as a handful of batched matrix products: graphs are padded to
//! the batch's largest, the levels' weights are stacked (`(levels, in, out)`), and the
//! relations are folded into one product with the adjacency laid out as
//! `(node, relation × node)`. The per-module layout of the weights (and so the
//! checkpoint's `vb.pp` names) is unchanged; [`Hsge::freeze`] stacks them once for a
//! network that will not be trained further, otherwise they are stacked per call so
//! gradients reach every variable.
//!
//! **The waypoint attention, in closed form.** Under mean pooling the attention term
//! sums to the same thing whatever the weights are: `mean_v(h_v + α_v·x_w) = mean_v(h_v)
//! + x_w/n` because `Σ_v α_v = 1`. So the pool is computed as that, exactly, without the
//! softmax (a test checks the encoder against the formulas written out with the explicit
//! softmax). The paper's attention would only matter if the pooling were weighted by
//! it; we keep the paper's pooling, so E_w depends on the waypoint through `x_w/n` and
//! GAFN's waypoint token.

use candle::{DType, Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::f16_weights::{linear, linear_no_bias, Dense, HalfLinear};
use scenegraph::{Level, Relation};

use crate::input::{GraphInput, WaypointInput};

/// Relation types an R-GCN layer has weights for.
pub const RELATIONS: usize = 3;
/// Levels of the hierarchy, each with its own encoder.
pub const LEVELS: usize = 3;

fn relation_index(r: Relation) -> usize {
    match r {
        Relation::Near => 0,
        Relation::ChildOf => 1,
        Relation::ParentOf => 2,
    }
}

/// The level's index in [`Level::ALL`] (object 0, group 1, room 2): its encoder and pool.
pub fn level_index(l: Level) -> usize {
    Level::ALL.iter().position(|&x| x == l).expect("a level of Level::ALL")
}

/// Row-normalized adjacency of one graph padded to `n` nodes, laid out `(n, RELATIONS·n)`:
/// row `i`, block `r` averages i's neighbours under relation `r`. Edges deliver `from`'s
/// state to `to`; self edges are dropped (the self loop has its own weight).
pub fn adjacency_rows(g: &GraphInput, n: usize) -> Vec<f32> {
    let width = RELATIONS * n;
    let mut a = vec![0f32; n * width];
    let real = g.nodes.len().min(n);
    for &(from, to, r) in &g.edges {
        if from < real && to < real && from != to {
            a[to * width + relation_index(r) * n + from] = 1.0;
        }
    }
    for row in a.chunks_mut(n) {
        let deg: f32 = row.iter().sum();
        if deg > 0.0 {
            row.iter_mut().for_each(|v| *v /= deg);
        }
    }
    a
}

/// [`adjacency_rows`] of one unpadded graph as a tensor, `(n, RELATIONS·n)`.
pub fn adjacency(g: &GraphInput, dev: &Device) -> Result<Tensor> {
    let n = g.nodes.len();
    Tensor::from_vec(adjacency_rows(g, n), (n, RELATIONS * n), dev)
}

/// LayerNorm from differentiable primitives. candle-nn's `LayerNorm` takes a fused
/// kernel on contiguous input that has no backward pass, so gradients would stop there.
pub struct Norm {
    weight: Tensor,
    bias: Tensor,
}

impl Norm {
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Norm { weight: vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?, bias: vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))? })
    }
}

/// Normalizes the last dimension and applies `weight`/`bias` (broadcast from the left).
fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    centred.broadcast_div(&(var + 1e-5)?.sqrt()?)?.broadcast_mul(weight)?.broadcast_add(bias)
}

/// One R-GCN layer: `m_i = W_self·h_i + b + Σ_r W_r · mean_{j ∈ N_r(i)} h_j`, then
/// LayerNorm → ReLU → Dropout.
pub struct RgcnLayer {
    relations: Vec<Dense>,
    self_loop: Dense,
    norm: Norm,
}

impl RgcnLayer {
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let relations = (0..RELATIONS).map(|r| linear_no_bias(dim, dim, vb.pp(format!("rel{r}")))).collect::<Result<_>>()?;
        Ok(RgcnLayer { relations, self_loop: linear(dim, dim, vb.pp("self"))?, norm: Norm::new(dim, vb.pp("norm"))? })
    }

    /// `[W_selfᵀ | W_0ᵀ | W_1ᵀ | W_2ᵀ]`, `(dim, (1 + RELATIONS)·dim)`.
    fn stacked(&self) -> Result<Tensor> {
        let mut parts = vec![self.self_loop.weight().t()?];
        for w in &self.relations {
            parts.push(w.weight().t()?);
        }
        Tensor::cat(&parts, 1)
    }

    fn bias(&self) -> Result<Tensor> {
        self.self_loop.bias().cloned().ok_or_else(|| candle::Error::Msg("R-GCN self loop without a bias".into()))
    }

    /// The messages `m`, before normalization, of one graph: `h` is `(n, dim)`, `adj`
    /// from [`adjacency`]. The same computation the encoder runs, for one level.
    pub fn messages(&self, h: &Tensor, adj: &Tensor) -> Result<Tensor> {
        let (n, dim) = h.dims2()?;
        let w = Stack { weight: self.stacked()?.unsqueeze(0)?, half: None, bias: self.bias()?.reshape((1, 1, dim))?, norm_w: self.norm.weight.clone(), norm_b: self.norm.bias.clone() };
        w.messages(&h.unsqueeze(0)?, &adj.unsqueeze(0)?, 1, n)?.squeeze(0)
    }
}

/// One R-GCN depth of all levels' encoders, weights stacked over the levels.
struct Stack {
    /// `(levels, dim, (1 + RELATIONS)·dim)`.
    weight: Tensor,
    /// The same weights in f16, once compacted ([`Hsge::compact`]).
    half: Option<HalfLinear>,
    /// Self-loop bias, LayerNorm weight and bias, each `(levels, 1, dim)`.
    bias: Tensor,
    norm_w: Tensor,
    norm_b: Tensor,
}

impl Stack {
    fn of(layers: &[&RgcnLayer]) -> Result<Self> {
        let dim = layers[0].norm.weight.dim(0)?;
        let each = |f: &dyn Fn(&RgcnLayer) -> Result<Tensor>| -> Result<Tensor> { Tensor::stack(&layers.iter().map(|l| f(l)).collect::<Result<Vec<_>>>()?, 0) };
        Ok(Stack {
            weight: each(&|l| l.stacked())?,
            half: None,
            bias: each(&|l| l.bias()?.reshape((1, dim)))?,
            norm_w: each(&|l| l.norm.weight.reshape((1, dim)))?,
            norm_b: each(&|l| l.norm.bias.reshape((1, dim)))?,
        })
    }

    /// `h`: `(levels, batch·n, dim)`; `adj`: `(batch, n, RELATIONS·n)`. Returns the
    /// messages, `(levels, batch·n, dim)`.
    fn messages(&self, h: &Tensor, adj: &Tensor, batch: usize, n: usize) -> Result<Tensor> {
        let dim = h.dim(2)?;
        let hw = match &self.half {
            Some(w) => w.forward(h)?,
            None => h.matmul(&self.weight)?,
        }; // (L, B·n, (1+R)·dim)
        let own = hw.narrow(2, 0, dim)?.broadcast_add(&self.bias)?;
        let heard = match self.half {
            // Inference: the same sums, over the adjacency's nonzero entries only.
            Some(_) => hw.apply_op2_no_bwd(adj, &Heard { batch, n, dim })?,
            None => heard_by_product(&hw, adj, batch, n, dim)?,
        };
        own + heard
    }

    fn forward(&self, h: &Tensor, adj: &Tensor, batch: usize, n: usize, dropout: f32, train: bool) -> Result<Tensor> {
        let out = layer_norm(&self.messages(h, adj, batch, n)?, &self.norm_w, &self.norm_b)?.relu()?;
        if train && dropout > 0.0 { candle_nn::ops::dropout(&out, dropout) } else { Ok(out) }
    }
}

/// What each node hears (see [`Heard`]) as one product: each neighbour's transformed
/// state arranged `(B, R·n, L·dim)`, so that one product with the adjacency sums over
/// relations and neighbours at once. Training runs this (it has a backward pass).
fn heard_by_product(hw: &Tensor, adj: &Tensor, batch: usize, n: usize, dim: usize) -> Result<Tensor> {
    let levels = hw.dim(0)?;
    let rel = hw.narrow(2, dim, RELATIONS * dim)?.contiguous()?.reshape((levels, batch, n, RELATIONS, dim))?.permute((1, 3, 2, 0, 4))?.contiguous()?.reshape((batch, RELATIONS * n, levels * dim))?;
    adj.matmul(&rel)?.reshape((batch, n, levels, dim))?.permute((2, 0, 1, 3))?.contiguous()?.reshape((levels, batch * n, dim))
}

/// What each node hears, `(levels, batch·n, dim)`, from `hw` `(levels, batch·n,
/// (1 + RELATIONS)·dim)` and the adjacency `(batch, n, RELATIONS·n)`: for node `i`, the
/// sum over relations `r` and neighbours `j`, in that order, of `adj[i][r·n + j]` times
/// `j`'s relation-`r` transform. It is the adjacency product's sum with its zero terms
/// left out, one fused multiply-add per term as candle's product does, so it gives the
/// same bits (tested; a node that hears nothing gets +0 where the product may give −0),
/// without the product's copies into and out of its layout. The adjacency of a graph of
/// `n` nodes has `RELATIONS·n²` entries and about as many nonzero ones as the graph has
/// edges.
#[derive(Clone, Copy)]
struct Heard {
    batch: usize,
    n: usize,
    dim: usize,
}

impl candle::CustomOp2 for Heard {
    fn name(&self) -> &'static str {
        "rgcn-heard"
    }

    fn cpu_fwd(&self, s1: &candle::CpuStorage, l1: &candle::Layout, s2: &candle::CpuStorage, l2: &candle::Layout) -> Result<(candle::CpuStorage, candle::Shape)> {
        use candle::CpuStorage::F32;
        let (Heard { batch, n, dim }, width) = (*self, RELATIONS * self.n);
        let (F32(hw), F32(adj)) = (s1, s2) else { candle::bail!("rgcn-heard: f32 inputs expected") };
        let (Some((h0, h1)), Some((a0, a1))) = (l1.contiguous_offsets(), l2.contiguous_offsets()) else { candle::bail!("rgcn-heard: contiguous inputs expected") };
        let (hw, adj) = (&hw[h0..h1], &adj[a0..a1]);
        let stride = (1 + RELATIONS) * dim;
        if adj.len() != batch * n * width || hw.len() % (batch * n * stride) != 0 {
            candle::bail!("rgcn-heard: hw {:?} and adjacency {:?} for batch {batch}, {n} nodes, width {dim}", l1.dims(), l2.dims());
        }
        let levels = hw.len() / (batch * n * stride);
        let mut out = vec![0f32; levels * batch * n * dim];
        for (row, a) in adj.chunks_exact(width).enumerate() {
            let first = row - row % n; // the row's graph's first node
            for (k, &w) in a.iter().enumerate().filter(|(_, w)| **w != 0.0) {
                let (r, j) = (k / n, first + k % n);
                for l in 0..levels {
                    let src = (l * batch * n + j) * stride + (1 + r) * dim;
                    let dst = (l * batch * n + row) * dim;
                    crate::f16_weights::axpy(w, &hw[src..src + dim], &mut out[dst..dst + dim]);
                }
            }
        }
        Ok((F32(out), candle::Shape::from((levels, batch * n, dim))))
    }
}

struct LevelEncoder {
    input: Dense,
    layers: Vec<RgcnLayer>,
    residual: Dense,
}

impl LevelEncoder {
    fn new(in_dim: usize, hidden: usize, depth: usize, vb: VarBuilder) -> Result<Self> {
        Ok(LevelEncoder {
            input: linear(in_dim, hidden, vb.pp("input"))?,
            layers: (0..depth).map(|l| RgcnLayer::new(hidden, vb.pp(format!("layer{l}")))).collect::<Result<_>>()?,
            residual: linear_no_bias(in_dim, hidden, vb.pp("residual"))?,
        })
    }
}

/// The levels' weights stacked for the one-pass forward.
struct Stacked {
    /// `[W_inᵀ per level | W_resᵀ per level]`, `(in, 2·levels·hidden)`, and the input
    /// bias, `(levels·hidden)`.
    input: Tensor,
    input_bias: Tensor,
    depths: Vec<Stack>,
    /// `input` in f16, once compacted.
    input_half: Option<HalfLinear>,
}

/// HSGE's output over a batch of `B` graphs.
pub struct HsgeOut {
    /// E_w, `(B, out)`.
    pub e_w: Tensor,
    /// Keys/values for GAFN, `(B, 4, hidden)`: object, group and room pools, the waypoint.
    pub tokens: Tensor,
}

/// The encoder.
pub struct Hsge {
    levels: Vec<LevelEncoder>,
    waypoint: Dense,
    mlp1: Dense,
    mlp2: Dense,
    hidden: usize,
    dropout: f32,
    frozen: Option<Stacked>,
}

impl Hsge {
    pub fn new(in_dim: usize, hidden: usize, depth: usize, out: usize, dropout: f32, vb: VarBuilder) -> Result<Self> {
        Ok(Hsge {
            levels: (0..LEVELS).map(|i| LevelEncoder::new(in_dim, hidden, depth, vb.pp(format!("level{i}")))).collect::<Result<_>>()?,
            waypoint: linear(in_dim, hidden, vb.pp("waypoint"))?,
            mlp1: linear(LEVELS * hidden, hidden, vb.pp("mlp1"))?,
            mlp2: linear(hidden, out, vb.pp("mlp2"))?,
            hidden,
            dropout,
            frozen: None,
        })
    }

    fn stacked(&self) -> Result<Stacked> {
        let mut input: Vec<Tensor> = self.levels.iter().map(|l| l.input.weight().t()).collect::<Result<_>>()?;
        for l in &self.levels {
            input.push(l.residual.weight().t()?);
        }
        let bias = self.levels.iter().map(|l| l.input.bias().cloned().ok_or_else(|| candle::Error::Msg("HSGE input without a bias".into()))).collect::<Result<Vec<_>>>()?;
        let depths = (0..self.levels[0].layers.len()).map(|d| Stack::of(&self.levels.iter().map(|l| &l.layers[d]).collect::<Vec<_>>())).collect::<Result<_>>()?;
        Ok(Stacked { input: Tensor::cat(&input, 1)?, input_bias: Tensor::cat(&bias, 0)?, depths, input_half: None })
    }

    /// Stacks the weights once, for a network that will not be trained further (a
    /// loaded checkpoint). Changing the variables afterwards would not reach the encoder.
    pub fn freeze(&mut self) -> Result<()> {
        self.frozen = Some(self.stacked()?);
        Ok(())
    }

    /// Stacks the weights once ([`Hsge::freeze`]) and keeps them, and the other layers',
    /// in f16 where they are f16 values (`crate::f16_weights`): for a loaded checkpoint.
    pub fn compact(&mut self) -> Result<()> {
        // The stacks hold `Wᵀ`; the f16 copies take them back to `(out, in)`.
        let mut st = self.stacked()?;
        st.input_half = HalfLinear::exact(&st.input.t()?, None)?;
        for stack in &mut st.depths {
            stack.half = HalfLinear::exact(&stack.weight.transpose(1, 2)?, None)?;
        }
        self.frozen = Some(st);
        for d in [&mut self.waypoint, &mut self.mlp1, &mut self.mlp2] {
            d.compact()?;
        }
        Ok(())
    }

    /// Of the products a step runs, how many read f16 weights, and how many there are.
    pub fn f16_products(&self) -> (usize, usize) {
        let stacks = match &self.frozen {
            Some(st) => std::iter::once(st.input_half.is_some()).chain(st.depths.iter().map(|d| d.half.is_some())).collect::<Vec<_>>(),
            None => vec![false; 1 + self.levels[0].layers.len()],
        };
        let all: Vec<bool> = stacks.into_iter().chain([&self.waypoint, &self.mlp1, &self.mlp2].map(|d| d.in_f16())).collect();
        (all.iter().filter(|h| **h).count(), all.len())
    }

    /// One graph and its waypoint: E_w `(1, out)` and the tokens `(1, 4, hidden)`.
    pub fn forward(&self, g: &GraphInput, w: &WaypointInput, dev: &Device, train: bool) -> Result<HsgeOut> {
        self.forward_batch(&[g], &[w], dev, train)
    }

    /// Many graphs, each with its waypoint, in one pass (graphs padded to the largest).
    pub fn forward_batch(&self, graphs: &[&GraphInput], waypoints: &[&WaypointInput], dev: &Device, train: bool) -> Result<HsgeOut> {
        let (b, hid) = (graphs.len(), self.hidden);
        if b == 0 || waypoints.len() != b {
            candle::bail!("HSGE over {} graphs and {} waypoints", b, waypoints.len());
        }
        let in_dim = waypoints[0].x.len();
        let wx: Vec<f32> = waypoints.iter().flat_map(|w| w.x.iter().copied()).collect();
        let x_w = self.waypoint.forward(&Tensor::from_vec(wx, (b, in_dim), dev)?)?; // (B, hidden)
        // Padded to n ≥ 1 so that an empty graph still has a (masked-out) row.
        let n = graphs.iter().map(|g| g.nodes.len()).max().unwrap_or(0).max(1);
        let (mut x, mut adj, mut mask) = (vec![0f32; b * n * in_dim], Vec::with_capacity(b * n * RELATIONS * n), vec![0f32; LEVELS * b * n]);
        for (s, g) in graphs.iter().enumerate() {
            for (i, node) in g.nodes.iter().enumerate() {
                if node.x.len() != in_dim {
                    candle::bail!("a graph node has width {}, the waypoint {in_dim}", node.x.len());
                }
                x[(s * n + i) * in_dim..(s * n + i + 1) * in_dim].copy_from_slice(&node.x);
                mask[(level_index(node.level) * b + s) * n + i] = 1.0;
            }
            adj.extend(adjacency_rows(g, n));
        }
        let x = Tensor::from_vec(x, (b * n, in_dim), dev)?;
        let adj = Tensor::from_vec(adj, (b, n, RELATIONS * n), dev)?;
        let mask = Tensor::from_vec(mask, (LEVELS, b, n, 1), dev)?;
        let fresh;
        let st = match &self.frozen {
            Some(s) => s,
            None => {
                fresh = self.stacked()?;
                &fresh
            }
        };
        // Every level's input projection and residual in one product.
        let xw = match &st.input_half {
            Some(w) => w.forward(&x)?,
            None => x.matmul(&st.input)?,
        }; // (B·n, 2·L·hidden)
        let to_levels = |t: Tensor| -> Result<Tensor> { t.reshape((b * n, LEVELS, hid))?.transpose(0, 1)?.contiguous() };
        let mut h = to_levels(xw.narrow(1, 0, LEVELS * hid)?.broadcast_add(&st.input_bias)?)?; // (L, B·n, hidden)
        let residual = to_levels(xw.narrow(1, LEVELS * hid, LEVELS * hid)?)?;
        for depth in &st.depths {
            h = depth.forward(&h, &adj, b, n, self.dropout, train)?;
        }
        let h = (h + residual)?.reshape((LEVELS, b, n, hid))?;
        // Pool each level over its own nodes: mean_v(h_v + α_v·x_w) = mean_v(h_v) + x_w/n_l
        // (module doc); a level with no nodes pools to zero.
        let count = mask.sum(2)?; // (L, B, 1)
        let inv = count.ge(1.0)?.to_dtype(DType::F32)?.broadcast_div(&count.maximum(1.0)?)?;
        let pools = (h.broadcast_mul(&mask)?.sum(2)?.broadcast_mul(&inv)? + inv.broadcast_mul(&x_w.unsqueeze(0)?)?)?; // (L, B, hidden)
        let pools = pools.transpose(0, 1)?.contiguous()?; // (B, L, hidden)
        let e_w = self.mlp2.forward(&self.mlp1.forward(&pools.reshape((b, LEVELS * hid))?)?.relu()?)?;
        let tokens = Tensor::cat(&[&pools, &x_w.unsqueeze(1)?], 1)?;
        Ok(HsgeOut { e_w, tokens })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    /// The sparse sums give the dense product's bits, for padded batches of random
    /// graphs with every relation, self edges and isolated nodes.
    #[test]
    fn what_a_node_hears_is_the_adjacency_products_bits() {
        let dev = Device::Cpu;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut heard = 0;
        for (batch, n, dim) in [(1, 1, 8), (1, 24, 128), (3, 9, 20), (2, 17, 128)] {
            let graphs: Vec<GraphInput> = (0..batch)
                .map(|_| {
                    let real = rng.random_range(1..=n);
                    let nodes = (0..real).map(|_| crate::GraphNode { level: Level::Object, x: vec![] }).collect();
                    let rel = [Relation::Near, Relation::ChildOf, Relation::ParentOf];
                    let edges = (0..rng.random_range(0..4 * real)).map(|_| (rng.random_range(0..real), rng.random_range(0..real), rel[rng.random_range(0..3)])).collect();
                    GraphInput { nodes, edges, objects: Vec::new() }
                })
                .collect();
            let adj: Vec<f32> = graphs.iter().flat_map(|g| adjacency_rows(g, n)).collect();
            let adj = Tensor::from_vec(adj, (batch, n, RELATIONS * n), &dev).unwrap();
            let hw: Vec<f32> = (0..LEVELS * batch * n * (1 + RELATIONS) * dim).map(|_| rng.random_range(-3.0..3.0f32)).collect();
            let hw = Tensor::from_vec(hw, (LEVELS, batch * n, (1 + RELATIONS) * dim), &dev).unwrap();
            let dense = heard_by_product(&hw, &adj, batch, n, dim).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let sparse = hw.apply_op2_no_bwd(&adj, &Heard { batch, n, dim }).unwrap();
            assert_eq!(sparse.dims(), &[LEVELS, batch * n, dim]);
            let sparse = sparse.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            // Bit for bit, except that a node that hears nothing gets +0 where the
            // product's sum of zero terms can be −0.
            let bits = |v: &[f32]| v.iter().map(|x| if *x == 0.0 { 0 } else { x.to_bits() }).collect::<Vec<_>>();
            assert_eq!(bits(&sparse), bits(&dense), "batch {batch}, {n} nodes, width {dim}");
            heard += dense.iter().filter(|&&v| v != 0.0).count();
        }
        assert!(heard > 0, "no node heard anything");
    }
}
