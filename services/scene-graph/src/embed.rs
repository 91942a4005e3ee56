//! Semantic embeddings f_i (SAGE-Nav §IV-B.1): all-MiniLM-L6-v2 run in-process with
//! candle, mean-pooled over real tokens and L2-normalised, with every text embedded once.
//!
//! The shipped tokenizer.json pads and truncates to 128 tokens; left that way every pair
//! of short labels comes out at ≈0.93 cosine (FACTS.md). Padding is reset to the batch's
//! longest sequence and the attention mask is honoured in pooling.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use candle::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::bert::{BertModel, Config, DTYPE};
use tokenizers::{PaddingParams, PaddingStrategy, Tokenizer, TruncationParams};

use crate::error::{GraphError, Result};

/// Anything that turns text into a unit-length embedding.
pub trait Embedder: Send + Sync {
    /// The embedding of `text`; implementations cache.
    fn embed(&self, text: &str) -> Result<Arc<[f32]>>;
    /// Embedding width.
    fn dim(&self) -> usize;
}

/// all-MiniLM-L6-v2 on the CPU.
pub struct TextEncoder {
    model: BertModel,
    tokenizer: Tokenizer,
    device: Device,
    cache: Mutex<HashMap<String, Arc<[f32]>>>,
    dim: usize,
}

impl TextEncoder {
    /// Loads the model from the cache, fetching it first if needed.
    pub fn load_default() -> Result<TextEncoder> {
        let dir = models::ensure(&models::MINILM)?;
        TextEncoder::load(&dir)
    }

    /// [`TextEncoder::load_default`] with every category name already embedded, as
    /// `embed` embeds it (one at a time, so the values are the same): a long-running
    /// loop then never meets a cold cache, which cost a step 11–13 ms per new name —
    /// the p99 of the first `bench loop` condition was 59 ms from that alone.
    pub fn load_warm() -> Result<TextEncoder> {
        let enc = TextEncoder::load_default()?;
        for c in domain::Category::ALL {
            enc.embed(c.name())?;
        }
        Ok(enc)
    }

    /// Loads config.json, tokenizer.json and model.safetensors from `dir`.
    pub fn load(dir: &Path) -> Result<TextEncoder> {
        let read = |f: &str| std::fs::read(dir.join(f)).map_err(|e| GraphError::Encoder(format!("{}: {e}", dir.join(f).display())));
        let config: Config = serde_json::from_slice(&read("config.json")?).map_err(|e| GraphError::Encoder(format!("config.json: {e}")))?;
        let device = Device::Cpu;
        let vb = VarBuilder::from_buffered_safetensors(read("model.safetensors")?, DTYPE, &device)?;
        let model = BertModel::load(vb, &config)?;
        let mut tokenizer = Tokenizer::from_file(dir.join("tokenizer.json")).map_err(|e| GraphError::Encoder(format!("tokenizer.json: {e}")))?;
        tokenizer.with_padding(Some(PaddingParams { strategy: PaddingStrategy::BatchLongest, ..Default::default() }));
        tokenizer
            .with_truncation(Some(TruncationParams { max_length: 128, ..Default::default() }))
            .map_err(|e| GraphError::Encoder(e.to_string()))?;
        Ok(TextEncoder { model, tokenizer, device, cache: Mutex::new(HashMap::new()), dim: config.hidden_size })
    }

    /// Embeds a batch (no cache), one unit vector per text.
    pub fn embed_batch(&self, texts: &[&str]) -> Result<Vec<Vec<f32>>> {
        if texts.is_empty() {
            return Ok(vec![]);
        }
        let enc = self.tokenizer.encode_batch(texts.to_vec(), true).map_err(|e| GraphError::Encoder(e.to_string()))?;
        let (b, n) = (enc.len(), enc[0].get_ids().len());
        let ids: Vec<u32> = enc.iter().flat_map(|e| e.get_ids().iter().copied()).collect();
        let mask: Vec<u32> = enc.iter().flat_map(|e| e.get_attention_mask().iter().copied()).collect();
        let ids = Tensor::from_vec(ids, (b, n), &self.device)?;
        let mask = Tensor::from_vec(mask, (b, n), &self.device)?;
        let types = ids.zeros_like()?;
        let hidden = self.model.forward(&ids, &types, Some(&mask))?; // (b, n, d)
        let m = mask.to_dtype(DType::F32)?.unsqueeze(2)?; // (b, n, 1)
        let summed = hidden.broadcast_mul(&m)?.sum(1)?; // (b, d)
        let counts = m.sum(1)?; // (b, 1)
        let mean = summed.broadcast_div(&counts)?;
        let norm = mean.sqr()?.sum_keepdim(1)?.sqrt()?;
        let unit = mean.broadcast_div(&norm)?;
        Ok(unit.to_vec2::<f32>()?)
    }
}

impl Embedder for TextEncoder {
    fn embed(&self, text: &str) -> Result<Arc<[f32]>> {
        if let Some(v) = self.cache.lock().expect("embedding cache").get(text) {
            return Ok(v.clone());
        }
        let v: Arc<[f32]> = self.embed_batch(&[text])?.remove(0).into();
        self.cache.lock().expect("embedding cache").insert(text.to_string(), v.clone());
        Ok(v)
    }
    fn dim(&self) -> usize {
        self.dim
    }
}

/// Cosine similarity of two vectors (0 when either is zero).
pub fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let (mut dot, mut na, mut nb) = (0.0f32, 0.0f32, 0.0f32);
    for (x, y) in a.iter().zip(b) {
        dot += x * y;
        na += x * x;
        nb += y * y;
    }
    if na == 0.0 || nb == 0.0 { 0.0 } else { dot / (na.sqrt() * nb.sqrt()) }
}
