//! Weights kept in f16 for inference: products `y = x·Wᵀ + b` with `W` stored in half
//! precision and everything else (inputs, products, sums, outputs) in f32.
//!
//! Why: checkpoints store their weights in f16 and load them as f32, so the network
//! reads 9 MB of weights a step where 4.5 MB hold the same values. At batch 1 a product
//! is a matrix-vector product, bound by how fast the weights come from memory, and in
//! the control loop they come from far: rendering and perception between two acts push
//! them out of the cache (`bench policy --evict-mb`). A weight converted back from its
//! f16 copy is the f32 weight exactly, so only the order of the sums differs from
//! candle's f32 product ([`HalfLinear::exact`] refuses a matrix that f16 would round).
//!
//! Every output is summed in one fixed order, whatever the batch: one chain of fused
//! multiply-adds over the input in order, then the bias. So a sample gets the same
//! numbers alone and in any batch, and the AVX2 kernel and the portable one agree bit
//! for bit (tested).

use candle::{CpuStorage, CustomOp1, Layout, Module, Result, Shape, Tensor};
use candle_nn::{Linear, VarBuilder};
use half::f16;

/// candle-nn's linear layer (the same variables, initialization and product), which
/// [`Dense::compact`] switches to its f16 copy for inference.
#[derive(Clone, Debug)]
pub struct Dense {
    linear: Linear,
    half: Option<HalfLinear>,
}

/// candle-nn's `linear`, as a [`Dense`].
pub fn linear(inp: usize, out: usize, vb: VarBuilder) -> Result<Dense> {
    Ok(Dense { linear: candle_nn::linear(inp, out, vb)?, half: None })
}

/// candle-nn's `linear_no_bias`, as a [`Dense`].
pub fn linear_no_bias(inp: usize, out: usize, vb: VarBuilder) -> Result<Dense> {
    Ok(Dense { linear: candle_nn::linear_no_bias(inp, out, vb)?, half: None })
}

impl Dense {
    pub fn weight(&self) -> &Tensor {
        self.linear.weight()
    }

    pub fn bias(&self) -> Option<&Tensor> {
        self.linear.bias()
    }

    /// Whether the layer runs on its f16 copy.
    pub fn in_f16(&self) -> bool {
        self.half.is_some()
    }

    /// Runs on an f16 copy of the weights from now on, if they are f16 values (a loaded
    /// checkpoint's are). Changing the variables afterwards would not reach the layer.
    pub fn compact(&mut self) -> Result<()> {
        self.half = HalfLinear::exact(self.linear.weight(), self.linear.bias())?;
        Ok(())
    }
}

impl Module for Dense {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match &self.half {
            Some(h) => h.forward(x),
            None => self.linear.forward(x),
        }
    }
}

/// Output columns per panel of packed weights: two AVX2 vectors.
const PANEL: usize = 16;

/// `groups` independent weight matrices of `out × inp` (given in PyTorch's `(out, in)`
/// layout), each with an optional bias. One group is a linear layer; several, a batch of
/// them (the R-GCN's levels), applied to `x` `(groups, rows, inp)`.
///
/// Stored packed: each group's `Wᵀ` cut into panels of [`PANEL`] output columns, each
/// panel `(inp, PANEL)` contiguous (the last one padded with zero columns), so that the
/// kernel reads the weights once, in order.
#[derive(Clone, Debug)]
pub struct HalfLinear {
    w: Vec<f16>,
    bias: Option<Vec<f32>>,
    groups: usize,
    out: usize,
    inp: usize,
}

/// `w` `(n, k)` row-major, packed into panels (see [`HalfLinear`]).
fn pack(w: &[f16], n: usize, k: usize) -> Vec<f16> {
    let panels = n.div_ceil(PANEL);
    let mut packed = vec![f16::ZERO; panels * k * PANEL];
    for j in 0..n {
        let (p, c) = (j / PANEL, j % PANEL);
        for kk in 0..k {
            packed[(p * k + kk) * PANEL + c] = w[j * k + kk];
        }
    }
    packed
}

impl HalfLinear {
    /// From f32 weights `(out, inp)` or `(groups, out, inp)` and an optional bias `(out)`
    /// or `(groups, out)`, if every weight is an f16 value (else `None`: keep the f32
    /// product). A checkpoint's weights always are.
    pub fn exact(weight: &Tensor, bias: Option<&Tensor>) -> Result<Option<Self>> {
        let (groups, out, inp) = match weight.dims() {
            &[o, i] => (1, o, i),
            &[g, o, i] => (g, o, i),
            d => candle::bail!("half weights: a matrix or a stack of them expected, got {d:?}"),
        };
        let full: Vec<f32> = weight.flatten_all()?.to_vec1()?;
        let w: Vec<f16> = full.iter().map(|&v| f16::from_f32(v)).collect();
        if w.iter().zip(&full).any(|(h, &v)| h.to_f32().to_bits() != v.to_bits()) {
            return Ok(None);
        }
        let bias = match bias {
            Some(b) if b.elem_count() == groups * out => Some(b.flatten_all()?.to_vec1::<f32>()?),
            Some(b) => candle::bail!("half weights: bias of shape {:?} for {groups} × {out} outputs", b.dims()),
            None => None,
        };
        let w = w.chunks_exact(out * inp).flat_map(|g| pack(g, out, inp)).collect();
        Ok(Some(HalfLinear { w, bias, groups, out, inp }))
    }

    /// `x·Wᵀ + b` over the last dimension of `x` (one group), or per group over
    /// `x` `(groups, rows, inp)`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op1_no_bwd(self)
    }

    fn run(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        let (k, n) = (self.inp, self.out);
        let per_group = n.div_ceil(PANEL) * k * PANEL;
        for g in 0..self.groups {
            let w = &self.w[g * per_group..(g + 1) * per_group];
            let x = &x[g * rows * k..(g + 1) * rows * k];
            let y = &mut y[g * rows * n..(g + 1) * rows * n];
            products(w, n, k, x, rows, y);
            if let Some(b) = &self.bias {
                let b = &b[g * n..(g + 1) * n];
                for row in y.chunks_exact_mut(n) {
                    for (v, b) in row.iter_mut().zip(b) {
                        *v += b;
                    }
                }
            }
        }
    }
}

impl CustomOp1 for HalfLinear {
    fn name(&self) -> &'static str {
        "half-linear"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(data) = storage else { candle::bail!("half-linear: f32 input expected, got {:?}", candle::backend::BackendStorage::dtype(storage)) };
        let Some((start, end)) = layout.contiguous_offsets() else { candle::bail!("half-linear: contiguous input expected") };
        let x = &data[start..end];
        let dims = layout.shape().dims();
        if dims.last() != Some(&self.inp) {
            candle::bail!("half-linear: input {dims:?}, expected a last dimension of {}", self.inp);
        }
        if self.groups > 1 && (dims.len() != 3 || dims[0] != self.groups) {
            candle::bail!("half-linear: input {dims:?} for {} groups, expected ({}, rows, {})", self.groups, self.groups, self.inp);
        }
        let rows = x.len() / self.inp / self.groups;
        let mut y = vec![0f32; self.groups * rows * self.out];
        self.run(x, rows, &mut y);
        let mut shape = dims.to_vec();
        *shape.last_mut().expect("checked above") = self.out;
        Ok((CpuStorage::F32(y), Shape::from(shape)))
    }
}

/// `y[r][j] = Σ_k w[j][k]·x[r][k]` for `rows` rows of `x` `(rows, k)` and `w` packed
/// from `(n, k)`. Each output is one chain of fused multiply-adds over `k` in order,
/// whichever kernel runs and however many rows there are.
fn products(w: &[f16], n: usize, k: usize, x: &[f32], rows: usize, y: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if avx2::available() {
        return avx2::products(w, n, k, x, rows, y);
    }
    portable::products(w, n, k, x, rows, y);
}

/// `acc[d] = fma(a, x[d], acc[d])` for every `d`: one fused multiply-add per element, the
/// same bits whichever kernel runs (R-GCN message sums, `hsge`).
pub fn axpy(a: f32, x: &[f32], acc: &mut [f32]) {
    assert_eq!(x.len(), acc.len(), "axpy: slices of different lengths");
    #[cfg(target_arch = "x86_64")]
    if avx2::available() {
        return avx2::axpy(a, x, acc);
    }
    acc.iter_mut().zip(x).for_each(|(s, &v)| *s = a.mul_add(v, *s));
}

/// The same arithmetic as the AVX2 kernel, one output at a time.
mod portable {
    use super::*;

    pub fn products(w: &[f16], n: usize, k: usize, x: &[f32], rows: usize, y: &mut [f32]) {
        for r in 0..rows {
            for j in 0..n {
                let (p, c) = (j / PANEL, j % PANEL);
                let mut acc = 0f32;
                for kk in 0..k {
                    acc = w[(p * k + kk) * PANEL + c].to_f32().mul_add(x[r * k + kk], acc);
                }
                y[r * n + j] = acc;
            }
        }
    }
}

/// AVX2 + FMA + F16C: a tile of up to six rows of `x` by one or two panels, its sums in
/// registers, sixteen weights converted from f16 per two instructions. Panels are the
/// outer loop, so each is read once and stays in L1 for every row.
#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx2 {
    use super::*;
    use std::arch::x86_64::*;

    pub fn available() -> bool {
        is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") && is_x86_feature_detected!("f16c")
    }

    pub fn products(w: &[f16], n: usize, k: usize, x: &[f32], rows: usize, y: &mut [f32]) {
        assert!(w.len() >= n.div_ceil(PANEL) * k * PANEL && x.len() >= rows * k && y.len() >= rows * n, "half-linear: slices shorter than their shapes");
        // SAFETY: `available()` was checked by the caller; the tiles read inside `w`
        // (whole panels) and `x` (rows below `rows`), whose lengths were just checked.
        unsafe { products_avx2(w, n, k, x, rows, y) }
    }

    pub fn axpy(a: f32, x: &[f32], acc: &mut [f32]) {
        // SAFETY: `available()` was checked by the caller; the lengths are equal (checked by it too).
        unsafe { axpy_fma(a, x, acc) }
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn axpy_fma(a: f32, x: &[f32], acc: &mut [f32]) { unsafe {
        let (n, va) = (x.len(), _mm256_set1_ps(a));
        let mut d = 0;
        while d + 8 <= n {
            let p = acc.as_mut_ptr().add(d);
            _mm256_storeu_ps(p, _mm256_fmadd_ps(va, _mm256_loadu_ps(x.as_ptr().add(d)), _mm256_loadu_ps(p)));
            d += 8;
        }
        for e in d..n {
            acc[e] = a.mul_add(x[e], acc[e]);
        }
    } }

    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn products_avx2(w: &[f16], n: usize, k: usize, x: &[f32], rows: usize, y: &mut [f32]) { unsafe {
        let (wp, xp) = (w.as_ptr() as *const u16, x.as_ptr());
        let panels = n.div_ceil(PANEL);
        let mut p = 0;
        while p < panels {
            let two = p + 2 <= panels;
            let mut r = 0;
            while r < rows {
                let rr = (rows - r).min(6);
                match (rr, two) {
                    (1, true) => tile::<1, 2>(wp, k, xp, p, r, n, y),
                    (2, true) => tile::<2, 2>(wp, k, xp, p, r, n, y),
                    (1, false) => tile::<1, 1>(wp, k, xp, p, r, n, y),
                    (2, false) => tile::<2, 1>(wp, k, xp, p, r, n, y),
                    _ => {
                        for q in p..p + if two { 2 } else { 1 } {
                            match rr {
                                3 => tile::<3, 1>(wp, k, xp, q, r, n, y),
                                4 => tile::<4, 1>(wp, k, xp, q, r, n, y),
                                5 => tile::<5, 1>(wp, k, xp, q, r, n, y),
                                _ => tile::<6, 1>(wp, k, xp, q, r, n, y),
                            }
                        }
                    }
                }
                r += rr;
            }
            p += if two { 2 } else { 1 };
        }
    } }

    /// Rows `r0..r0 + R` of `x` by panels `p0..p0 + P` of `w`, into `y` `(rows, n)`.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize, const P: usize>(w: *const u16, k: usize, x: *const f32, p0: usize, r0: usize, n: usize, y: &mut [f32]) { unsafe {
        let mut acc = [[[_mm256_setzero_ps(); 2]; P]; R];
        for kk in 0..k {
            let mut wv = [[_mm256_setzero_ps(); 2]; P];
            for (p, v) in wv.iter_mut().enumerate() {
                let base = w.add(((p0 + p) * k + kk) * PANEL);
                v[0] = _mm256_cvtph_ps(_mm_loadu_si128(base as *const __m128i));
                v[1] = _mm256_cvtph_ps(_mm_loadu_si128(base.add(8) as *const __m128i));
            }
            for (r, a) in acc.iter_mut().enumerate() {
                let xv = _mm256_set1_ps(*x.add((r0 + r) * k + kk));
                for (ap, v) in a.iter_mut().zip(&wv) {
                    ap[0] = _mm256_fmadd_ps(v[0], xv, ap[0]);
                    ap[1] = _mm256_fmadd_ps(v[1], xv, ap[1]);
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            for (p, ap) in a.iter().enumerate() {
                let mut lanes = [0f32; PANEL];
                _mm256_storeu_ps(lanes.as_mut_ptr(), ap[0]);
                _mm256_storeu_ps(lanes.as_mut_ptr().add(8), ap[1]);
                let j0 = (p0 + p) * PANEL;
                let m = PANEL.min(n - j0);
                y[(r0 + r) * n + j0..(r0 + r) * n + j0 + m].copy_from_slice(&lanes[..m]);
            }
        }
    } }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle::Device;

    /// Random f16-exact weights `(out, inp)` and inputs `(rows, inp)`.
    fn case(rows: usize, out: usize, inp: usize, seed: f32) -> (Tensor, Tensor, Tensor) {
        let r = |len: usize, s: f32| -> Vec<f32> { (0..len).map(|i| f16::from_f32(((i as f32 * 0.618 + s).sin() * 43758.5).rem_euclid(1.0) - 0.5).to_f32()).collect() };
        let w = Tensor::from_vec(r(out * inp, seed), (out, inp), &Device::Cpu).unwrap();
        let b = Tensor::from_vec(r(out, seed + 1.0), out, &Device::Cpu).unwrap();
        let x = Tensor::from_vec(r(rows * inp, seed + 2.0).iter().map(|v| v * 3.7).collect::<Vec<_>>(), (rows, inp), &Device::Cpu).unwrap();
        (w, b, x)
    }

    fn gap(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
    }

    #[test]
    fn it_computes_candles_linear_layer_up_to_rounding() {
        // Widths that are and are not multiples of eight, batches below, at and above four.
        for &(rows, out, inp) in &[(1, 1024, 256), (1, 1024, 199), (3, 128, 389), (4, 6, 256), (49, 128, 385), (6, 7, 5)] {
            let (w, b, x) = case(rows, out, inp, rows as f32);
            let ours = HalfLinear::exact(&w, Some(&b)).unwrap().expect("f16 weights are exact").forward(&x).unwrap();
            let theirs = candle_nn::Linear::new(w.clone(), Some(b.clone()));
            let theirs = candle::Module::forward(&theirs, &x).unwrap();
            assert_eq!(ours.dims(), &[rows, out]);
            let scale: f32 = theirs.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap();
            assert!(gap(&ours, &theirs) <= 1e-5 * scale, "{rows}×{inp} → {out}: off by {} at outputs up to {scale}", gap(&ours, &theirs));
        }
    }

    #[test]
    fn a_row_gets_the_same_bits_alone_and_in_any_batch() {
        let (w, b, x) = case(9, 37, 203, 0.3);
        let layer = HalfLinear::exact(&w, Some(&b)).unwrap().unwrap();
        let batch = layer.forward(&x).unwrap().to_vec2::<f32>().unwrap();
        for (r, row) in batch.iter().enumerate() {
            let alone = layer.forward(&x.narrow(0, r, 1).unwrap()).unwrap().to_vec2::<f32>().unwrap();
            assert_eq!(&alone[0], row, "row {r}");
        }
        // Two rows, then three: the tiles change, the bits do not.
        for (r, n) in [(0, 2), (4, 3)] {
            let part = layer.forward(&x.narrow(0, r, n).unwrap()).unwrap().to_vec2::<f32>().unwrap();
            assert_eq!(part, batch[r..r + n].to_vec(), "rows {r}..{}", r + n);
        }
    }

    #[test]
    fn the_kernels_agree_bit_for_bit() {
        for &(rows, out, inp) in &[(1, 13, 203), (5, 9, 64), (8, 4, 7), (17, 70, 33), (2, 48, 16)] {
            let (w, _, x) = case(rows, out, inp, 0.7);
            let w: Vec<f16> = w.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|&v| f16::from_f32(v)).collect();
            let w = pack(&w, out, inp);
            let x: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
            let (mut a, mut b) = (vec![0f32; rows * out], vec![0f32; rows * out]);
            portable::products(&w, out, inp, &x, rows, &mut a);
            products(&w, out, inp, &x, rows, &mut b);
            assert_eq!(a, b, "{rows}×{inp} → {out}");
        }
    }

    #[test]
    fn groups_are_separate_layers() {
        let (w0, b0, x0) = case(5, 12, 40, 1.0);
        let (w1, b1, x1) = case(5, 12, 40, 2.0);
        let layer = HalfLinear::exact(&Tensor::stack(&[&w0, &w1], 0).unwrap(), Some(&Tensor::stack(&[&b0, &b1], 0).unwrap())).unwrap().unwrap();
        let y = layer.forward(&Tensor::stack(&[&x0, &x1], 0).unwrap()).unwrap();
        for (g, (w, b, x)) in [(w0, b0, x0), (w1, b1, x1)].into_iter().enumerate() {
            let alone = HalfLinear::exact(&w, Some(&b)).unwrap().unwrap().forward(&x).unwrap();
            assert_eq!(y.get(g).unwrap().to_vec2::<f32>().unwrap(), alone.to_vec2::<f32>().unwrap(), "group {g}");
        }
    }

    #[test]
    fn weights_that_f16_would_round_are_refused_and_bad_inputs_named() {
        let w = Tensor::new(&[[0.1f32, 0.2], [0.3, 0.4]], &Device::Cpu).unwrap();
        assert!(HalfLinear::exact(&w, None).unwrap().is_none(), "0.1 is not an f16 value");
        let (w, b, _) = case(1, 3, 8, 0.0);
        let layer = HalfLinear::exact(&w, Some(&b)).unwrap().unwrap();
        let err = layer.forward(&Tensor::zeros((2, 7), candle::DType::F32, &Device::Cpu).unwrap()).unwrap_err().to_string();
        assert!(err.contains("last dimension of 8"), "{err}");
    }
}
