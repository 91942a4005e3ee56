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

use candle::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{linear, linear_no_bias, Linear, VarBuilder};
use scenegraph::{Level, Relation};

use crate::input::{GraphInput, WaypointInput};

/// Relation types an R-GCN layer has weights for.
pub const RELATIONS: usize = 3;

fn relation_index(r: Relation) -> usize {
    match r {
        Relation::Near => 0,
        Relation::ChildOf => 1,
        Relation::ParentOf => 2,
    }
}

/// Row-normalized adjacency per relation, `(RELATIONS, n, n)`: row i averages i's
/// neighbours under that relation.
pub fn adjacency(g: &GraphInput, dev: &Device) -> Result<Tensor> {
    let n = g.nodes.len();
    let mut a = vec![0f32; RELATIONS * n * n];
    for &(from, to, r) in &g.edges {
        if from < n && to < n && from != to {
            a[relation_index(r) * n * n + to * n + from] = 1.0;
        }
    }
    for r in 0..RELATIONS {
        for i in 0..n {
            let row = &mut a[r * n * n + i * n..r * n * n + (i + 1) * n];
            let deg: f32 = row.iter().sum();
            if deg > 0.0 {
                row.iter_mut().for_each(|v| *v /= deg);
            }
        }
    }
    Tensor::from_vec(a, (RELATIONS, n, n), dev)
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

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        centred.broadcast_div(&(var + 1e-5)?.sqrt()?)?.broadcast_mul(&self.weight)?.broadcast_add(&self.bias)
    }
}

/// One R-GCN layer: `m_i = W_self·h_i + b + Σ_r W_r · mean_{j ∈ N_r(i)} h_j`, then
/// LayerNorm → ReLU → Dropout.
pub struct RgcnLayer {
    relations: Vec<Linear>,
    self_loop: Linear,
    norm: Norm,
}

impl RgcnLayer {
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let relations = (0..RELATIONS).map(|r| linear_no_bias(dim, dim, vb.pp(format!("rel{r}")))).collect::<Result<_>>()?;
        Ok(RgcnLayer { relations, self_loop: linear(dim, dim, vb.pp("self"))?, norm: Norm::new(dim, vb.pp("norm"))? })
    }

    /// The messages `m`, before normalization: `h` is `(n, dim)`, `adj` from [`adjacency`].
    pub fn messages(&self, h: &Tensor, adj: &Tensor) -> Result<Tensor> {
        let mut m = self.self_loop.forward(h)?;
        for (r, w) in self.relations.iter().enumerate() {
            m = (m + adj.get(r)?.matmul(&w.forward(h)?)?)?;
        }
        Ok(m)
    }

    pub fn forward(&self, h: &Tensor, adj: &Tensor, dropout: f32, train: bool) -> Result<Tensor> {
        let out = self.norm.forward(&self.messages(h, adj)?)?.relu()?;
        if train && dropout > 0.0 { candle_nn::ops::dropout(&out, dropout) } else { Ok(out) }
    }
}

struct LevelEncoder {
    input: Linear,
    layers: Vec<RgcnLayer>,
    residual: Linear,
}

impl LevelEncoder {
    fn new(in_dim: usize, hidden: usize, depth: usize, vb: VarBuilder) -> Result<Self> {
        Ok(LevelEncoder {
            input: linear(in_dim, hidden, vb.pp("input"))?,
            layers: (0..depth).map(|l| RgcnLayer::new(hidden, vb.pp(format!("layer{l}")))).collect::<Result<_>>()?,
            residual: linear_no_bias(in_dim, hidden, vb.pp("residual"))?,
        })
    }

    fn forward(&self, x: &Tensor, adj: &Tensor, dropout: f32, train: bool) -> Result<Tensor> {
        let mut h = self.input.forward(x)?;
        for l in &self.layers {
            h = l.forward(&h, adj, dropout, train)?;
        }
        h + self.residual.forward(x)?
    }
}

/// HSGE's output.
pub struct HsgeOut {
    /// E_w, `(1, out)`.
    pub e_w: Tensor,
    /// Keys/values for GAFN, `(4, hidden)`: object, group and room pools, the waypoint.
    pub tokens: Tensor,
}

/// The encoder.
pub struct Hsge {
    levels: Vec<LevelEncoder>,
    waypoint: Linear,
    mlp1: Linear,
    mlp2: Linear,
    hidden: usize,
    dropout: f32,
}

impl Hsge {
    pub fn new(in_dim: usize, hidden: usize, depth: usize, out: usize, dropout: f32, vb: VarBuilder) -> Result<Self> {
        Ok(Hsge {
            levels: Level::ALL.iter().enumerate().map(|(i, _)| LevelEncoder::new(in_dim, hidden, depth, vb.pp(format!("level{i}")))).collect::<Result<_>>()?,
            waypoint: linear(in_dim, hidden, vb.pp("waypoint"))?,
            mlp1: linear(3 * hidden, hidden, vb.pp("mlp1"))?,
            mlp2: linear(hidden, out, vb.pp("mlp2"))?,
            hidden,
            dropout,
        })
    }

    pub fn forward(&self, g: &GraphInput, w: &WaypointInput, dev: &Device, train: bool) -> Result<HsgeOut> {
        let x_w = self.waypoint.forward(&Tensor::new(w.x.as_slice(), dev)?.unsqueeze(0)?)?; // (1, hidden)
        let mut pools = Vec::with_capacity(3);
        if g.nodes.is_empty() {
            for _ in 0..3 {
                pools.push(Tensor::zeros((1, self.hidden), DType::F32, dev)?);
            }
        } else {
            let in_dim = g.nodes[0].x.len();
            let flat: Vec<f32> = g.nodes.iter().flat_map(|n| n.x.iter().copied()).collect();
            let x = Tensor::from_vec(flat, (g.nodes.len(), in_dim), dev)?;
            let adj = adjacency(g, dev)?;
            for (li, level) in Level::ALL.iter().enumerate() {
                let idx: Vec<u32> = g.nodes.iter().enumerate().filter(|(_, n)| n.level == *level).map(|(i, _)| i as u32).collect();
                if idx.is_empty() {
                    pools.push(Tensor::zeros((1, self.hidden), DType::F32, dev)?);
                    continue;
                }
                let h = self.levels[li].forward(&x, &adj, self.dropout, train)?;
                let h = h.index_select(&Tensor::new(idx.as_slice(), dev)?, 0)?; // (n_l, hidden)
                // α_v ∝ exp(x_wᵀ h_v), scaled by √d to keep the softmax out of saturation.
                let scores = (h.matmul(&x_w.t()?)? / (self.hidden as f64).sqrt())?; // (n_l, 1)
                let alpha = candle_nn::ops::softmax(&scores, 0)?;
                let h_tilde = h.broadcast_add(&alpha.broadcast_mul(&x_w)?)?;
                pools.push(h_tilde.mean_keepdim(0)?);
            }
        }
        let cat = Tensor::cat(&pools, D::Minus1)?; // (1, 3·hidden)
        let e_w = self.mlp2.forward(&self.mlp1.forward(&cat)?.relu()?)?;
        let mut toks = pools;
        toks.push(x_w);
        Ok(HsgeOut { e_w, tokens: Tensor::cat(&toks, 0)? })
    }
}
