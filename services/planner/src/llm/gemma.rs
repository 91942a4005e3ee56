//! Gemma 3 (270M) forward pass over a GGUF, for log-likelihood scoring on the CPU.
//!
//! Written after `candle_transformers::models::quantized_gemma3`, with its three snags
//! fixed (FACTS.md): one pair of RoPE tables per frequency, sized to the context we use,
//! instead of a 131k-row table per layer; an additive mask that is right for a multi-token
//! forward on top of a KV cache (it sees the whole past, hides the future and what falls
//! outside a sliding window); and the final hidden state of every position, so one forward
//! scores a whole continuation. Q5_0 weights, for which candle has only a scalar kernel,
//! are re-quantized to Q8_0 at load (≈4× faster matmuls, same log-probs to 1e-2).
//!
//! The KV cache is a value ([`Cache`]): a prompt's cache is computed once and every
//! candidate continuation runs on a clone of it (tensors are shared, not copied).

use std::path::Path;

use candle::quantized::{gguf_file, GgmlDType, QMatMul, QTensor};
use candle::{DType, Device, IndexOp, Module, Result, Tensor, D};
use candle_nn::Embedding;
use candle_transformers::quantized_nn::RmsNorm;

/// RoPE tables for one base frequency: cos and sin, `(max_context, head_dim / 2)`.
struct Rope {
    cos: Tensor,
    sin: Tensor,
}

impl Rope {
    fn new(head_dim: usize, base: f32, max_context: usize, dev: &Device) -> Result<Self> {
        let inv: Vec<f32> = (0..head_dim).step_by(2).map(|i| 1.0 / base.powf(i as f32 / head_dim as f32)).collect();
        let inv = Tensor::new(inv.as_slice(), dev)?.reshape((1, head_dim / 2))?;
        let t = Tensor::arange(0u32, max_context as u32, dev)?.to_dtype(DType::F32)?.reshape((max_context, 1))?;
        let freqs = t.matmul(&inv)?;
        Ok(Rope { cos: freqs.cos()?, sin: freqs.sin()? })
    }

    fn apply(&self, x: &Tensor, pos: usize) -> Result<Tensor> {
        let (_, _, seq, _) = x.dims4()?;
        let cos = self.cos.narrow(0, pos, seq)?;
        let sin = self.sin.narrow(0, pos, seq)?;
        candle_nn::rotary_emb::rope(&x.contiguous()?, &cos, &sin)
    }
}

struct Layer {
    wq: QMatMul,
    wk: QMatMul,
    wv: QMatMul,
    wo: QMatMul,
    q_norm: RmsNorm,
    k_norm: RmsNorm,
    attn_norm: RmsNorm,
    post_attn_norm: RmsNorm,
    ffn_norm: RmsNorm,
    post_ffn_norm: RmsNorm,
    gate: QMatMul,
    up: QMatMul,
    down: QMatMul,
    /// `Some(w)` for a local (sliding-window) layer.
    window: Option<usize>,
}

/// Per-layer keys and values of the tokens seen so far.
#[derive(Clone, Default)]
pub struct Cache {
    kv: Vec<Option<(Tensor, Tensor)>>,
    len: usize,
}

impl Cache {
    /// Tokens held.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// Shapes read from the GGUF metadata.
#[derive(Debug, Clone, Copy)]
pub struct Shape {
    pub layers: usize,
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub embedding: usize,
    pub vocab: usize,
}

/// The model, loaded once and kept warm.
pub struct Gemma {
    embed: Embedding,
    layers: Vec<Layer>,
    norm: RmsNorm,
    output: QMatMul,
    rope_local: Rope,
    rope_global: Rope,
    shape: Shape,
    max_context: usize,
    dev: Device,
}

fn meta<'a>(ct: &'a gguf_file::Content, key: &str) -> Result<&'a gguf_file::Value> {
    ct.metadata.get(key).ok_or_else(|| candle::Error::Msg(format!("GGUF metadata `{key}` is missing")))
}

impl Gemma {
    /// Loads a Gemma 3 GGUF. `max_context` bounds prompt + continuation (RoPE table rows).
    pub fn load(path: &Path, max_context: usize) -> Result<(Self, gguf_file::Content)> {
        let mut file = std::fs::File::open(path).map_err(|e| candle::Error::Msg(format!("opening {}: {e}", path.display())))?;
        let ct = gguf_file::Content::read(&mut file)?;
        let dev = Device::Cpu;
        let u = |k: &str| -> Result<usize> { Ok(meta(&ct, &format!("gemma3.{k}"))?.to_u32()? as usize) };
        let f = |k: &str, d: f32| -> f32 { meta(&ct, &format!("gemma3.{k}")).and_then(|v| v.to_f32()).unwrap_or(d) };
        let (layers_n, heads, kv_heads, head_dim, embedding) =
            (u("block_count")?, u("attention.head_count")?, u("attention.head_count_kv")?, u("attention.key_length")?, u("embedding_length")?);
        let eps = f("attention.layer_norm_rms_epsilon", 1e-6) as f64;
        let window = u("attention.sliding_window")?;
        let pattern = u("attention.sliding_window_type").unwrap_or(6);
        let mut tensor = |name: &str| -> Result<QTensor> {
            let t = ct.tensor(&mut file, name, &dev)?;
            // candle's Q5_0 matmul is scalar; Q8_0 has SIMD kernels.
            if matches!(t.dtype(), GgmlDType::Q5_0 | GgmlDType::Q5_1) { QTensor::quantize(&t.dequantize(&dev)?, GgmlDType::Q8_0) } else { Ok(t) }
        };
        let embed_q = tensor("token_embd.weight")?;
        let vocab = embed_q.shape().dims()[0];
        let embed = Embedding::new(embed_q.dequantize(&dev)?, embedding);
        let output = QMatMul::from_qtensor(embed_q)?; // tied weights
        let norm = RmsNorm::from_qtensor(tensor("output_norm.weight")?, eps)?;
        let mut layers = Vec::with_capacity(layers_n);
        for i in 0..layers_n {
            let mut q = |s: &str| tensor(&format!("blk.{i}.{s}.weight"));
            let mm = |t: QTensor| QMatMul::from_qtensor(t);
            let rn = |t: QTensor| RmsNorm::from_qtensor(t, eps);
            layers.push(Layer {
                wq: mm(q("attn_q")?)?,
                wk: mm(q("attn_k")?)?,
                wv: mm(q("attn_v")?)?,
                wo: mm(q("attn_output")?)?,
                q_norm: rn(q("attn_q_norm")?)?,
                k_norm: rn(q("attn_k_norm")?)?,
                attn_norm: rn(q("attn_norm")?)?,
                post_attn_norm: rn(q("post_attention_norm")?)?,
                ffn_norm: rn(q("ffn_norm")?)?,
                post_ffn_norm: rn(q("post_ffw_norm")?)?,
                gate: mm(q("ffn_gate")?)?,
                up: mm(q("ffn_up")?)?,
                down: mm(q("ffn_down")?)?,
                window: ((i + 1) % pattern != 0).then_some(window),
            });
        }
        let rope_local = Rope::new(head_dim, f("rope.local_freq_base", 10_000.0), max_context, &dev)?;
        let rope_global = Rope::new(head_dim, f("rope.freq_base", 1_000_000.0), max_context, &dev)?;
        let shape = Shape { layers: layers_n, heads, kv_heads, head_dim, embedding, vocab };
        Ok((Gemma { embed, layers, norm, output, rope_local, rope_global, shape, max_context, dev }, ct))
    }

    pub fn shape(&self) -> Shape {
        self.shape
    }

    pub fn max_context(&self) -> usize {
        self.max_context
    }

    /// An empty cache for this model.
    pub fn cache(&self) -> Cache {
        Cache { kv: vec![None; self.layers.len()], len: 0 }
    }

    /// Additive mask `(seq, past + seq)`: 0 where query `i` may see key `j`, −∞ elsewhere.
    fn mask(&self, seq: usize, past: usize, window: Option<usize>) -> Result<Tensor> {
        let total = past + seq;
        let m: Vec<f32> = (0..seq)
            .flat_map(|i| {
                let qi = past + i;
                (0..total).map(move |j| {
                    let visible = j <= qi && window.is_none_or(|w| qi - j < w);
                    if visible { 0.0 } else { f32::NEG_INFINITY }
                })
            })
            .collect();
        Tensor::from_vec(m, (1, 1, seq, total), &self.dev)
    }

    /// Runs `tokens` after what `cache` holds; returns the final-normed hidden states
    /// `(seq, embedding)` and extends the cache.
    pub fn forward(&self, tokens: &[u32], cache: &mut Cache) -> Result<Tensor> {
        let seq = tokens.len();
        let past = cache.len;
        if seq == 0 {
            candle::bail!("forward over no tokens");
        }
        if past + seq > self.max_context {
            candle::bail!("context of {} tokens exceeds max_context {}", past + seq, self.max_context);
        }
        let s = self.shape;
        let ids = Tensor::new(tokens, &self.dev)?.unsqueeze(0)?;
        let mut x = (self.embed.forward(&ids)? * (s.embedding as f64).sqrt())?;
        let mask_local = self.mask(seq, past, self.layers.iter().find_map(|l| l.window))?;
        let mask_global = self.mask(seq, past, None)?;
        let scale = 1.0 / (s.head_dim as f64).sqrt();
        for (layer, slot) in self.layers.iter().zip(cache.kv.iter_mut()) {
            let h = layer.attn_norm.forward(&x)?;
            let heads = |t: Tensor, n: usize| t.reshape((1, seq, n, s.head_dim))?.transpose(1, 2)?.contiguous();
            let q = layer.q_norm.forward(&heads(layer.wq.forward(&h)?, s.heads)?)?;
            let k = layer.k_norm.forward(&heads(layer.wk.forward(&h)?, s.kv_heads)?)?;
            let v = heads(layer.wv.forward(&h)?, s.kv_heads)?;
            let rope = if layer.window.is_some() { &self.rope_local } else { &self.rope_global };
            let (q, k) = (rope.apply(&q, past)?, rope.apply(&k, past)?);
            let (k, v) = match slot.take() {
                Some((pk, pv)) => (Tensor::cat(&[&pk, &k], 2)?, Tensor::cat(&[&pv, &v], 2)?),
                None => (k, v),
            };
            *slot = Some((k.clone(), v.clone()));
            let rep = s.heads / s.kv_heads;
            let k = candle_transformers::utils::repeat_kv(k, rep)?.contiguous()?;
            let v = candle_transformers::utils::repeat_kv(v, rep)?.contiguous()?;
            let att = (q.matmul(&k.t()?)? * scale)?;
            let mask = if layer.window.is_some() { &mask_local } else { &mask_global };
            let att = candle_nn::ops::softmax_last_dim(&att.broadcast_add(mask)?)?;
            let o = att.matmul(&v)?.transpose(1, 2)?.reshape((1, seq, s.heads * s.head_dim))?;
            let o = layer.post_attn_norm.forward(&layer.wo.forward(&o)?)?;
            let x1 = (o + &x)?;
            let h = layer.ffn_norm.forward(&x1)?;
            let g = candle_nn::ops::silu(&layer.gate.forward(&h)?)?;
            let m = layer.down.forward(&(g * layer.up.forward(&h)?)?)?;
            x = (layer.post_ffn_norm.forward(&m)? + x1)?;
        }
        cache.len += seq;
        self.norm.forward(&x.i(0)?)
    }

    /// Log-softmax over the vocabulary of the hidden states `(n, embedding)` → `(n, vocab)`.
    pub fn log_probs(&self, hidden: &Tensor) -> Result<Tensor> {
        let logits = self.output.forward(hidden)?;
        candle_nn::ops::log_softmax(&logits, D::Minus1)
    }

    /// Sum of log P(continuation | prompt) given the prompt's cache and the log-probs of
    /// the prompt's last position (`first`: a `(vocab,)` row).
    pub fn score_continuation(&self, cache: &Cache, first: &Tensor, continuation: &[u32]) -> Result<f32> {
        let Some((&head, rest)) = continuation.split_first() else { return Ok(0.0) };
        let mut total = first.i(head as usize)?.to_scalar::<f32>()?;
        if !rest.is_empty() {
            let mut c = cache.clone();
            // Positions 0..n-1 of the continuation predict tokens 1..n.
            let hidden = self.forward(&continuation[..continuation.len() - 1], &mut c)?;
            let lp = self.log_probs(&hidden)?;
            let idx = Tensor::new(rest, &self.dev)?.unsqueeze(1)?;
            total += lp.gather(&idx, 1)?.sum_all()?.to_scalar::<f32>()?;
        }
        Ok(total)
    }

    /// Greedy decoding of up to `max_tokens` after the prompt's cache, stopping at any of `stop` (sorted).
    pub fn generate(&self, cache: &mut Cache, first: &Tensor, max_tokens: usize, stop: &[u32]) -> Result<Vec<u32>> {
        let mut out = Vec::new();
        let mut row = first.clone();
        while out.len() < max_tokens {
            let next = row.argmax(D::Minus1)?.to_scalar::<u32>()?;
            if stop.binary_search(&next).is_ok() {
                break;
            }
            out.push(next);
            if cache.len + 1 > self.max_context {
                break;
            }
            let h = self.forward(&[next], cache)?;
            row = self.log_probs(&h)?.i(0)?;
        }
        Ok(out)
    }
}
