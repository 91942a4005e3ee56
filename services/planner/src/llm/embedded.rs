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
use super::prompts::{compatibility_prompt, Relation};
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
/// compatibility by calibrated log-likelihoods (see [`EmbeddedBackend::compatibility`]).
pub struct EmbeddedBackend {
    lm: EmbeddedLm,
    model_id: String,
    /// Calibrated scores by (relation, target, continuation); the vocabulary is closed,
    /// so this saturates at a few thousand entries.
    scores: Mutex<HashMap<(Relation, String, String), f32>>,
    /// Mean over the reference targets of log P(continuation | prompt), by (relation, continuation).
    baseline: Mutex<HashMap<(Relation, String), f32>>,
    /// The targets the baseline averages over (the 22 navigation targets, as words).
    reference: Vec<String>,
}

impl EmbeddedBackend {
    pub fn new(lm: EmbeddedLm, model_id: impl Into<String>) -> Self {
        let reference = domain::Category::targets().iter().map(|c| super::words(c.name())).collect();
        EmbeddedBackend { lm, model_id: model_id.into(), scores: Mutex::new(HashMap::new()), baseline: Mutex::new(HashMap::new()), reference }
    }

    /// Loads the pinned Gemma GGUF from the model cache (`sagenav models fetch`).
    pub fn load_default() -> Result<Self, LlmError> {
        let path = models::ensure_split(&models::GEMMA).map_err(|e| LlmError::Backend(e.to_string()))?;
        Ok(Self::new(EmbeddedLm::load(&path)?, format!("gemma3-270m-q4_k_m@{}", &models::GEMMA.sha256[..12])))
    }

    pub fn lm(&self) -> &EmbeddedLm {
        &self.lm
    }

    fn raw(&self, rel: Relation, target: &str, continuation: &str) -> Result<f32, LlmError> {
        let p = self.lm.prompt(&compatibility_prompt(rel, target), "")?;
        Ok(self.lm.score(&p, &[continuation.to_string()])?[0].0)
    }

    fn baseline(&self, rel: Relation, continuation: &str) -> Result<f32, LlmError> {
        let k = (rel, continuation.to_string());
        if let Some(&b) = self.baseline.lock().expect("baseline lock").get(&k) {
            return Ok(b);
        }
        let mut sum = 0.0;
        for t in &self.reference {
            sum += self.raw(rel, t, continuation)?;
        }
        let b = sum / self.reference.len().max(1) as f32;
        self.baseline.lock().expect("baseline lock").insert(k, b);
        Ok(b)
    }

    /// `log P(c | q) − mean_q' log P(c | q')`: how much more likely the continuation is
    /// after this target than after the average one. Raw likelihoods favour what is
    /// likely after any object ("kitchen"); the baseline removes that.
    pub fn calibrated(&self, rel: Relation, target: &str, continuation: &str) -> Result<f32, LlmError> {
        let k = (rel, target.to_string(), continuation.to_string());
        if let Some(&s) = self.scores.lock().expect("score lock").get(&k) {
            return Ok(s);
        }
        let s = self.raw(rel, target, continuation)? - self.baseline(rel, continuation)?;
        self.scores.lock().expect("score lock").insert(k, s);
        Ok(s)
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

    /// Each place is scored by its phrases, each phrase on its own.
    fn scores_phrases(&self) -> bool {
        true
    }

    /// Each phrase's calibrated score: a summary's after "a {q} is most likely found in
    /// the", a member's after "a {q} is usually found next to the".
    fn phrase_scores(&self, target: &str, phrases: &[super::Phrase]) -> Result<Vec<f32>, LlmError> {
        phrases.iter().map(|(rel, text)| self.calibrated(*rel, target, &format!(" {text}"))).collect()
    }

    /// A place's log-compatibility with the target: [`super::place_score`] of its
    /// summary's and members' phrase scores. The summary carries the room-level guess,
    /// the members the object co-occurrence the LLM knows.
    fn compatibility(&self, target: &str, places: &[super::Place]) -> Result<Vec<f32>, LlmError> {
        let mut out = Vec::with_capacity(places.len());
        for p in places {
            let s = self.phrase_scores(target, &super::place_phrases(p))?;
            out.push(super::place_score(s[0], &s[1..]));
        }
        super::validate_scores(out, places.len())
    }
}
