//! One LSTM layer of the recurrent core: candle-nn's cell (the same weight names,
//! initialization and arithmetic per step), plus a pass over a whole sequence for
//! training.
//!
//! Why the sequence pass: stepping candle-nn's cell T times multiplies by `W_ih` and
//! `W_hh` T times, and backpropagation then adds a full weight-sized gradient per step
//! and per weight, through a transposed (strided, unvectorized) view. That addition
//! took 45 % of a training run's time. The sequence pass multiplies the whole input
//! sequence by `W_ih` once, transposes `W_hh` once, and so accumulates only `W_hh`'s
//! gradient per step, contiguously.

use candle::{Result, Tensor};
use candle_nn::rnn::LSTMState;
use candle_nn::{init, Init, VarBuilder};

use crate::f16_weights::HalfLinear;

#[derive(Clone, Debug)]
pub struct Lstm {
    w_ih: Tensor,
    w_hh: Tensor,
    b_ih: Tensor,
    b_hh: Tensor,
    hidden: usize,
    /// `W_ih` and `W_hh` with their biases in f16, once compacted ([`Lstm::compact`]).
    half: Option<(HalfLinear, HalfLinear)>,
}

impl Lstm {
    /// Loads or creates `weight_ih_l0`, `weight_hh_l0`, `bias_ih_l0` and `bias_hh_l0` under
    /// `vb`, in candle-nn's order and with its initialization.
    pub fn new(in_dim: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        let w_ih = vb.get_with_hints((4 * hidden, in_dim), "weight_ih_l0", init::DEFAULT_KAIMING_UNIFORM)?;
        let w_hh = vb.get_with_hints((4 * hidden, hidden), "weight_hh_l0", init::DEFAULT_KAIMING_UNIFORM)?;
        let b_ih = vb.get_with_hints(4 * hidden, "bias_ih_l0", Init::Const(0.))?;
        let b_hh = vb.get_with_hints(4 * hidden, "bias_hh_l0", Init::Const(0.))?;
        Ok(Lstm { w_ih, w_hh, b_ih, b_hh, hidden, half: None })
    }

    pub fn zero_state(&self, batch: usize) -> Result<LSTMState> {
        let zeros = Tensor::zeros((batch, self.hidden), self.w_ih.dtype(), self.w_ih.device())?;
        Ok(LSTMState { h: zeros.clone(), c: zeros })
    }

    /// Steps on an f16 copy of the weights from now on, if they are f16 values (a loaded
    /// checkpoint's are; `crate::f16_weights`). The sequence pass, for training, is unchanged.
    pub fn compact(&mut self) -> Result<()> {
        self.half = match (HalfLinear::exact(&self.w_ih, Some(&self.b_ih))?, HalfLinear::exact(&self.w_hh, Some(&self.b_hh))?) {
            (Some(ih), Some(hh)) => Some((ih, hh)),
            _ => None,
        };
        Ok(())
    }

    /// Whether a step reads f16 weights.
    pub fn in_f16(&self) -> bool {
        self.half.is_some()
    }

    /// One step over a batch `x` `(B, in)`, as candle-nn computes it (up to the order of
    /// the sums, once compacted).
    pub fn step(&self, x: &Tensor, s: &LSTMState) -> Result<LSTMState> {
        if let Some((ih, hh)) = &self.half {
            return cell(&(ih.forward(x)? + hh.forward(&s.h)?)?, &s.c);
        }
        let xi = x.matmul(&self.w_ih.t()?)?.broadcast_add(&self.b_ih)?;
        let hh = s.h.matmul(&self.w_hh.t()?)?.broadcast_add(&self.b_hh)?;
        cell(&(xi + hh)?, &s.c)
    }

    /// The whole sequence `xs` `(T, in)` of one episode from `s` `(1, hidden)`: every
    /// step's hidden state `(T, hidden)` and the last state. The same function as T calls
    /// of [`Lstm::step`], up to floating-point rounding.
    pub fn sequence(&self, xs: &Tensor, s: &LSTMState) -> Result<(Tensor, LSTMState)> {
        let projected = xs.matmul(&self.w_ih.t()?)?.broadcast_add(&(&self.b_ih + &self.b_hh)?)?;
        let w_hh_t = self.w_hh.t()?;
        let mut state = s.clone();
        let mut hs = Vec::with_capacity(xs.dim(0)?);
        for t in 0..xs.dim(0)? {
            state = cell(&(projected.narrow(0, t, 1)? + state.h.matmul(&w_hh_t)?)?, &state.c)?;
            hs.push(state.h.clone());
        }
        Ok((Tensor::cat(&hs, 0)?, state))
    }
}

/// The gates `(B, 4·hidden)` in PyTorch's order (input, forget, cell, output) applied to
/// the cell state `c`.
fn cell(gates: &Tensor, c: &Tensor) -> Result<LSTMState> {
    let chunks = gates.chunk(4, 1)?;
    let input = candle_nn::ops::sigmoid(&chunks[0])?;
    let forget = candle_nn::ops::sigmoid(&chunks[1])?;
    let candidate = chunks[2].tanh()?;
    let output = candle_nn::ops::sigmoid(&chunks[3])?;
    let c = ((forget * c)? + (input * candidate)?)?;
    let h = (output * c.tanh()?)?;
    Ok(LSTMState { h, c })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{DType, Device, Var};
    use candle_nn::rnn::{LSTMConfig, RNN};
    use candle_nn::VarMap;

    fn layer(in_dim: usize, hidden: usize) -> (Lstm, VarMap) {
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
        let l = Lstm::new(in_dim, hidden, vb.pp("l")).unwrap();
        // Non-zero biases, so that folding them in the sequence pass is exercised.
        for (name, v) in vars.data().lock().unwrap().iter() {
            if name.contains("bias") {
                v.set(&Tensor::randn(0f32, 0.5, v.shape(), &Device::Cpu).unwrap()).unwrap();
            }
        }
        (l, vars)
    }

    #[test]
    fn a_step_is_candle_nns_step_bit_for_bit_on_the_same_weights() {
        let (ours, vars) = layer(5, 7);
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
        let theirs = candle_nn::rnn::lstm(5, 7, LSTMConfig::default(), vb.pp("l")).unwrap();
        let x = Tensor::randn(0f32, 1.0, (3, 5), &Device::Cpu).unwrap();
        let s = LSTMState { h: Tensor::randn(0f32, 1.0, (3, 7), &Device::Cpu).unwrap(), c: Tensor::randn(0f32, 1.0, (3, 7), &Device::Cpu).unwrap() };
        let (a, b) = (ours.step(&x, &s).unwrap(), theirs.step(&x, &s).unwrap());
        assert_eq!(a.h.to_vec2::<f32>().unwrap(), b.h.to_vec2::<f32>().unwrap());
        assert_eq!(a.c.to_vec2::<f32>().unwrap(), b.c.to_vec2::<f32>().unwrap());
        assert_eq!(vars.all_vars().len(), 4, "candle-nn found our four variables by name and made none of its own");
    }

    #[test]
    fn the_sequence_pass_matches_stepping_in_outputs_and_gradients() {
        let (l, vars) = layer(6, 8);
        let xs = Var::from_tensor(&Tensor::randn(0f32, 1.0, (9, 6), &Device::Cpu).unwrap()).unwrap();
        let s0 = LSTMState { h: Tensor::randn(0f32, 1.0, (1, 8), &Device::Cpu).unwrap(), c: Tensor::randn(0f32, 1.0, (1, 8), &Device::Cpu).unwrap() };
        let (hs, last) = l.sequence(xs.as_tensor(), &s0).unwrap();
        let mut s = s0.clone();
        let mut stepped = Vec::new();
        for t in 0..9 {
            s = l.step(&xs.as_tensor().narrow(0, t, 1).unwrap(), &s).unwrap();
            stepped.push(s.h.clone());
        }
        let stepped = Tensor::cat(&stepped, 0).unwrap();
        let gap = |a: &Tensor, b: &Tensor| (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
        assert!(gap(&hs, &stepped) < 1e-5, "hidden states differ by {}", gap(&hs, &stepped));
        assert!(gap(&last.c, &s.c) < 1e-5);
        // A loss that weighs every step differently, so each step's gradient matters.
        let w = Tensor::randn(0f32, 1.0, (9, 8), &Device::Cpu).unwrap();
        let (ga, gb) = ((hs * &w).unwrap().sum_all().unwrap().backward().unwrap(), (stepped * &w).unwrap().sum_all().unwrap().backward().unwrap());
        let mut checked = 0;
        for v in vars.all_vars().iter().chain(std::iter::once(&xs)) {
            let (a, b) = (ga.get(v.as_tensor()).unwrap(), gb.get(v.as_tensor()).unwrap());
            assert!(gap(a, b) < 1e-4, "a gradient differs by {}", gap(a, b));
            assert!(a.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
            checked += 1;
        }
        assert_eq!(checked, 5);
    }
}
