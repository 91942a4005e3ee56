//! The SQLite store: a run interrupted after some episodes resumes without re-running
//! or duplicating them, episodes come back whole, filters and paging work, and a
//! database from a newer build is refused by name.

use domain::{Benchmark, Split};
use orchestrator::store::{Filter, Status};
use orchestrator::{evaluate, evaluate_stored, load_episodes, stratified_subset, RandomAgent, Store, DEFAULT_SEED};
use sim::SimulatorService;

use crate::eval::options;

fn db(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("sagenav-store-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir.join("runs.sqlite")
}

#[tokio::test]
async fn an_interrupted_run_resumes_without_losing_or_duplicating_episodes() {
    let sim = SimulatorService::default();
    let eps = stratified_subset(&load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), 6);
    let path = db("resume");
    let first_setups;
    let straight = evaluate(&sim, &mut RandomAgent::new(5), &eps, options(Benchmark::Ithor), |_, _| {}).await.unwrap();
    {
        // The "interrupted" run: it got through the first half before stopping.
        let store = Store::open(&path).unwrap();
        let first = evaluate_stored(&sim, &mut RandomAgent::new(5), &eps[..3], options(Benchmark::Ithor), Some(&store), |_, _| {}).await.unwrap();
        assert_eq!(first.resumed, 0);
        first_setups = first.setup_ms;
    }
    let store = Store::open(&path).unwrap(); // reopened, as after a restart
    let full = evaluate_stored(&sim, &mut RandomAgent::new(5), &eps, options(Benchmark::Ithor), Some(&store), |_, _| {}).await.unwrap();
    assert_eq!(full.resumed, 3, "the first three came from the database");
    assert_eq!(full.metrics, straight.metrics, "resumed results equal a straight run's");
    assert_eq!(full.setup_ms.len(), 6, "a setup time per episode, resumed or run");
    assert_eq!(full.setup_ms[..3], first_setups[..], "the resumed ones as stored when they ran");
    let (total, rows) = store.list(&Filter { run: full.run.clone(), ..Default::default() }, 0, 100).unwrap();
    assert_eq!((total, rows.len()), (6, 6), "each episode stored exactly once");
    // Running it all again writes nothing new.
    let again = evaluate_stored(&sim, &mut RandomAgent::new(5), &eps, options(Benchmark::Ithor), Some(&store), |_, _| {}).await.unwrap();
    assert_eq!(again.resumed, 6);
    assert_eq!(store.list(&Filter::default(), 0, 100).unwrap().0, 6);
    // Another configuration is another run.
    let other = evaluate_stored(&sim, &mut RandomAgent::new(5), &eps[..2], options(Benchmark::Robothor), Some(&store), |_, _| {}).await.unwrap();
    assert_ne!(other.run, full.run);
    assert_eq!(other.resumed, 0);
}

#[test]
fn a_run_is_keyed_by_the_checkpoint_digest_not_by_where_it_lies() {
    use orchestrator::store::run_key;
    let with = |path: &str, sha: &str| {
        let mut o = options(Benchmark::Ithor);
        o.policy = Some(serde_json::json!({ "checkpoint": path, "sha256": sha, "variant": "full" }));
        run_key(&o.run_config("sage-nav"))
    };
    let here = with("/home/a/sagenav/models/policy/ithor-full", "1a4c");
    assert_eq!(here, with("/tmp/ci/fresh/models/policy/ithor-full", "1a4c"), "another clone resumes the run");
    assert_eq!(here, with("http://policy:50054", "1a4c"), "so does a policy server with the same weights");
    assert_ne!(here, with("/home/a/sagenav/models/policy/ithor-full", "77e0"), "other weights are another run");
    assert_ne!(here, run_key(&options(Benchmark::Ithor).run_config("sage-nav")), "no checkpoint is another run");
}

#[tokio::test]
async fn an_episode_comes_back_whole_and_filters_page_through_them() {
    let sim = SimulatorService::default();
    let eps = stratified_subset(&load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), 5);
    let path = db("whole");
    let store = Store::open(&path).unwrap();
    let r = evaluate_stored(&sim, &mut RandomAgent::new(9), &eps, options(Benchmark::Ithor), Some(&store), |_, _| {}).await.unwrap();
    let (total, page) = store.list(&Filter::default(), 0, 2).unwrap();
    assert_eq!((total, page.len()), (5, 2));
    let (_, rest) = store.list(&Filter::default(), 2, 10).unwrap();
    assert_eq!(rest.len(), 3, "paging covers the rest");
    let id = page[0]["id"].as_i64().unwrap();
    let rec = store.get(id).unwrap().expect("stored");
    assert_eq!(rec.status, Status::Done);
    let m = rec.metrics.clone().unwrap();
    assert!(r.metrics.contains(&m));
    assert_eq!(rec.actions.len() as u32, m.steps);
    assert_eq!(rec.poses.len(), rec.actions.len() + 1, "the start pose, then one per action");
    assert_eq!(rec.step_ms.len(), rec.actions.len());
    assert!(rec.setup_ms.is_some_and(|ms| ms > 0.0), "{:?}", rec.setup_ms);
    assert_eq!(rec.agent, "random");
    let successes = r.metrics.iter().filter(|m| m.success).count() as u64;
    assert_eq!(store.list(&Filter { success: Some(true), ..Default::default() }, 0, 100).unwrap().0, successes);
    assert_eq!(store.list(&Filter { agent: Some("oracle".into()), ..Default::default() }, 0, 100).unwrap().0, 0);
    assert!(store.get(id + 1000).unwrap().is_none());
    // The listing carries each failure's mode (from the stored metrics), successes none.
    let (_, all) = store.list(&Filter::default(), 0, 10).unwrap();
    for row in &all {
        assert_eq!(row["failure"].is_string(), row["success"] == false, "{row}");
    }
}

/// A database written before setup times were stored (schema version 1) is brought up
/// to date on opening: its episodes read back whole, without a setup time, and a run
/// resumed over it reports the setups it has.
#[tokio::test]
async fn a_database_from_before_setup_times_is_migrated_and_keeps_its_episodes() {
    let sim = SimulatorService::default();
    let eps = stratified_subset(&load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), 3);
    let path = db("v1");
    {
        let store = Store::open(&path).unwrap();
        evaluate_stored(&sim, &mut RandomAgent::new(2), &eps[..2], options(Benchmark::Ithor), Some(&store), |_, _| {}).await.unwrap();
    }
    // Back to version 1's table, as a build before the column left it.
    let conn = rusqlite::Connection::open(&path).unwrap();
    conn.execute_batch("ALTER TABLE episodes DROP COLUMN setup_ms; PRAGMA user_version = 1;").unwrap();
    drop(conn);
    let store = Store::open(&path).unwrap();
    let (total, rows) = store.list(&Filter::default(), 0, 10).unwrap();
    assert_eq!(total, 2);
    for row in &rows {
        let rec = store.get(row["id"].as_i64().unwrap()).unwrap().expect("still there");
        assert_eq!((rec.status, rec.setup_ms), (Status::Done, None));
        assert_eq!(rec.step_ms.len(), rec.actions.len());
    }
    let r = evaluate_stored(&sim, &mut RandomAgent::new(2), &eps, options(Benchmark::Ithor), Some(&store), |_, _| {}).await.unwrap();
    assert_eq!((r.resumed, r.setup_ms.len()), (2, 1), "the new episode's setup, none for the two from version 1");
    let v: i64 = rusqlite::Connection::open(&path).unwrap().pragma_query_value(None, "user_version", |r| r.get(0)).unwrap();
    assert_eq!(v, 2);
}

#[test]
fn a_database_from_a_newer_build_is_refused() {
    let path = db("newer");
    drop(Store::open(&path).unwrap());
    let conn = rusqlite::Connection::open(&path).unwrap();
    conn.pragma_update(None, "user_version", 99).unwrap();
    drop(conn);
    let e = Store::open(&path).err().expect("refused").to_string();
    assert!(e.contains("99") && e.contains(&path.display().to_string()), "{e}");
}

#[test]
fn two_evaluations_sharing_a_new_database_both_finish_and_store_every_episode() {
    // Session 14 started `eval --split val` and `eval --split test` together on a new
    // file: one failed with "database is locked" at once, and, once that was fixed, the
    // other failed minutes in, writing an episode.
    let path = db("together");
    let sim = SimulatorService::default();
    let eps = stratified_subset(&load_episodes(sim.scenes_store(), Benchmark::Ithor, Split::Val, DEFAULT_SEED).unwrap(), 24);
    let start = std::sync::Barrier::new(4);
    let runs: Vec<String> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..4u64)
            .map(|i| {
                let (path, start, sim, eps) = (&path, &start, &sim, &eps);
                s.spawn(move || {
                    start.wait();
                    let store = Store::open(path).map_err(|e| e.to_string())?;
                    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
                    let out = rt.block_on(evaluate_stored(sim, &mut RandomAgent::new(i), eps, options(Benchmark::Ithor), Some(&store), |_, _| {}));
                    out.map(|o| o.run.expect("a stored run has a key")).map_err(|e| e.to_string())
                })
            })
            .collect();
        workers.into_iter().map(|h| h.join().unwrap().expect("every evaluation finishes")).collect()
    });
    // The four share one configuration, so one run: whoever finished an episode first
    // stored it, and nobody stored it twice.
    let distinct: std::collections::BTreeSet<_> = runs.iter().collect();
    assert_eq!(distinct.len(), 1, "{runs:?}");
    let store = Store::open(&path).unwrap();
    let (total, _) = store.list(&Filter { run: Some(runs[0].clone()), ..Default::default() }, 0, 1).unwrap();
    assert_eq!(total, 24, "each episode stored once");
    assert_eq!(store.list(&Filter::default(), 0, 1).unwrap().0, 24);
}
