//! GAFN, the gated alignment fusion network (SAGE-Nav §IV-D, DESIGN.md §6).
//!
//! F_v (the 49 visual cells) and HSGE's tokens are projected to 128-D;
//! `F_a = CrossAttn(Q = F_v, K = V = tokens)`; per cell `α_t = cos(F_v, E_w)`;
//! `λ = σ(MLP([F_v; F_a; E_w; α_t]))·(1 − η·σ(κ·α_t))`; `F_f = λ⊙F_v + (1−λ)⊙F_a`;
//! each cell of F_f squeezed to [`CELL_CODE`] values and the 7×7 layout flattened and
//! projected to the 64-D output. Flattening, not mean pooling, keeps *where* in the view
//! a cell is: mean pooling would dilute the one cell that shows the target 49-fold and
//! forget whether it is to the left or the right. The attention runs
//! over four keys (three level pools and the waypoint), not one: over a single key
//! softmax is 1 and cross-attention would be the identity.

use candle::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::f16_weights::{linear, Dense};

/// Values per cell kept when F_f is flattened.
pub const CELL_CODE: usize = 8;

pub struct GafnConfig {
    pub visual_dim: usize,
    /// Cells of F_v (49).
    pub cells: usize,
    pub token_dim: usize,
    pub e_w_dim: usize,
    pub width: usize,
    pub out: usize,
    /// η, the alignment damping. Default 0.5.
    pub eta: f64,
    /// κ, its sharpness. Default 2.0.
    pub kappa: f64,
}

/// The alignment penalty `1 − η·σ(κ·α)`, elementwise.
pub fn damping(alignment: &Tensor, eta: f64, kappa: f64) -> Result<Tensor> {
    1.0 - (candle_nn::ops::sigmoid(&(alignment * kappa)?)? * eta)?
}

pub struct Gafn {
    q: Dense,
    k: Dense,
    v: Dense,
    visual: Dense,
    e_w: Dense,
    gate1: Dense,
    gate2: Dense,
    squeeze: Dense,
    out: Dense,
    width: usize,
    eta: f64,
    kappa: f64,
}

/// What GAFN computed over a batch of `B` samples, for inspection and tests.
pub struct GafnOut {
    /// `(B, out)`.
    pub fused: Tensor,
    /// λ, `(B, cells, width)`.
    pub gate: Tensor,
    /// α_t, `(B, cells, 1)`.
    pub alignment: Tensor,
    /// Attention weights, `(B, cells, tokens)`.
    pub attention: Tensor,
}

impl Gafn {
    pub fn new(c: &GafnConfig, vb: VarBuilder) -> Result<Self> {
        let w = c.width;
        Ok(Gafn {
            q: linear(w, w, vb.pp("q"))?,
            k: linear(c.token_dim, w, vb.pp("k"))?,
            v: linear(c.token_dim, w, vb.pp("v"))?,
            visual: linear(c.visual_dim, w, vb.pp("visual"))?,
            e_w: linear(c.e_w_dim, w, vb.pp("e_w"))?,
            gate1: linear(3 * w + 1, w, vb.pp("gate1"))?,
            gate2: linear(w, w, vb.pp("gate2"))?,
            squeeze: linear(w, CELL_CODE, vb.pp("squeeze"))?,
            out: linear(c.cells * CELL_CODE, c.out, vb.pp("out"))?,
            width: w,
            eta: c.eta,
            kappa: c.kappa,
        })
    }

    /// Keeps every layer's weights in f16 where they are f16 values (`crate::f16_weights`).
    pub fn compact(&mut self) -> Result<()> {
        for d in [&mut self.q, &mut self.k, &mut self.v, &mut self.visual, &mut self.e_w, &mut self.gate1, &mut self.gate2, &mut self.squeeze, &mut self.out] {
            d.compact()?;
        }
        Ok(())
    }

    /// Of the layers, how many read f16 weights, and how many there are.
    pub fn f16_products(&self) -> (usize, usize) {
        let all = [&self.q, &self.k, &self.v, &self.visual, &self.e_w, &self.gate1, &self.gate2, &self.squeeze, &self.out];
        (all.iter().filter(|d| d.in_f16()).count(), all.len())
    }

    /// λ = σ(MLP([F_v; F_a; E_w; α_t]))·(1 − η·σ(κ·α_t)), `([B,] cells, width)`, from
    /// the projected `f_v`, `f_a` (`([B,] cells, width)`), `e` (`([B,] 1, width)`) and
    /// `alignment` (`([B,] cells, 1)`).
    pub fn gate(&self, f_v: &Tensor, f_a: &Tensor, e: &Tensor, alignment: &Tensor) -> Result<Tensor> {
        let gate_in = Tensor::cat(&[f_v, f_a, &e.broadcast_as(f_v.shape())?.contiguous()?, alignment], D::Minus1)?;
        let raw = candle_nn::ops::sigmoid(&self.gate2.forward(&self.gate1.forward(&gate_in)?.relu()?)?)?;
        raw.broadcast_mul(&damping(alignment, self.eta, self.kappa)?)
    }

    /// `visual`: `(B, cells, visual_dim)`; `tokens`: `(B, k, token_dim)`; `e_w`: `(B, e_w_dim)`.
    pub fn forward(&self, visual: &Tensor, tokens: &Tensor, e_w: &Tensor) -> Result<GafnOut> {
        let b = visual.dim(0)?;
        let f_v = self.visual.forward(visual)?; // (B, cells, w)
        let e = self.e_w.forward(e_w)?.unsqueeze(1)?; // (B, 1, w)
        let q = self.q.forward(&f_v)?;
        let k = self.k.forward(tokens)?;
        let v = self.v.forward(tokens)?;
        // `softmax`, not the fused `softmax_last_dim`, which has no backward pass.
        let attention = candle_nn::ops::softmax(&(q.matmul(&k.t()?)? / (self.width as f64).sqrt())?, D::Minus1)?; // (B, cells, k)
        let f_a = attention.matmul(&v)?; // (B, cells, w)
        // α_t = cos(F_v_t, E_w).
        let dot = f_v.broadcast_mul(&e)?.sum_keepdim(D::Minus1)?;
        let norms = f_v.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?.broadcast_mul(&e.sqr()?.sum_keepdim(D::Minus1)?.sqrt()?)?;
        let alignment = (dot / (norms + 1e-6)?)?; // (B, cells, 1)
        let gate = self.gate(&f_v, &f_a, &e, &alignment)?;
        let one_minus = (1.0 - &gate)?;
        let fused = ((&gate * &f_v)? + (one_minus * &f_a)?)?;
        let fused = self.out.forward(&self.squeeze.forward(&fused)?.reshape((b, ()))?)?;
        Ok(GafnOut { fused, gate, alignment, attention })
    }
}
