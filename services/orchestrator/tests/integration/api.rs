//! The REST API over real HTTP on loopback, a real SQLite file and real episodes (the
//! oracle and random agents, which need no checkpoint): queue, run, read back, cancel,
//! stream, draw, count; every bad request answered 4xx naming its field; and a restart
//! that keeps what was stored.

use std::sync::Arc;
use std::time::Duration;

use domain::ServiceError;
use orchestrator::runner::{AgentFactory, Runner};
use orchestrator::{Agent, OracleAgent, RandomAgent, Store};
use serde_json::{json, Value};

fn factory() -> AgentFactory {
    Arc::new(|agent: &str, _planner: &str| -> Result<Box<dyn Agent>, ServiceError> {
        match agent {
            "oracle" => Ok(Box::new(OracleAgent)),
            "random" => Ok(Box::new(RandomAgent::new(1))),
            other => Err(ServiceError::invalid("agent", format!("{other:?} is not served by this test"))),
        }
    })
}

struct Server {
    base: String,
    runner: Arc<Runner>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<()>,
}

async fn start(db: &std::path::Path, workers: usize) -> Server {
    let store = Arc::new(Store::open(db).unwrap());
    store.recover_interrupted().unwrap();
    let runner = Runner::new(store, Arc::new(sim::SimulatorService::default()), factory(), json!({ "commit": "test" }));
    if workers > 0 {
        runner.spawn_workers(workers);
    }
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let app = orchestrator::api::router(runner.clone());
    let task = tokio::spawn(async move {
        axum::serve(listener, app).with_graceful_shutdown(async { let _ = rx.await; }).await.unwrap();
    });
    Server { base, runner, stop: Some(tx), task }
}

impl Server {
    async fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        self.task.await.unwrap();
    }
}

async fn get(c: &reqwest::Client, url: &str) -> (u16, Value) {
    let r = c.get(url).send().await.unwrap();
    let s = r.status().as_u16();
    (s, r.json().await.unwrap_or(Value::Null))
}

async fn post(c: &reqwest::Client, url: &str, body: &Value) -> (u16, Value) {
    let r = c.post(url).json(body).send().await.unwrap();
    let s = r.status().as_u16();
    (s, r.json().await.unwrap_or(Value::Null))
}

async fn wait_until_over(c: &reqwest::Client, base: &str, id: i64) -> Value {
    for _ in 0..600 {
        let (s, ep) = get(c, &format!("{base}/api/episodes/{id}")).await;
        assert_eq!(s, 200);
        if !["queued", "running"].contains(&ep["status"].as_str().unwrap()) {
            return ep;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("episode {id} did not finish in 60 s");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn episodes_are_queued_run_stored_drawn_and_survive_a_restart() {
    let dir = std::env::temp_dir().join(format!("sagenav-api-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let db = dir.join("api.sqlite");
    let c = reqwest::Client::new();
    let srv = start(&db, 1).await;
    let base = srv.base.clone();

    let (s, h) = get(&c, &format!("{base}/api/health")).await;
    assert_eq!((s, h["status"].as_str()), (200, Some("ok")));

    let (s, created) = post(&c, &format!("{base}/api/episodes"), &json!({ "scene": "FloorPlan21", "target": "Toaster", "agent": "oracle", "seed": 3 })).await;
    assert_eq!(s, 201, "{created}");
    let id = created["id"].as_i64().unwrap();
    let ep = wait_until_over(&c, &base, id).await;
    assert_eq!(ep["status"], "done");
    assert_eq!(ep["metrics"]["success"], true, "the oracle succeeds");
    let actions = ep["actions"].as_array().unwrap().len();
    assert_eq!(ep["poses"].as_array().unwrap().len(), actions + 1);
    assert_eq!(ep["step_ms"].as_array().unwrap().len(), actions);
    assert!(ep["setup_ms"].as_f64().is_some_and(|ms| ms > 0.0), "the setup before the first step is stored: {}", ep["setup_ms"]);

    // Listing, filters and paging.
    let (s, page) = get(&c, &format!("{base}/api/episodes?agent=oracle&success=true")).await;
    assert_eq!((s, page["total"].as_u64()), (200, Some(1)));
    assert_eq!(page["episodes"][0]["id"], id);
    assert_eq!(get(&c, &format!("{base}/api/episodes?agent=random")).await.1["total"], 0);
    for (query, field) in [("success=maybe", "success"), ("limit=0", "limit"), ("benchmark=habitat", "benchmark"), ("colour=red", "colour"), ("offset=-1", "offset")] {
        let (s, e) = get(&c, &format!("{base}/api/episodes?{query}")).await;
        assert_eq!((s, e["field"].as_str()), (400, Some(field)), "{query}: {e}");
    }
    let (s, e) = get(&c, &format!("{base}/api/episodes/abc")).await;
    assert_eq!((s, e["field"].as_str()), (400, Some("id")));
    assert_eq!(get(&c, &format!("{base}/api/episodes/99999")).await.0, 404);

    // Bad episode requests name their field and store nothing.
    let before = get(&c, &format!("{base}/api/episodes")).await.1["total"].clone();
    for (body, field) in [
        (json!({ "target": "Toaster" }), "scene"),
        (json!({ "scene": "FloorPlan9999", "target": "Toaster" }), "scene"),
        (json!({ "scene": "FloorPlan21", "target": "Unicorn" }), "target"),
        (json!({ "scene": "FloorPlan21", "target": "Bed" }), "target"),
        (json!({ "scene": "FloorPlan21", "target": "Toaster", "agent": "teleporter" }), "agent"),
        (json!({ "scene": "FloorPlan21", "target": "Toaster", "seed": -4 }), "seed"),
        (json!({ "scene": "FloorPlan21", "target": "Toaster", "start": { "x": 0.1, "z": 1.0, "yaw": 0, "pitch": 0 } }), "start"),
        (json!({ "scene": "FloorPlan21", "target": "Toaster", "speed": 9 }), "speed"),
        (json!(["FloorPlan21"]), "body"),
    ] {
        let (s, e) = post(&c, &format!("{base}/api/episodes"), &body).await;
        assert_eq!((s, e["field"].as_str()), (400, Some(field)), "{body}: {e}");
    }
    let r = c.post(format!("{base}/api/episodes")).header("content-type", "application/json").body("{not json").send().await.unwrap();
    assert_eq!(r.status().as_u16(), 400);
    assert_eq!(r.json::<Value>().await.unwrap()["field"], "body");
    let big = format!("{{\"scene\": \"{}\"}}", "x".repeat(100_000));
    let r = c.post(format!("{base}/api/episodes")).header("content-type", "application/json").body(big).send().await.unwrap();
    assert_eq!(r.status().as_u16(), 413, "an oversized body is refused");
    assert_eq!(get(&c, &format!("{base}/api/episodes")).await.1["total"], before, "nothing was stored by the bad requests");

    // Drawings: the map, the trajectory with its path, a frame.
    let svg = c.get(format!("{base}/api/episodes/{id}/trajectory.svg")).send().await.unwrap().text().await.unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("<polyline"), "trajectory drawn");
    assert_eq!(c.get(format!("{base}/api/scenes/FloorPlan9999/map.svg")).send().await.unwrap().status().as_u16(), 404);
    let png = c.get(format!("{base}/api/episodes/{id}/frames/0")).send().await.unwrap().bytes().await.unwrap();
    assert_eq!(&png[..4], b"\x89PNG");
    let (s, e) = get(&c, &format!("{base}/api/episodes/{id}/frames/{}", actions + 5)).await;
    assert_eq!((s, e["field"].as_str()), (400, Some("step")));

    // The live stream ends with an `end` event, whether it caught the episode running or not.
    let (_, created) = post(&c, &format!("{base}/api/episodes"), &json!({ "scene": "FloorPlan21", "target": "Pan", "agent": "oracle" })).await;
    let live_id = created["id"].as_i64().unwrap();
    let text = tokio::time::timeout(Duration::from_secs(60), c.get(format!("{base}/api/episodes/{live_id}/live")).send().await.unwrap().text()).await.expect("the stream ends").unwrap();
    assert!(text.contains("event: end"), "{text}");
    wait_until_over(&c, &base, live_id).await;

    // Metrics and the API description.
    let m = c.get(format!("{base}/metrics")).send().await.unwrap().text().await.unwrap();
    assert!(m.contains("sagenav_episodes_total{status=\"done\"} 2"), "{m}");
    let api = get(&c, &format!("{base}/api/openapi.json")).await.1;
    assert!(api["paths"]["/api/episodes"]["post"].is_object());
    let tables = get(&c, &format!("{base}/api/tables")).await.1;
    assert_eq!(tables["rows"][0]["agent"], "oracle");
    assert_eq!(tables["rows"][0]["sr"], 100.0);
    srv.stop().await;

    // A queued episode is cancelled before any worker takes it; a finished one cannot be.
    let srv = start(&db, 0).await;
    let base = srv.base.clone();
    let (_, created) = post(&c, &format!("{base}/api/episodes"), &json!({ "scene": "FloorPlan21", "target": "Pan", "agent": "random" })).await;
    let queued = created["id"].as_i64().unwrap();
    assert_eq!(post(&c, &format!("{base}/api/episodes/{queued}/cancel"), &json!({})).await.0, 202);
    let (s, e) = post(&c, &format!("{base}/api/episodes/{id}/cancel"), &json!({})).await;
    assert_eq!((s, e["field"].as_str()), (409, Some("id")));
    srv.runner.spawn_workers(1);
    assert_eq!(wait_until_over(&c, &base, queued).await["status"], "cancelled");
    // An episode queued when the process stops is not lost: after a restart it is there, marked failed.
    let runner_without_workers = start(&db, 0).await;
    let (_, created) = post(&c, &format!("{}/api/episodes", runner_without_workers.base), &json!({ "scene": "FloorPlan21", "target": "Pan", "agent": "random" })).await;
    let orphan = created["id"].as_i64().unwrap();
    runner_without_workers.stop().await;
    srv.stop().await;

    let srv = start(&db, 0).await;
    let ep = get(&c, &format!("{}/api/episodes/{id}", srv.base)).await.1;
    assert_eq!((ep["status"].as_str(), ep["metrics"]["success"].as_bool()), (Some("done"), Some(true)), "finished episodes survive a restart");
    let ep = get(&c, &format!("{}/api/episodes/{orphan}", srv.base)).await.1;
    assert_eq!(ep["status"], "failed");
    assert!(ep["error"].as_str().unwrap().contains("interrupted"));
    assert_eq!(get(&c, &format!("{}/api/episodes", srv.base)).await.1["total"], 4, "every episode once: two done, one cancelled, one interrupted");
    srv.stop().await;
}

/// The dashboard in a real headless Chromium (Debian's `chromium`, which `.ci/run`
/// installs): it loads, lists the stored episode, and opening the episode — by the link
/// a click on its row makes — draws its map, frame, step, latency bars and plans.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_draws_an_episode_in_a_real_browser() {
    let chromium = std::env::var("SAGENAV_CHROMIUM").unwrap_or_else(|_| "chromium".into());
    let dir = std::env::temp_dir().join(format!("sagenav-dash-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let srv = start(&dir.join("dash.sqlite"), 1).await;
    let c = reqwest::Client::new();
    let (_, created) = post(&c, &format!("{}/api/episodes", srv.base), &json!({ "scene": "FloorPlan21", "target": "Toaster", "agent": "oracle", "seed": 3 })).await;
    let id = created["id"].as_i64().unwrap();
    let ep = wait_until_over(&c, &srv.base, id).await;
    let steps = ep["actions"].as_array().unwrap().len();
    let step = steps / 2;
    let url = format!("{}/#episode={id}&step={step}", srv.base);
    let home = dir.clone();
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new(&chromium)
            .args(["--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--virtual-time-budget=10000", "--dump-dom", &url])
            .env("HOME", &home)
            .output()
            .unwrap_or_else(|e| panic!("running {chromium} (install Debian's chromium package, as .ci/run does, or set SAGENAV_CHROMIUM): {e}"))
    })
    .await
    .unwrap();
    let dom = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && dom.contains("<html"), "chromium failed: {}", String::from_utf8_lossy(&out.stderr));
    assert!(dom.contains(&format!("Episode {id}: FloorPlan21 → Toaster (oracle")), "the detail title");
    assert!(dom.contains(&format!("src=\"/api/episodes/{id}/trajectory.svg\"")), "the map with the trajectory");
    assert!(dom.contains(&format!("src=\"/api/episodes/{id}/frames/{step}\"")), "the frame at step {step}");
    assert!(dom.contains(&format!("step {step}: ")), "the scrubber's step");
    // Drawn bars have numbers where the page's own script has `${i}`.
    let bars = dom.match_indices("<rect class=\"bar\" x=\"").filter(|(i, m)| dom[i + m.len()..].starts_with(|c: char| c.is_ascii_digit())).count();
    assert_eq!(bars, steps, "one latency bar per step");
    assert!(dom.contains("setup before the first step: "), "the setup, apart from the steps");
    assert!(dom.contains(&format!("data-id=\"{id}\"")), "the episode listed");
    assert!(dom.contains("1 episodes stored"), "the health line");
    assert!(dom.contains("<b class=\"ok\">success</b>"), "the outcome");
    assert!(dom.contains("this agent does not plan"), "the plans table (the oracle makes none)");
    srv.stop().await;
}
