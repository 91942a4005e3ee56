//! The embedded LLM's weights arrive whole: the four part wheels reassemble into the
//! pinned 253,113,024-byte GGUF, and candle reads it as Gemma 3 with its 262,144-token
//! SentencePiece vocabulary (from which the tokenizer will be built).

use candle::quantized::gguf_file;

#[test]
fn the_assembled_gguf_is_gemma3_with_its_vocabulary() {
    let path = models::ensure_split(&models::GEMMA).expect("Gemma GGUF (run `sagenav models fetch`)");
    assert_eq!(std::fs::metadata(&path).unwrap().len(), 253_113_024);
    let mut f = std::fs::File::open(&path).unwrap();
    let content = gguf_file::Content::read(&mut f).unwrap();
    let meta = &content.metadata;
    assert_eq!(meta["general.architecture"].to_string().unwrap(), "gemma3");
    assert_eq!(meta["tokenizer.ggml.model"].to_string().unwrap(), "llama");
    let tokens = meta["tokenizer.ggml.tokens"].to_vec().unwrap();
    assert_eq!(tokens.len(), 262_144);
    assert!(content.tensor_infos.contains_key("token_embd.weight"));
}

#[test]
fn the_tokenizer_built_from_the_vocabulary_round_trips_and_uses_whole_words() {
    let path = models::ensure_split(&models::GEMMA).expect("Gemma GGUF");
    let content = gguf_file::Content::read(&mut std::fs::File::open(&path).unwrap()).unwrap();
    let tok = planner::llm::tokenizer::from_gguf(&content).unwrap();
    for text in [
        "In a house, a toaster is most likely found in the kitchen.",
        "Cluster 3: Sofa, RemoteControl, Television -> living room",
        "tabs\tand\nnewlines, ünïcödé and 🦜",
        "",
    ] {
        let enc = tok.encode(text, false).unwrap();
        assert!(!enc.get_ids().contains(&3), "{text:?} produced <unk>");
        assert_eq!(tok.decode(enc.get_ids(), false).unwrap(), text, "round trip");
    }
    // SentencePiece merges whole common words into single pieces ("▁kitchen").
    let ids = tok.encode(" kitchen", false).unwrap().get_ids().to_vec();
    assert_eq!(ids.len(), 1, "{ids:?}");
    assert_eq!(tok.id_to_token(ids[0]).unwrap(), "▁kitchen");
    let sentence = tok.encode("In a house, a toaster is most likely found in the kitchen.", false).unwrap();
    assert!(sentence.len() <= 16, "{} pieces", sentence.len());
    // Control tokens are special, not text.
    assert_eq!(tok.token_to_id("<bos>"), Some(2));
}
