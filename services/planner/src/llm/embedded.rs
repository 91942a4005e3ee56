//! The embedded language model: Gemma 3 270M with its GGUF-built tokenizer, loaded once
//! and kept warm, answering the two questions a base model answers well — how likely is
//! this continuation, and what follows this few-shot prefix.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Mutex;
use std::time::Instant;

use candle::{IndexOp, Tensor};
use tokenizers::Tokenizer;

use super::gemma::{Cache, Gemma};
use super::LlmError;

/// Prompt + continuation budget. The planner's prompts stay under 400 tokens.
pub const MAX_CONTEXT: usize = 1024;

/// A prompt run through the model: its cache and the log-probs of the next token.
#[derive(Clone)]
pub struct Prompted {
    cache: Cache,
    next: Tensor,
}

/// Gemma 3 270M, in process.
pub struct EmbeddedLm {
    model: Gemma,
    tok: Tokenizer,
    bos: u32,
    /// `<eos>` and every piece holding a line break (Gemma has `\n`, `\n\n`, …) or a
    /// comma: a label ends there, and a base model likes to go on listing.
    stops: Vec<u32>,
    /// Prompt heads (few-shot prefixes) already run, by text.
    heads: Mutex<HashMap<String, Prompted>>,
    pub load_seconds: f64,
}

fn model_err(e: candle::Error) -> LlmError {
    LlmError::Backend(format!("embedded model: {e}"))
}

impl EmbeddedLm {
    /// Loads the GGUF at `path` (see `models::GEMMA`).
    pub fn load(path: &Path) -> Result<Self, LlmError> {
        let t0 = Instant::now();
        let (model, content) = Gemma::load(path, MAX_CONTEXT).map_err(model_err)?;
        let tok = super::tokenizer::from_gguf(&content).map_err(|e| LlmError::Backend(e.to_string()))?;
        let id = |t: &str| tok.token_to_id(t).ok_or_else(|| LlmError::Backend(format!("vocabulary lacks {t:?}")));
        let bos = id("<bos>")?;
        let mut stops: Vec<u32> = tok.get_vocab(true).into_iter().filter(|(p, _)| p.contains('\n') || p.contains(',')).map(|(_, i)| i).collect();
        stops.push(id("<eos>")?);
        stops.sort_unstable();
        Ok(EmbeddedLm { model, tok, bos, stops, heads: Mutex::new(HashMap::new()), load_seconds: t0.elapsed().as_secs_f64() })
    }

    pub fn encode(&self, text: &str) -> Result<Vec<u32>, LlmError> {
        Ok(self.tok.encode(text, false).map_err(|e| LlmError::Backend(format!("tokenizing: {e}")))?.get_ids().to_vec())
    }

    fn run(&self, mut p: Prompted, tokens: &[u32]) -> Result<Prompted, LlmError> {
        if tokens.is_empty() {
            return Ok(p);
        }
        let h = self.model.forward(tokens, &mut p.cache).map_err(model_err)?;
        let last = h.i(tokens.len() - 1).and_then(|r| r.unsqueeze(0)).map_err(model_err)?;
        p.next = self.model.log_probs(&last).and_then(|t| t.i(0)).map_err(model_err)?;
        Ok(p)
    }

    /// `<bos>` + `head` + `tail`. The head's state is computed once and reused, so put
    /// the fixed few-shot part in `head` and end it at a line break.
    pub fn prompt(&self, head: &str, tail: &str) -> Result<Prompted, LlmError> {
        let cached = self.heads.lock().expect("prompt cache lock").get(head).cloned();
        let start = match cached {
            Some(p) => p,
            None => {
                let mut tokens = vec![self.bos];
                tokens.extend(self.encode(head)?);
                let empty = Prompted { cache: self.model.cache(), next: Tensor::zeros(1, candle::DType::F32, &candle::Device::Cpu).map_err(model_err)? };
                let p = self.run(empty, &tokens)?;
                self.heads.lock().expect("prompt cache lock").insert(head.to_string(), p.clone());
                p
            }
        };
        let tail = self.encode(tail)?;
        if start.cache.len() + tail.len() + 16 > self.model.max_context() {
            return Err(LlmError::Backend(format!("prompt of {} tokens exceeds the context", start.cache.len() + tail.len())));
        }
        self.run(start, &tail)
    }

    /// Σ log P(continuation | prompt) for each continuation, with its token count.
    pub fn score(&self, prompt: &Prompted, continuations: &[String]) -> Result<Vec<(f32, usize)>, LlmError> {
        continuations
            .iter()
            .map(|c| {
                let ids = self.encode(c)?;
                if prompt.cache.len() + ids.len() > self.model.max_context() {
                    return Err(LlmError::Backend("continuation exceeds the context".into()));
                }
                Ok((self.model.score_continuation(&prompt.cache, &prompt.next, &ids).map_err(model_err)?, ids.len()))
            })
            .collect()
    }

    /// Greedy completion up to a line break, a comma, `<eos>` or `max_tokens`.
    pub fn complete_line(&self, prompt: &Prompted, max_tokens: usize) -> Result<String, LlmError> {
        let mut cache = prompt.cache.clone();
        let ids = self.model.generate(&mut cache, &prompt.next, max_tokens, &self.stops).map_err(model_err)?;
        self.tok.decode(&ids, false).map_err(|e| LlmError::Backend(format!("decoding: {e}")))
    }
}

/// Longest summary the embedded model may write, in tokens.
const SUMMARY_TOKENS: usize = 8;

/// [`EmbeddedLm`] as a planner backend: summaries by greedy few-shot completion,
/// compatibility by the log-likelihood of the target after each place's description.
pub struct EmbeddedBackend {
    lm: EmbeddedLm,
    model_id: String,
    /// Mean over the reference targets of log P(summary | target prompt), by summary.
    baseline: Mutex<HashMap<String, f32>>,
    /// The targets the baseline averages over (the 22 navigation targets, as words).
    reference: Vec<String>,
}

impl EmbeddedBackend {
    pub fn new(lm: EmbeddedLm, model_id: impl Into<String>) -> Self {
        let reference = domain::Category::targets().iter().map(|c| super::words(c.name())).collect();
        EmbeddedBackend { lm, model_id: model_id.into(), baseline: Mutex::new(HashMap::new()), reference }
    }

    /// Loads the pinned Gemma GGUF from the model cache (`sagenav models fetch`).
    pub fn load_default() -> Result<Self, LlmError> {
        let path = models::ensure_split(&models::GEMMA).map_err(|e| LlmError::Backend(e.to_string()))?;
        Ok(Self::new(EmbeddedLm::load(&path)?, format!("gemma3-270m-q4_k_m@{}", &models::GEMMA.sha256[..12])))
    }

    pub fn lm(&self) -> &EmbeddedLm {
        &self.lm
    }
}

impl super::LlmBackend for EmbeddedBackend {
    fn name(&self) -> &str {
        "embedded"
    }

    fn model_id(&self) -> String {
        self.model_id.clone()
    }

    fn summarize(&self, members: &[String]) -> Result<String, LlmError> {
        let p = self.lm.prompt(super::prompts::SUMMARY_HEAD, &super::prompts::summary_tail(members))?;
        super::validate_summary(&self.lm.complete_line(&p, SUMMARY_TOKENS)?)
    }

    /// Calibrated log-likelihood of each place's summary after the target's prompt:
    /// `log P(" summary" | q) − mean_q' log P(" summary" | q')` over the reference
    /// targets q'. Raw likelihoods favour summaries that are likely after any object
    /// ("kitchen"); the baseline removes that, leaving what is specific to q.
    fn compatibility(&self, target: &str, places: &[super::Place]) -> Result<Vec<f32>, LlmError> {
        let with_target = self.lm.prompt(&super::prompts::compatibility_prompt(target), "")?;
        let conts: Vec<String> = places.iter().map(|p| format!(" {}", p.summary)).collect();
        let scored = self.lm.score(&with_target, &conts)?;
        let mut out = Vec::with_capacity(places.len());
        for (c, (lp, _)) in conts.iter().zip(scored) {
            out.push(lp - self.baseline(c)?);
        }
        super::validate_scores(out, places.len())
    }
}

impl EmbeddedBackend {
    fn baseline(&self, continuation: &str) -> Result<f32, LlmError> {
        if let Some(&b) = self.baseline.lock().expect("baseline lock").get(continuation) {
            return Ok(b);
        }
        let mut sum = 0.0;
        for t in &self.reference {
            let p = self.lm.prompt(&super::prompts::compatibility_prompt(t), "")?;
            sum += self.lm.score(&p, &[continuation.to_string()])?[0].0;
        }
        let b = sum / self.reference.len().max(1) as f32;
        self.baseline.lock().expect("baseline lock").insert(continuation.to_string(), b);
        Ok(b)
    }
}
