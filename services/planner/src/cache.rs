//! The LLM result cache, keyed by the content a backend is given (DESIGN.md §5): the
//! model, the task, the target and the sanitized labels — never the graph revision,
//! which changes almost every step. It can persist as JSON lines so a long evaluation
//! resumes warm; a damaged line is skipped with a warning, never trusted.

use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// A cached answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Cached {
    Summary(String),
    Scores(Vec<f32>),
}

#[derive(Serialize, Deserialize)]
struct Line {
    key: String,
    value: Cached,
}

/// Content-keyed cache, optionally backed by a file.
#[derive(Default)]
pub struct LlmCache {
    map: Mutex<HashMap<String, Cached>>,
    file: Option<Mutex<File>>,
    path: Option<PathBuf>,
    /// Remembers nothing: every request goes to the model (for measuring what caching saves).
    off: bool,
}

/// The cache key of a piece of content: SHA-256 of its parts, NUL-separated.
pub fn key(parts: &[&str]) -> String {
    let mut h = Sha256::new();
    for p in parts {
        h.update(p.as_bytes());
        h.update([0u8]);
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

impl LlmCache {
    /// An in-memory cache.
    pub fn memory() -> Self {
        Self::default()
    }

    /// A cache that never hits: every question is asked again.
    pub fn disabled() -> Self {
        LlmCache { off: true, ..Self::default() }
    }

    /// A cache persisted at `path` (created if missing; existing entries loaded).
    pub fn open(path: &Path) -> std::io::Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        let mut map = HashMap::new();
        if path.exists() {
            for (i, line) in BufReader::new(File::open(path)?).lines().enumerate() {
                match serde_json::from_str::<Line>(&line?) {
                    Ok(l) => {
                        map.insert(l.key, l.value);
                    }
                    Err(e) => tracing::warn!(target: "sagenav::planner", path = %path.display(), line = i + 1, "skipping damaged cache line: {e}"),
                }
            }
        }
        let mut file = OpenOptions::new().create(true).append(true).open(path)?;
        // A line cut short by a crash must not swallow the next entry.
        let bytes = std::fs::read(path)?;
        if bytes.last().is_some_and(|&b| b != b'\n') {
            file.write_all(b"\n")?;
        }
        Ok(LlmCache { map: Mutex::new(map), file: Some(Mutex::new(file)), path: Some(path.to_path_buf()), off: false })
    }

    pub fn path(&self) -> Option<&Path> {
        self.path.as_deref()
    }

    pub fn len(&self) -> usize {
        self.map.lock().expect("cache lock").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn get(&self, key: &str) -> Option<Cached> {
        if self.off {
            return None;
        }
        self.map.lock().expect("cache lock").get(key).cloned()
    }

    /// Stores a value; persisted caches append one line (written whole, then flushed).
    pub fn put(&self, key: String, value: Cached) {
        if self.off {
            return;
        }
        if let Some(f) = &self.file {
            let line = serde_json::to_string(&Line { key: key.clone(), value: value.clone() }).expect("cache line serializes");
            let mut f = f.lock().expect("cache file lock");
            if let Err(e) = f.write_all(format!("{line}\n").as_bytes()).and_then(|_| f.flush()) {
                tracing::warn!(target: "sagenav::planner", "could not persist a cache entry: {e}");
            }
        }
        self.map.lock().expect("cache lock").insert(key, value);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_persisted_cache_reopens_warm_and_skips_damage() {
        let dir = std::env::temp_dir().join(format!("sagenav-cache-{}", std::process::id()));
        let path = dir.join("llm.jsonl");
        let _ = std::fs::remove_file(&path);
        {
            let c = LlmCache::open(&path).unwrap();
            c.put(key(&["a"]), Cached::Summary("kitchen counter".into()));
            c.put(key(&["b"]), Cached::Scores(vec![0.5, -1.0]));
        }
        std::fs::OpenOptions::new().append(true).open(&path).unwrap().write_all(b"{\"key\": \"trunc").unwrap();
        let c = LlmCache::open(&path).unwrap();
        assert_eq!(c.len(), 2);
        assert_eq!(c.get(&key(&["a"])), Some(Cached::Summary("kitchen counter".into())));
        c.put(key(&["c"]), Cached::Summary("bedside".into()));
        drop(c);
        let c = LlmCache::open(&path).unwrap();
        assert_eq!(c.len(), 3, "an entry after a damaged line survives");
        assert_ne!(key(&["ab", "c"]), key(&["a", "bc"]));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
