//! The embedded LLM's parts, built so far: the tokenizer from the GGUF's vocabulary.

pub mod tokenizer;
