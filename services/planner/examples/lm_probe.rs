//! Probes the embedded model's summaries and compatibility scores by hand:
//! `cargo run --release -p sagenav-planner --example lm_probe`.
use planner::llm::{embedded::EmbeddedBackend, LlmBackend, Place};
fn main() {
    let b = EmbeddedBackend::load_default().unwrap();
    eprintln!("load {:.2}s", b.lm().load_seconds);
    let clusters: [&[&str]; 6] = [
        &["toaster", "sink", "counter top"],
        &["bed", "pillow", "dresser"],
        &["toilet", "towel", "soap bottle"],
        &["sofa", "television", "TV stand"],
        &["desk", "chair", "book"],
        &["fridge", "microwave", "cabinet"],
    ];
    let mut places = Vec::new();
    for (i, m) in clusters.iter().enumerate() {
        let m: Vec<String> = m.iter().map(|s| s.to_string()).collect();
        let t = std::time::Instant::now();
        let s = b.summarize(&m);
        eprintln!("{m:?} -> {s:?} {:.0} ms", t.elapsed().as_secs_f64() * 1e3);
        places.push(Place { id: i as u64 + 1, summary: s.unwrap_or_else(|_| "area".into()), members: m });
    }
    for target in ["alarm clock", "kettle", "remote control", "laptop", "garbage can", "pot", "floor lamp", "cell phone"] {
        let t = std::time::Instant::now();
        let s = b.compatibility(target, &places).unwrap();
        let best = s.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).unwrap().0;
        eprintln!("{target}: best {:?} {:?} {:.0} ms", places[best].summary, s.iter().map(|v| (v * 10.0).round() / 10.0).collect::<Vec<_>>(), t.elapsed().as_secs_f64() * 1e3);
    }
}
