//! Gemma's tokenizer built from the GGUF's own vocabulary.
//!
//! No tokenizer.json ships on the registries (FACTS.md). The GGUF carries a SentencePiece
//! vocabulary (`tokenizer.ggml.model = "llama"`: pieces, scores, types; no merges) and
//! candle's GGUF tokenizer reads only "gpt2" vocabularies. So the BPE merges are derived
//! from the vocabulary as Hugging Face's SentencePiece converter does. For each piece, in
//! id order, every split into two pieces of the vocabulary is a merge, ordered by the
//! pair's ids. All merges are then stably sorted by the merged piece's score, highest
//! first. Characters outside the vocabulary fall back to byte pieces `<0xXX>`. Spaces
//! become `▁`, and no space prefix is added (`tokenizer.ggml.add_space_prefix = false`).

use std::collections::HashMap;

use candle::quantized::gguf_file;
use tokenizers::decoders::byte_fallback::ByteFallback;
use tokenizers::decoders::fuse::Fuse;
use tokenizers::decoders::sequence::Sequence;
use tokenizers::models::bpe::BPE;
use tokenizers::normalizers::replace::Replace;
use tokenizers::{AddedToken, DecoderWrapper, Tokenizer};

/// Errors building the tokenizer.
#[derive(Debug, thiserror::Error)]
pub enum TokenizerError {
    #[error("GGUF metadata `{0}` is missing or has the wrong type")]
    Metadata(&'static str),
    #[error("GGUF tokenizer model is {0:?}; only SentencePiece (\"llama\") vocabularies are supported")]
    Model(String),
    #[error("building the tokenizer: {0}")]
    Build(String),
}

fn build_err(e: impl std::fmt::Display) -> TokenizerError {
    TokenizerError::Build(e.to_string())
}

/// SentencePiece token types as GGUF stores them.
const CONTROL: i32 = 3;

/// Derives HF-style BPE merges from SentencePiece pieces and scores.
pub fn derive_merges(pieces: &[String], scores: &[f32]) -> Vec<(String, String)> {
    let vocab: HashMap<&str, usize> = pieces.iter().enumerate().map(|(i, p)| (p.as_str(), i)).collect();
    let mut merges: Vec<(usize, usize, f32)> = Vec::new();
    for (id, piece) in pieces.iter().enumerate() {
        let bounds: Vec<usize> = piece.char_indices().map(|(i, _)| i).skip(1).collect();
        let mut local: Vec<(usize, usize, f32)> = bounds
            .iter()
            .filter_map(|&b| Some((*vocab.get(&piece[..b])?, *vocab.get(&piece[b..])?, scores[id])))
            .collect();
        local.sort_by_key(|m| (m.0, m.1));
        merges.extend(local);
    }
    // Stable: equal scores keep the per-piece order above.
    merges.sort_by(|a, b| b.2.total_cmp(&a.2));
    merges.into_iter().map(|(l, r, _)| (pieces[l].clone(), pieces[r].clone())).collect()
}

/// A metadata array, each element converted by `f`; any failure names the key.
fn array<T>(
    meta: &HashMap<String, gguf_file::Value>,
    key: &'static str,
    f: impl Fn(&gguf_file::Value) -> candle::Result<T>,
) -> Result<Vec<T>, TokenizerError> {
    let values = meta.get(key).and_then(|v| v.to_vec().ok()).ok_or(TokenizerError::Metadata(key))?;
    values.iter().map(f).collect::<candle::Result<_>>().map_err(|_| TokenizerError::Metadata(key))
}

/// The tokenizer of a SentencePiece GGUF (Gemma 3's). BOS is not added here: callers
/// prepend `bos_token_id` where the model expects it.
pub fn from_gguf(content: &gguf_file::Content) -> Result<Tokenizer, TokenizerError> {
    let meta = &content.metadata;
    let model = meta.get("tokenizer.ggml.model").and_then(|v| v.to_string().ok()).ok_or(TokenizerError::Metadata("tokenizer.ggml.model"))?;
    if model != "llama" {
        return Err(TokenizerError::Model(model.clone()));
    }
    let pieces: Vec<String> = array(meta, "tokenizer.ggml.tokens", |v| v.to_string().cloned())?;
    let scores: Vec<f32> = array(meta, "tokenizer.ggml.scores", |v| v.to_f32())?;
    let types: Vec<i32> = array(meta, "tokenizer.ggml.token_type", |v| v.to_i32())?;
    if scores.len() != pieces.len() || types.len() != pieces.len() {
        return Err(TokenizerError::Metadata("tokenizer.ggml.scores"));
    }
    let merges = derive_merges(&pieces, &scores);
    let vocab: tokenizers::models::bpe::Vocab = pieces.iter().enumerate().map(|(i, p)| (p.clone(), i as u32)).collect();
    let unk = meta.get("tokenizer.ggml.unknown_token_id").and_then(|v| v.to_u32().ok()).unwrap_or(3) as usize;
    let bpe = BPE::builder()
        .vocab_and_merges(vocab, merges)
        .unk_token(pieces[unk].clone())
        .fuse_unk(true)
        .byte_fallback(true)
        .build()
        .map_err(build_err)?;
    let mut tok = Tokenizer::new(bpe);
    tok.with_normalizer(Some(Replace::new(" ", "▁").map_err(build_err)?)).map_err(build_err)?;
    let decoder: Vec<DecoderWrapper> = vec![Replace::new("▁", " ").map_err(build_err)?.into(), ByteFallback::new().into(), Fuse::new().into()];
    tok.with_decoder(Some(Sequence::new(decoder)));
    let special: Vec<AddedToken> = pieces.iter().zip(&types).filter(|(_, t)| **t == CONTROL).map(|(p, _)| AddedToken::from(p.clone(), true)).collect();
    tok.add_special_tokens(special).map_err(build_err)?;
    Ok(tok)
}
