//! Adam with decoupled weight decay whose state can be saved and restored, so training
//! resumes where it stopped.
//!
//! candle-nn's `AdamW` keeps its moments private; this is the same update, step for step
//! (a test checks it bit for bit against candle-nn's), with the moments named after the
//! variables they belong to.

use std::collections::HashMap;

use candle::{Tensor, Var};
use candle_nn::{ParamsAdamW, VarMap};

/// One variable and its two moments.
struct Slot {
    name: String,
    var: Var,
    m: Var,
    v: Var,
}

/// Adam(W) over a [`VarMap`]'s variables, in name order.
pub struct Adam {
    slots: Vec<Slot>,
    step_t: usize,
    params: ParamsAdamW,
}

impl Adam {
    /// Fresh moments (zero) for every float variable of `vars`.
    pub fn new(vars: &VarMap, params: ParamsAdamW) -> candle::Result<Self> {
        let data = vars.data().lock().expect("varmap lock");
        let mut names: Vec<&String> = data.keys().collect();
        names.sort();
        let slots = names
            .into_iter()
            .filter(|n| data[*n].dtype().is_float())
            .map(|n| {
                let var = data[n].clone();
                let zeros = || Var::zeros(var.shape(), var.dtype(), var.device());
                Ok(Slot { name: n.clone(), m: zeros()?, v: zeros()?, var })
            })
            .collect::<candle::Result<Vec<_>>>()?;
        Ok(Adam { slots, step_t: 0, params })
    }

    /// Updates taken so far.
    pub fn steps(&self) -> usize {
        self.step_t
    }

    /// One update from `grads`; variables without a gradient are left as they are.
    pub fn step(&mut self, grads: &candle::backprop::GradStore) -> candle::Result<()> {
        self.step_t += 1;
        let ParamsAdamW { lr, beta1, beta2, eps, weight_decay } = self.params;
        let scale_m = 1f64 / (1f64 - beta1.powi(self.step_t as i32));
        let scale_v = 1f64 / (1f64 - beta2.powi(self.step_t as i32));
        for s in &self.slots {
            let Some(g) = grads.get(s.var.as_tensor()) else { continue };
            let m = ((s.m.as_tensor() * beta1)? + (g * (1.0 - beta1))?)?;
            let v = ((s.v.as_tensor() * beta2)? + (g.sqr()? * (1.0 - beta2))?)?;
            let m_hat = (&m * scale_m)?;
            let v_hat = (&v * scale_v)?;
            let decayed = (s.var.as_tensor() * (1f64 - lr * weight_decay))?;
            let update = (m_hat / (v_hat.sqrt()? + eps)?)?;
            let theta = (decayed - (update * lr)?)?;
            s.m.set(&m)?;
            s.v.set(&v)?;
            s.var.set(&theta)?;
        }
        Ok(())
    }

    /// The moments as tensors named `m.<variable>` and `v.<variable>`.
    pub fn state(&self) -> candle::Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for s in &self.slots {
            out.insert(format!("m.{}", s.name), s.m.as_tensor().copy()?);
            out.insert(format!("v.{}", s.name), s.v.as_tensor().copy()?);
        }
        Ok(out)
    }

    /// Restores moments saved by [`Adam::state`] after `steps` updates. Every variable's
    /// two moments must be there, with its shape.
    pub fn restore(&mut self, state: &HashMap<String, Tensor>, steps: usize) -> candle::Result<()> {
        for s in &self.slots {
            for (key, var) in [(format!("m.{}", s.name), &s.m), (format!("v.{}", s.name), &s.v)] {
                let t = state.get(&key).ok_or_else(|| candle::Error::Msg(format!("optimizer state has no {key}")))?;
                if t.shape() != var.shape() {
                    return Err(candle::Error::Msg(format!("optimizer state {key} has shape {:?}, the variable {:?}", t.shape(), var.shape())));
                }
                var.set(&t.to_dtype(var.dtype())?)?;
            }
        }
        self.step_t = steps;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::{DType, Device};
    use candle_nn::Optimizer;

    /// Two variables with seeded values, and a loss whose gradient differs per step.
    fn setup() -> VarMap {
        let vars = VarMap::new();
        let dev = Device::Cpu;
        let vb = candle_nn::VarBuilder::from_varmap(&vars, DType::F32, &dev);
        vb.get_with_hints((3, 4), "a.weight", candle_nn::Init::Randn { mean: 0.0, stdev: 1.0 }).unwrap();
        vb.get_with_hints(4, "a.bias", candle_nn::Init::Randn { mean: 0.0, stdev: 1.0 }).unwrap();
        vars
    }

    fn grads(vars: &VarMap, k: usize) -> candle::backprop::GradStore {
        let data = vars.data().lock().unwrap();
        let w = data["a.weight"].as_tensor();
        let b = data["a.bias"].as_tensor();
        let x = Tensor::arange(0f32, 3.0, &Device::Cpu).unwrap().affine(0.5, k as f64).unwrap().unsqueeze(0).unwrap();
        let y = x.matmul(w).unwrap().broadcast_add(b).unwrap();
        y.sqr().unwrap().sum_all().unwrap().backward().unwrap()
    }

    fn values(vars: &VarMap) -> Vec<Vec<f32>> {
        let data = vars.data().lock().unwrap();
        ["a.bias", "a.weight"].iter().map(|n| data[*n].as_tensor().flatten_all().unwrap().to_vec1().unwrap()).collect()
    }

    fn params() -> ParamsAdamW {
        ParamsAdamW { lr: 1e-2, weight_decay: 0.01, ..Default::default() }
    }

    #[test]
    fn an_update_is_candle_nns_adamw_bit_for_bit() {
        // VarMap's Randn is not seeded: the two start from one draw.
        let ours = setup();
        let theirs = copy_of(&ours);
        let mut a = Adam::new(&ours, params()).unwrap();
        let mut b = candle_nn::AdamW::new(theirs.all_vars(), params()).unwrap();
        for k in 0..4 {
            a.step(&grads(&ours, k)).unwrap();
            b.step(&grads(&theirs, k)).unwrap();
        }
        assert_eq!(values(&ours), values(&theirs));
        assert_eq!(a.steps(), 4);
    }

    /// A fresh variable map holding `from`'s values.
    fn copy_of(from: &VarMap) -> VarMap {
        let to = setup();
        for (name, v) in from.data().lock().unwrap().iter() {
            to.data().lock().unwrap()[name].set(&v.as_tensor().copy().unwrap()).unwrap();
        }
        to
    }

    #[test]
    fn a_restored_optimizer_goes_on_as_if_never_stopped() {
        let straight = setup();
        let mut a = Adam::new(&straight, params()).unwrap();
        for k in 0..2 {
            a.step(&grads(&straight, k)).unwrap();
        }
        // Stopped after two updates: the weights, and the moments through a file.
        let (resumed, restarted) = (copy_of(&straight), copy_of(&straight));
        let path = std::env::temp_dir().join(format!("sagenav-adam-{}.safetensors", std::process::id()));
        candle::safetensors::save(&a.state().unwrap(), &path).unwrap();
        let saved = candle::safetensors::load(&path, &Device::Cpu).unwrap();
        std::fs::remove_file(&path).unwrap();
        let mut b = Adam::new(&resumed, params()).unwrap();
        b.restore(&saved, a.steps()).unwrap();
        let mut c = Adam::new(&restarted, params()).unwrap();
        for k in 2..5 {
            a.step(&grads(&straight, k)).unwrap();
            b.step(&grads(&resumed, k)).unwrap();
            c.step(&grads(&restarted, k)).unwrap();
        }
        assert_eq!(values(&straight), values(&resumed));
        assert_eq!(b.steps(), 5);
        // Without the moments the same gradients move the weights elsewhere.
        assert_ne!(values(&straight), values(&restarted));
    }

    #[test]
    fn restoring_names_a_missing_or_misshapen_moment() {
        let vars = setup();
        let mut a = Adam::new(&vars, params()).unwrap();
        let mut state = a.state().unwrap();
        state.remove("v.a.bias");
        let e = a.restore(&state, 1).unwrap_err().to_string();
        assert!(e.contains("v.a.bias"), "{e}");
        state.insert("v.a.bias".into(), Tensor::zeros(5, DType::F32, &Device::Cpu).unwrap());
        let e = a.restore(&state, 1).unwrap_err().to_string();
        assert!(e.contains("v.a.bias") && e.contains("shape"), "{e}");
    }
}
