//! The real all-MiniLM-L6-v2 in candle: padding no longer inflates similarities, batch and
//! single embeddings agree, and related categories score above unrelated ones.

use std::sync::OnceLock;

use scenegraph::{cosine, Embedder, TextEncoder};

fn encoder() -> &'static TextEncoder {
    static E: OnceLock<TextEncoder> = OnceLock::new();
    E.get_or_init(|| TextEncoder::load_default().expect("MiniLM (run `sagenav models fetch`)"))
}

#[test]
fn embeddings_are_unit_384_vectors_and_batching_changes_nothing() {
    let e = encoder();
    assert_eq!(e.dim(), 384);
    let batch = e.embed_batch(&["Toaster", "a kitchen counter with a sink"]).unwrap();
    let single = e.embed("Toaster").unwrap();
    assert!((batch[0].iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-4);
    assert!(cosine(&batch[0], &single) > 0.9999, "padding to the batch's longest must not change an embedding");
}

#[test]
fn similarities_match_the_reference_and_are_not_inflated_by_padding() {
    let e = encoder();
    let s = |a: &str, b: &str| cosine(&e.embed(a).unwrap(), &e.embed(b).unwrap());
    // FACTS.md: Toaster~Microwave 0.390, Toaster~Bed 0.320, Bed~Pillow 0.540.
    assert!((s("Toaster", "Microwave") - 0.390).abs() < 0.03, "{}", s("Toaster", "Microwave"));
    assert!((s("Toaster", "Bed") - 0.320).abs() < 0.03, "{}", s("Toaster", "Bed"));
    assert!((s("Bed", "Pillow") - 0.540).abs() < 0.03, "{}", s("Bed", "Pillow"));
    assert!(s("Bed", "Pillow") > s("Toaster", "Bed"));
}
