//! The OpenAI-compatible backend against a real server: llama.cpp's (llama-cpp-python
//! 0.3.36) serving the same Gemma GGUF, started here. `.ci/run` installs it into
//! `~/.cache/sagenav/llama-venv` (`SAGENAV_LLAMA_PYTHON` overrides the interpreter).

use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use planner::llm::openai::{Format, OpenAiBackend, OpenAiConfig};
use planner::llm::{LlmBackend, Place};

struct ServerProcess(Child);

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn python() -> String {
    std::env::var("SAGENAV_LLAMA_PYTHON").unwrap_or_else(|_| format!("{}/.cache/sagenav/llama-venv/bin/python", std::env::var("HOME").unwrap_or_default()))
}

fn start() -> (ServerProcess, String) {
    let model = models::ensure_split(&models::GEMMA).expect("Gemma GGUF (run `sagenav models fetch`)");
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let py = python();
    assert!(std::path::Path::new(&py).exists(), "{py} is missing: run .ci/run (it installs llama-cpp-python[server]) or set SAGENAV_LLAMA_PYTHON");
    let child = Command::new(&py)
        .args(["-m", "llama_cpp.server", "--model"])
        .arg(&model)
        .args(["--host", "127.0.0.1", "--port", &port.to_string(), "--logits_all", "true", "--n_threads", "1", "--n_ctx", "1024"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("starting llama_cpp.server");
    let server = ServerProcess(child);
    let url = format!("http://127.0.0.1:{port}");
    let t0 = Instant::now();
    let http = reqwest::blocking::Client::new();
    while http.get(format!("{url}/v1/models")).timeout(Duration::from_secs(2)).send().map(|r| r.status().is_success()).unwrap_or(false) == false {
        assert!(t0.elapsed() < Duration::from_secs(120), "llama server did not come up in 120 s");
        std::thread::sleep(Duration::from_millis(250));
    }
    (server, url)
}

#[test]
fn a_real_llama_cpp_server_chooses_only_offered_ids_in_its_own_json_form() {
    let (_server, url) = start();
    let mut cfg = OpenAiConfig::new(url);
    cfg.timeout = Duration::from_secs(60);
    let b = Arc::new(OpenAiBackend::new(cfg).unwrap());
    let places = vec![
        Place { id: 17, summary: "kitchen".into(), members: vec!["sink".into(), "toaster".into()] },
        Place { id: 42, summary: "bedroom".into(), members: vec!["bed".into(), "pillow".into()] },
        Place { id: 5, summary: "bathroom".into(), members: vec!["toilet".into(), "towel".into()] },
    ];
    for target in ["alarm clock", "kettle", "toilet paper"] {
        let s = b.compatibility(target, &places).expect("a grammar-constrained choice is always valid");
        assert_eq!(s.len(), 3);
        assert_eq!(s.iter().filter(|v| **v > 0.0).count(), 1, "exactly one place chosen: {s:?}");
    }
    // The server rejects OpenAI's json_schema form; the client moved to llama.cpp's.
    assert_eq!(b.format(), Format::JsonObject);
    match b.summarize(&["toaster".into(), "sink".into()]) {
        Ok(s) => assert!(!s.is_empty() && s.len() <= 32, "{s:?}"),
        Err(planner::llm::LlmError::Invalid { field, .. }) => assert_eq!(field, "summary"),
        Err(e) => panic!("unexpected {e}"),
    }
}
