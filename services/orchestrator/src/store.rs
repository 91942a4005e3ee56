//! Episode storage: an embedded SQLite database (DESIGN §8).
//!
//! An evaluation is a *run*, keyed by the SHA-256 of its configuration; each of its
//! episodes is written once, in its own transaction, when it finishes. A run that is
//! interrupted keeps every finished episode, and running the same configuration again
//! skips them: nothing is lost or written twice (`UNIQUE(run_key, episode_id)`).
//! Episodes started from the REST API belong to no run.
//!
//! The schema is migration-managed: `PRAGMA user_version` counts the migrations
//! applied, and opening a database applies the rest in order.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use domain::{Action, Episode, Pose};
use rusqlite::{params, Connection, OptionalExtension, TransactionBehavior};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::agents::Trace;
use crate::metrics::EpisodeMetrics;

/// How long a statement waits for another connection's write lock (another `eval` on
/// the same file, the dashboard reading) before it fails as locked.
const BUSY_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(30);

/// Each entry is one migration; never edit one that has shipped, append another.
const MIGRATIONS: &[&str] = &[r#"
CREATE TABLE runs (
    key         TEXT PRIMARY KEY,
    config      TEXT NOT NULL,
    created_at  INTEGER NOT NULL
);
CREATE TABLE episodes (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    run_key     TEXT REFERENCES runs(key),
    episode_id  TEXT NOT NULL,
    benchmark   TEXT NOT NULL,
    split       TEXT NOT NULL,
    scene       TEXT NOT NULL,
    target      TEXT NOT NULL,
    agent       TEXT NOT NULL,
    planner     TEXT NOT NULL,
    status      TEXT NOT NULL CHECK (status IN ('queued', 'running', 'done', 'failed', 'cancelled')),
    success     INTEGER,
    steps       INTEGER NOT NULL,
    spl         REAL,
    dts         REAL,
    episode     TEXT NOT NULL,
    metrics     TEXT,
    trajectory  TEXT NOT NULL,
    trace       TEXT,
    step_ms     TEXT NOT NULL,
    provenance  TEXT NOT NULL,
    error       TEXT,
    finished_at INTEGER NOT NULL,
    UNIQUE (run_key, episode_id)
);
CREATE INDEX episodes_by_filter ON episodes (benchmark, split, agent, success);
"#, r#"
-- Milliseconds from opening the simulator session to the first step (the agent's
-- begin: its graph, its policy session, the first observation); NULL in rows written
-- before it was kept.
ALTER TABLE episodes ADD COLUMN setup_ms REAL;
"#];

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("database {path}: {source}")]
    Sql { path: PathBuf, source: rusqlite::Error },
    #[error("database {path}: schema version {found} is newer than this build's {known}")]
    TooNew { path: PathBuf, found: i64, known: usize },
    #[error("database {path}: stored {what} does not parse: {message}")]
    Corrupt { path: PathBuf, what: &'static str, message: String },
}

type Result<T> = std::result::Result<T, StoreError>;

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Queued,
    Running,
    Done,
    Failed,
    Cancelled,
}

impl Status {
    fn as_str(self) -> &'static str {
        match self {
            Status::Queued => "queued",
            Status::Running => "running",
            Status::Done => "done",
            Status::Failed => "failed",
            Status::Cancelled => "cancelled",
        }
    }
}

/// One episode as stored.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// The row id (`None` before it is written).
    pub id: Option<i64>,
    pub run: Option<String>,
    pub benchmark: String,
    pub split: String,
    pub agent: String,
    pub planner: String,
    pub status: Status,
    pub episode: Episode,
    pub metrics: Option<EpisodeMetrics>,
    pub actions: Vec<Action>,
    /// The pose before each action, then the final one.
    pub poses: Vec<Pose>,
    pub trace: Option<Trace>,
    /// Wall-clock milliseconds of each control step.
    pub step_ms: Vec<f64>,
    /// Wall-clock milliseconds of the episode's setup, before its first step (`None`
    /// until it has run, and in rows written before it was kept).
    #[serde(default)]
    pub setup_ms: Option<f64>,
    pub provenance: Value,
    pub error: Option<String>,
}

/// A finished episode as a resumed run reads it back.
pub struct Finished {
    pub metrics: EpisodeMetrics,
    pub trace: Option<Trace>,
    /// Its steps' latencies as they were measured when it ran.
    pub step_ms: Vec<f64>,
    /// Its setup's, if it was kept ([`EpisodeRecord::setup_ms`]).
    pub setup_ms: Option<f64>,
}

/// `GET /api/episodes` filters; `None` matches everything.
#[derive(Debug, Clone, Default, Deserialize)]
pub struct Filter {
    pub benchmark: Option<String>,
    pub split: Option<String>,
    pub agent: Option<String>,
    pub success: Option<bool>,
    pub status: Option<String>,
    pub run: Option<String>,
}

/// A run's key: SHA-256 (hex) of its configuration's canonical JSON.
pub fn run_key(config: &Value) -> String {
    // serde_json's maps are ordered by key, so equal configurations print equally.
    Sha256::digest(config.to_string().as_bytes()).iter().map(|b| format!("{b:02x}")).collect()
}

fn now() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs() as i64).unwrap_or(0)
}

/// The database. One connection behind a mutex: writes are a few per second at most.
pub struct Store {
    conn: Mutex<Connection>,
    path: PathBuf,
}

impl Store {
    /// Opens (creating if needed) the database at `path` and brings its schema up to date.
    pub fn open(path: &Path) -> Result<Store> {
        let sql = |source| StoreError::Sql { path: path.to_path_buf(), source };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| sql(rusqlite::Error::ToSqlConversionFailure(Box::new(e))))?;
        }
        let mut conn = Connection::open(path).map_err(sql)?;
        // First, so that every statement below waits for another process (a second
        // `eval` started at the same moment) rather than failing at once as locked.
        conn.busy_timeout(BUSY_TIMEOUT).map_err(sql)?;
        // Switching a new file to WAL takes a shared lock, then an exclusive one; two
        // connections doing it at once deadlock, and SQLite fails one at once, without
        // waiting. The other finishes the switch, so trying again succeeds.
        let deadline = std::time::Instant::now() + BUSY_TIMEOUT;
        loop {
            match conn.pragma_update(None, "journal_mode", "WAL") {
                Err(e) if e.sqlite_error_code() == Some(rusqlite::ErrorCode::DatabaseBusy) && std::time::Instant::now() < deadline => {
                    std::thread::sleep(std::time::Duration::from_millis(10));
                }
                other => break other.map_err(sql)?,
            }
        }
        conn.pragma_update(None, "foreign_keys", true).map_err(sql)?;
        let version = |c: &Connection| -> Result<usize> {
            let v: i64 = c.pragma_query_value(None, "user_version", |r| r.get(0)).map_err(sql)?;
            match usize::try_from(v) {
                Ok(v) if v <= MIGRATIONS.len() => Ok(v),
                _ => Err(StoreError::TooNew { path: path.to_path_buf(), found: v, known: MIGRATIONS.len() }),
            }
        };
        if version(&conn)? < MIGRATIONS.len() {
            // Read again and migrate under one write lock, so that two processes opening
            // a new file together migrate it once.
            let tx = conn.transaction_with_behavior(TransactionBehavior::Immediate).map_err(sql)?;
            for (i, m) in MIGRATIONS.iter().enumerate().skip(version(&tx)?) {
                tx.execute_batch(m).map_err(sql)?;
                tx.pragma_update(None, "user_version", (i + 1) as i64).map_err(sql)?;
            }
            tx.commit().map_err(sql)?;
        }
        Ok(Store { conn: Mutex::new(conn), path: path.to_path_buf() })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn sql(&self, source: rusqlite::Error) -> StoreError {
        StoreError::Sql { path: self.path.clone(), source }
    }

    fn corrupt(&self, what: &'static str, e: impl std::fmt::Display) -> StoreError {
        StoreError::Corrupt { path: self.path.clone(), what, message: e.to_string() }
    }

    /// A transaction that takes the write lock when it begins. A deferred one that reads
    /// first and then writes cannot wait for the lock: under WAL, if another process
    /// wrote in between, its upgrade fails at once as "database is locked" (two `eval`s
    /// sharing `results/sagenav.sqlite` did, minutes in).
    fn write_tx<'c>(&self, conn: &'c mut Connection) -> Result<rusqlite::Transaction<'c>> {
        conn.transaction_with_behavior(TransactionBehavior::Immediate).map_err(|e| self.sql(e))
    }

    fn conn(&self) -> std::sync::MutexGuard<'_, Connection> {
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Records a run's configuration (once) and returns its key.
    pub fn ensure_run(&self, config: &Value) -> Result<String> {
        let key = run_key(config);
        self.conn()
            .execute("INSERT OR IGNORE INTO runs (key, config, created_at) VALUES (?1, ?2, ?3)", params![key, config.to_string(), now()])
            .map_err(|e| self.sql(e))?;
        Ok(key)
    }

    /// The finished (status `done`) episodes of a run, by benchmark episode id.
    pub fn finished(&self, run: &str) -> Result<BTreeMap<String, Finished>> {
        let conn = self.conn();
        let mut st = conn.prepare("SELECT episode_id, metrics, trace, step_ms, setup_ms FROM episodes WHERE run_key = ?1 AND status = 'done'").map_err(|e| self.sql(e))?;
        let rows = st.query_map([run], |r| Ok((r.get::<_, String>(0)?, r.get::<_, String>(1)?, r.get::<_, Option<String>>(2)?, r.get::<_, String>(3)?, r.get::<_, Option<f64>>(4)?))).map_err(|e| self.sql(e))?;
        let mut out = BTreeMap::new();
        for row in rows {
            let (id, m, t, ms, setup_ms) = row.map_err(|e| self.sql(e))?;
            let metrics = serde_json::from_str(&m).map_err(|e| self.corrupt("metrics", e))?;
            let trace = t.map(|t| serde_json::from_str(&t)).transpose().map_err(|e| self.corrupt("trace", e))?;
            let step_ms = serde_json::from_str(&ms).map_err(|e| self.corrupt("step_ms", e))?;
            out.insert(id, Finished { metrics, trace, step_ms, setup_ms });
        }
        Ok(out)
    }

    /// Writes one episode in its own transaction and returns its row id. In a run, an
    /// episode already stored as finished is kept and its id returned: a resumed run
    /// never writes one twice. A failed attempt is replaced by a later one.
    pub fn insert(&self, rec: &EpisodeRecord) -> Result<i64> {
        let mut conn = self.conn();
        let tx = self.write_tx(&mut conn)?;
        if let Some(run) = &rec.run {
            let existing: Option<(i64, String)> = tx
                .query_row("SELECT id, status FROM episodes WHERE run_key = ?1 AND episode_id = ?2", params![run, rec.episode.id], |r| Ok((r.get(0)?, r.get(1)?)))
                .optional()
                .map_err(|e| self.sql(e))?;
            match existing {
                Some((id, status)) if status == "done" => return Ok(id),
                Some((id, _)) => {
                    tx.execute("DELETE FROM episodes WHERE id = ?1", [id]).map_err(|e| self.sql(e))?;
                }
                None => {}
            }
        }
        let id = write(&tx, None, rec).map_err(|e| self.sql(e))?;
        tx.commit().map_err(|e| self.sql(e))?;
        Ok(id)
    }

    /// Writes a queued episode (from the API) and returns its id; [`Store::complete`]
    /// later replaces the row's contents with the finished episode.
    pub fn create(&self, rec: &EpisodeRecord) -> Result<i64> {
        self.insert(&EpisodeRecord { status: Status::Queued, ..rec.clone() })
    }

    /// Moves an episode between states (`queued` → `running`).
    pub fn set_status(&self, id: i64, status: Status) -> Result<()> {
        self.conn().execute("UPDATE episodes SET status = ?2 WHERE id = ?1", params![id, status.as_str()]).map_err(|e| self.sql(e))?;
        Ok(())
    }

    /// Stores a finished (done, failed or cancelled) episode over its queued row, in one transaction.
    pub fn complete(&self, id: i64, rec: &EpisodeRecord) -> Result<()> {
        let mut conn = self.conn();
        let tx = self.write_tx(&mut conn)?;
        tx.execute("DELETE FROM episodes WHERE id = ?1", [id]).map_err(|e| self.sql(e))?;
        write(&tx, Some(id), rec).map_err(|e| self.sql(e))?;
        tx.commit().map_err(|e| self.sql(e))
    }

    /// Marks episodes a stopped process left queued or running as failed, saying why;
    /// returns how many. Call once at start-up, before any runner starts.
    pub fn recover_interrupted(&self) -> Result<usize> {
        let n = self
            .conn()
            .execute("UPDATE episodes SET status = 'failed', error = 'interrupted: the orchestrator stopped before it finished' WHERE status IN ('queued', 'running')", [])
            .map_err(|e| self.sql(e))?;
        Ok(n)
    }

    /// Per (benchmark, split, agent, planner): finished episodes, SR, SPL and DTS.
    pub fn summaries(&self) -> Result<Vec<Value>> {
        let conn = self.conn();
        let mut st = conn
            .prepare(
                "SELECT benchmark, split, agent, planner, COUNT(*), AVG(success) * 100, AVG(spl) * 100, AVG(dts)
                 FROM episodes WHERE status = 'done' GROUP BY benchmark, split, agent, planner ORDER BY benchmark, split, agent, planner",
            )
            .map_err(|e| self.sql(e))?;
        let rows = st
            .query_map([], |r| {
                Ok(serde_json::json!({
                    "benchmark": r.get::<_, String>(0)?, "split": r.get::<_, String>(1)?, "agent": r.get::<_, String>(2)?,
                    "planner": r.get::<_, String>(3)?, "episodes": r.get::<_, i64>(4)?, "sr": r.get::<_, Option<f64>>(5)?,
                    "spl": r.get::<_, Option<f64>>(6)?, "dts": r.get::<_, Option<f64>>(7)?,
                }))
            })
            .map_err(|e| self.sql(e))?;
        rows.collect::<std::result::Result<Vec<_>, _>>().map_err(|e| self.sql(e))
    }

    /// Episodes matching `filter`, newest first, as summaries (no trajectory or trace).
    pub fn list(&self, filter: &Filter, offset: u64, limit: u64) -> Result<(u64, Vec<Value>)> {
        let mut clauses = Vec::new();
        let mut args: Vec<rusqlite::types::Value> = Vec::new();
        for (col, v) in [("benchmark", &filter.benchmark), ("split", &filter.split), ("agent", &filter.agent), ("status", &filter.status), ("run_key", &filter.run)] {
            if let Some(v) = v {
                clauses.push(format!("{col} = ?"));
                args.push(v.clone().into());
            }
        }
        if let Some(s) = filter.success {
            clauses.push("success = ?".into());
            args.push((s as i64).into());
        }
        let wher = if clauses.is_empty() { String::new() } else { format!("WHERE {}", clauses.join(" AND ")) };
        let conn = self.conn();
        let total: u64 = conn.query_row(&format!("SELECT COUNT(*) FROM episodes {wher}"), rusqlite::params_from_iter(args.iter()), |r| r.get(0)).map_err(|e| self.sql(e))?;
        args.push((limit as i64).into());
        args.push((offset as i64).into());
        let mut st = conn
            .prepare(&format!(
                "SELECT id, run_key, episode_id, benchmark, split, scene, target, agent, planner, status, success, steps, spl, dts, error, finished_at,
                        json_extract(metrics, '$.failure')
                 FROM episodes {wher} ORDER BY id DESC LIMIT ? OFFSET ?"
            ))
            .map_err(|e| self.sql(e))?;
        let rows = st
            .query_map(rusqlite::params_from_iter(args.iter()), |r| {
                Ok(serde_json::json!({
                    "id": r.get::<_, i64>(0)?, "run": r.get::<_, Option<String>>(1)?, "episode_id": r.get::<_, String>(2)?,
                    "benchmark": r.get::<_, String>(3)?, "split": r.get::<_, String>(4)?, "scene": r.get::<_, String>(5)?,
                    "target": r.get::<_, String>(6)?, "agent": r.get::<_, String>(7)?, "planner": r.get::<_, String>(8)?,
                    "status": r.get::<_, String>(9)?, "success": r.get::<_, Option<bool>>(10)?, "steps": r.get::<_, i64>(11)?,
                    "spl": r.get::<_, Option<f64>>(12)?, "dts": r.get::<_, Option<f64>>(13)?, "error": r.get::<_, Option<String>>(14)?,
                    "finished_at": r.get::<_, i64>(15)?, "failure": r.get::<_, Option<String>>(16)?,
                }))
            })
            .map_err(|e| self.sql(e))?;
        let list = rows.collect::<std::result::Result<Vec<_>, _>>().map_err(|e| self.sql(e))?;
        Ok((total, list))
    }

    /// One episode, whole.
    pub fn get(&self, id: i64) -> Result<Option<EpisodeRecord>> {
        let conn = self.conn();
        let row = conn
            .query_row(
                "SELECT run_key, benchmark, split, agent, planner, status, episode, metrics, trajectory, trace, step_ms, provenance, error, setup_ms FROM episodes WHERE id = ?1",
                [id],
                |r| {
                    Ok((
                        r.get::<_, Option<String>>(0)?,
                        [r.get::<_, String>(1)?, r.get::<_, String>(2)?, r.get::<_, String>(3)?, r.get::<_, String>(4)?, r.get::<_, String>(5)?],
                        [r.get::<_, String>(6)?, r.get::<_, String>(8)?, r.get::<_, String>(10)?, r.get::<_, String>(11)?],
                        [r.get::<_, Option<String>>(7)?, r.get::<_, Option<String>>(9)?, r.get::<_, Option<String>>(12)?],
                        r.get::<_, Option<f64>>(13)?,
                    ))
                },
            )
            .optional()
            .map_err(|e| self.sql(e))?;
        let Some((run, [benchmark, split, agent, planner, status], [episode, trajectory, step_ms, provenance], [metrics, trace, error], setup_ms)) = row else {
            return Ok(None);
        };
        #[derive(Deserialize)]
        struct Trajectory {
            actions: Vec<Action>,
            poses: Vec<Pose>,
        }
        let t: Trajectory = serde_json::from_str(&trajectory).map_err(|e| self.corrupt("trajectory", e))?;
        Ok(Some(EpisodeRecord {
            id: Some(id),
            run,
            benchmark,
            split,
            agent,
            planner,
            status: serde_json::from_value(Value::String(status)).map_err(|e| self.corrupt("status", e))?,
            episode: serde_json::from_str(&episode).map_err(|e| self.corrupt("episode", e))?,
            metrics: metrics.map(|m| serde_json::from_str(&m)).transpose().map_err(|e| self.corrupt("metrics", e))?,
            actions: t.actions,
            poses: t.poses,
            trace: trace.map(|t| serde_json::from_str(&t)).transpose().map_err(|e| self.corrupt("trace", e))?,
            step_ms: serde_json::from_str(&step_ms).map_err(|e| self.corrupt("step_ms", e))?,
            setup_ms,
            provenance: serde_json::from_str(&provenance).map_err(|e| self.corrupt("provenance", e))?,
            error,
        }))
    }
}

/// Inserts one row (with the given id, or a new one) and returns its id.
fn write(tx: &rusqlite::Transaction<'_>, id: Option<i64>, rec: &EpisodeRecord) -> rusqlite::Result<i64> {
    let m = rec.metrics.as_ref();
    tx.execute(
        "INSERT INTO episodes (id, run_key, episode_id, benchmark, split, scene, target, agent, planner, status, success, steps, spl, dts,
                               episode, metrics, trajectory, trace, step_ms, provenance, error, finished_at, setup_ms)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16, ?17, ?18, ?19, ?20, ?21, ?22, ?23)",
        params![
            id,
            rec.run,
            rec.episode.id,
            rec.benchmark,
            rec.split,
            rec.episode.scene,
            rec.episode.target.name(),
            rec.agent,
            rec.planner,
            rec.status.as_str(),
            m.map(|m| m.success),
            rec.actions.len() as i64,
            m.map(|m| m.spl as f64),
            m.map(|m| m.dts as f64),
            to_json(&rec.episode),
            m.map(to_json),
            serde_json::json!({ "actions": rec.actions, "poses": rec.poses }).to_string(),
            rec.trace.as_ref().map(to_json),
            to_json(&rec.step_ms),
            rec.provenance.to_string(),
            rec.error,
            now(),
            rec.setup_ms,
        ],
    )?;
    Ok(tx.last_insert_rowid())
}

/// Serializes to a JSON string; a type that cannot is a bug.
fn to_json<T: Serialize + ?Sized>(v: &T) -> String {
    serde_json::to_string(v).expect("serializable")
}
