//! Planner integration tests, one binary.

mod embedded;
mod gguf;
mod llama_server;
mod openai;
mod service;
mod plan;
mod tspp;
