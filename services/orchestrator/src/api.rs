//! The REST API and the dashboard (axum), reading from the store and the runner.
//!
//! Errors are JSON, `{"error": "...", "field": "..."}`, with a 4xx status naming what
//! was wrong with the request.

use std::collections::HashMap;
use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Bytes;
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use domain::{Category, Pose};
use serde_json::{json, Value};

use crate::runner::Runner;
use crate::store::{Filter, Status};

/// The dashboard: one page, no build step.
pub const DASHBOARD: &str = include_str!("dashboard.html");

/// Requests larger than this are refused (413).
pub const MAX_BODY_BYTES: usize = 64 * 1024;

/// A JSON error naming the field at fault.
pub struct ApiError {
    status: StatusCode,
    field: Option<String>,
    message: String,
}

impl ApiError {
    pub fn bad(field: &str, message: impl Into<String>) -> Self {
        ApiError { status: StatusCode::BAD_REQUEST, field: Some(field.into()), message: message.into() }
    }
    fn not_found(what: impl Into<String>) -> Self {
        ApiError { status: StatusCode::NOT_FOUND, field: None, message: what.into() }
    }
    fn internal(e: impl std::fmt::Display) -> Self {
        ApiError { status: StatusCode::INTERNAL_SERVER_ERROR, field: None, message: e.to_string() }
    }
    fn unavailable(e: impl std::fmt::Display) -> Self {
        ApiError { status: StatusCode::SERVICE_UNAVAILABLE, field: None, message: e.to_string() }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut body = json!({ "error": self.message });
        if let Some(f) = self.field {
            body["field"] = f.into();
        }
        (self.status, Json(body)).into_response()
    }
}

impl From<domain::ServiceError> for ApiError {
    fn from(e: domain::ServiceError) -> Self {
        match e {
            domain::ServiceError::InvalidArgument { field, message } => ApiError::bad(&field, message),
            domain::ServiceError::NotFound { kind, name } => ApiError::not_found(format!("{kind} not found: {name}")),
            domain::ServiceError::Unavailable(m) => ApiError::unavailable(m),
            other => ApiError::internal(other),
        }
    }
}

type ApiResult<T> = Result<T, ApiError>;

pub fn router(runner: Arc<Runner>) -> Router {
    Router::new()
        .route("/", get(|| async { Html(DASHBOARD) }))
        .route("/api/health", get(health))
        .route("/api/tables", get(tables))
        .route("/api/episodes", get(list).post(create))
        .route("/api/episodes/{id}", get(episode))
        .route("/api/episodes/{id}/cancel", post(cancel))
        .route("/api/episodes/{id}/live", get(live))
        .route("/api/episodes/{id}/trajectory.svg", get(trajectory_svg))
        .route("/api/episodes/{id}/frames/{step}", get(frame_png))
        .route("/api/scenes/{name}/map.svg", get(map_svg))
        .route("/api/openapi.json", get(|| async { Json(openapi()) }))
        .route("/metrics", get(metrics))
        .layer(axum::extract::DefaultBodyLimit::max(MAX_BODY_BYTES))
        .with_state(runner)
}

async fn health(State(r): State<Arc<Runner>>) -> ApiResult<Json<Value>> {
    let (queued, running) = r.load();
    let (total, _) = r.store.list(&Filter::default(), 0, 0).map_err(ApiError::internal)?;
    Ok(Json(json!({ "status": "ok", "episodes": total, "queued": queued, "running": running })))
}

async fn tables(State(r): State<Arc<Runner>>) -> ApiResult<Json<Value>> {
    let rows = r.store.summaries().map_err(ApiError::internal)?;
    Ok(Json(json!({ "source": "episodes stored in the database, finished (status done), grouped", "rows": rows })))
}

fn parse_id(s: &str) -> ApiResult<i64> {
    s.parse::<i64>().ok().filter(|&v| v > 0).ok_or_else(|| ApiError::bad("id", format!("{s:?} is not a positive integer")))
}

/// `GET /api/episodes?benchmark&split&agent&success&run&offset&limit`.
async fn list(State(r): State<Arc<Runner>>, Query(q): Query<HashMap<String, String>>) -> ApiResult<Json<Value>> {
    let mut f = Filter::default();
    let (mut offset, mut limit) = (0u64, 50u64);
    for (k, v) in &q {
        match k.as_str() {
            "benchmark" => f.benchmark = Some(one_of(k, v, &["ithor", "robothor"])?),
            "split" => f.split = Some(one_of(k, v, &["train", "val", "test"])?),
            "agent" => f.agent = Some(v.clone()),
            "run" => f.run = Some(v.clone()),
            "status" => f.status = Some(one_of(k, v, &["queued", "running", "done", "failed", "cancelled"])?),
            "success" => f.success = Some(v.parse::<bool>().map_err(|_| ApiError::bad(k, format!("{v:?} is not true or false")))?),
            "offset" => offset = v.parse().map_err(|_| ApiError::bad(k, format!("{v:?} is not a non-negative integer")))?,
            "limit" => {
                limit = v.parse().ok().filter(|l| (1..=500).contains(l)).ok_or_else(|| ApiError::bad(k, format!("{v:?} is not an integer in 1..=500")))?;
            }
            other => return Err(ApiError::bad(other, "unknown query parameter (benchmark, split, agent, success, status, run, offset, limit)")),
        }
    }
    let (total, episodes) = r.store.list(&f, offset, limit).map_err(ApiError::internal)?;
    Ok(Json(json!({ "total": total, "offset": offset, "limit": limit, "episodes": episodes })))
}

fn one_of(field: &str, v: &str, allowed: &[&str]) -> ApiResult<String> {
    if allowed.contains(&v) { Ok(v.to_string()) } else { Err(ApiError::bad(field, format!("{v:?} is not one of {}", allowed.join(", ")))) }
}

async fn episode(State(r): State<Arc<Runner>>, Path(id): Path<String>) -> ApiResult<Json<Value>> {
    let id = parse_id(&id)?;
    let rec = r.store.get(id).map_err(ApiError::internal)?.ok_or_else(|| ApiError::not_found(format!("episode {id}")))?;
    Ok(Json(serde_json::to_value(rec).map_err(ApiError::internal)?))
}

/// `POST /api/episodes {"scene","target","agent","planner"[,"start"{x,z,yaw,pitch}][,"seed"]}`.
async fn create(State(r): State<Arc<Runner>>, body: Bytes) -> ApiResult<(StatusCode, Json<Value>)> {
    let v: Value = serde_json::from_slice(&body).map_err(|e| ApiError::bad("body", format!("not JSON: {e}")))?;
    let obj = v.as_object().ok_or_else(|| ApiError::bad("body", "must be a JSON object"))?;
    for k in obj.keys() {
        if !["scene", "target", "agent", "planner", "start", "seed"].contains(&k.as_str()) {
            return Err(ApiError::bad(k, "unknown field (scene, target, agent, planner, start, seed)"));
        }
    }
    let text = |k: &str, default: Option<&str>| -> ApiResult<String> {
        match obj.get(k) {
            Some(Value::String(s)) => Ok(s.clone()),
            None => default.map(str::to_string).ok_or_else(|| ApiError::bad(k, "is required")),
            Some(_) => Err(ApiError::bad(k, "must be a string")),
        }
    };
    let scene_name = text("scene", None)?;
    let target: Category = text("target", None)?.parse().map_err(|e: domain::ServiceError| ApiError::bad("target", e.to_string()))?;
    let agent = text("agent", Some("sage-nav"))?;
    let planner = text("planner", Some("heuristic"))?;
    let seed = match obj.get("seed") {
        None => 0,
        Some(s) => s.as_u64().ok_or_else(|| ApiError::bad("seed", "must be a non-negative integer"))?,
    };
    let start = match obj.get("start") {
        None => None,
        Some(p) => Some(serde_json::from_value::<Pose>(p.clone()).map_err(|e| ApiError::bad("start", format!("{e} (want {{\"x\",\"z\",\"yaw\",\"pitch\"}})")))?),
    };
    let scene = r.sim.scenes_store().get(&scene_name).map_err(|e| ApiError::bad("scene", e.to_string()))?;
    let ep = crate::episodes::single_episode(&scene, target, start, seed)?;
    r.check_agent(&agent, &planner).map_err(|e| match e {
        // A bad field is the caller's; a service it needs being down is a 503.
        e @ (domain::ServiceError::InvalidArgument { .. } | domain::ServiceError::Unavailable(_)) => ApiError::from(e),
        other => ApiError::bad("agent", other.to_string()),
    })?;
    let benchmark = if scene_name.starts_with("FloorPlan_") { "robothor" } else { "ithor" };
    let id = r.submit(benchmark, "adhoc", ep.clone(), &agent, &planner)?;
    Ok((StatusCode::CREATED, Json(json!({ "id": id, "episode": ep }))))
}

async fn cancel(State(r): State<Arc<Runner>>, Path(id): Path<String>) -> ApiResult<(StatusCode, Json<Value>)> {
    let id = parse_id(&id)?;
    if r.cancel(id) {
        return Ok((StatusCode::ACCEPTED, Json(json!({ "id": id, "cancelling": true }))));
    }
    match r.store.get(id).map_err(ApiError::internal)? {
        None => Err(ApiError::not_found(format!("episode {id}"))),
        Some(rec) => Err(ApiError { status: StatusCode::CONFLICT, field: Some("id".into()), message: format!("episode {id} is {:?}, not queued or running", rec.status).to_lowercase() }),
    }
}

/// Server-sent events: one `step` event per control step, then an `end` event.
async fn live(State(r): State<Arc<Runner>>, Path(id): Path<String>) -> ApiResult<Response> {
    let id = parse_id(&id)?;
    // Subscribe before looking, so that an episode ending in between still sends its end.
    let rx = r.live.subscribe();
    let rec = r.store.get(id).map_err(ApiError::internal)?.ok_or_else(|| ApiError::not_found(format!("episode {id}")))?;
    if !matches!(rec.status, Status::Queued | Status::Running) {
        // Already over: a single end event.
        let ev = Event::default().event("end").json_data(json!({ "id": id, "status": rec.status })).map_err(ApiError::internal)?;
        let s = tokio_stream::once(Ok::<_, Infallible>(ev));
        return Ok(Sse::new(s).into_response());
    }
    // A forwarder picks this episode's steps off the broadcast and ends after its last.
    let (tx, out) = tokio::sync::mpsc::channel::<Result<Event, Infallible>>(256);
    let mut rx = rx;
    tokio::spawn(async move {
        loop {
            let s = match rx.recv().await {
                Ok(s) if s.id == id => s,
                Ok(_) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                Err(tokio::sync::broadcast::error::RecvError::Closed) => break,
            };
            let end = s.status.is_some();
            let ev = Event::default().event(if end { "end" } else { "step" }).json_data(&s).unwrap_or_default();
            if tx.send(Ok(ev)).await.is_err() || end {
                break;
            }
        }
    });
    let stream = tokio_stream::wrappers::ReceiverStream::new(out);
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(10))).into_response())
}

fn svg(body: String) -> Response {
    ([(header::CONTENT_TYPE, "image/svg+xml")], body).into_response()
}

async fn map_svg(State(r): State<Arc<Runner>>, Path(name): Path<String>) -> ApiResult<Response> {
    let scene = r.sim.scenes_store().get(&name).map_err(|e| ApiError::not_found(e.to_string()))?;
    Ok(svg(sim::image::map_svg(&scene.world.spec, &[])))
}

async fn trajectory_svg(State(r): State<Arc<Runner>>, Path(id): Path<String>) -> ApiResult<Response> {
    let id = parse_id(&id)?;
    let rec = r.store.get(id).map_err(ApiError::internal)?.ok_or_else(|| ApiError::not_found(format!("episode {id}")))?;
    let scene = r.sim.scenes_store().get(&rec.episode.scene).map_err(ApiError::internal)?;
    // The last plan that was used, as numbered marks.
    let marks: Vec<([f32; 3], String)> = rec
        .trace
        .as_ref()
        .and_then(|t| t.plans.iter().rev().find(|p| p.applied_at.is_some()))
        .map(|p| p.planned.iter().map(|(label, pos)| (*pos, label.clone())).collect())
        .unwrap_or_default();
    let path = if rec.poses.is_empty() { vec![rec.episode.start] } else { rec.poses.clone() };
    Ok(svg(sim::image::map_svg_marked(&scene.world.spec, &path, &marks)))
}

/// The egocentric frame before step `step` (0 = the start; the last is the final pose), PNG.
async fn frame_png(State(r): State<Arc<Runner>>, Path((id, step)): Path<(String, String)>) -> ApiResult<Response> {
    let id = parse_id(&id)?;
    let step: usize = step.trim_end_matches(".png").parse().map_err(|_| ApiError::bad("step", format!("{step:?} is not a step number")))?;
    let rec = r.store.get(id).map_err(ApiError::internal)?.ok_or_else(|| ApiError::not_found(format!("episode {id}")))?;
    let pose = *rec.poses.get(step).ok_or_else(|| ApiError::bad("step", format!("episode {id} has poses 0..{}", rec.poses.len())))?;
    let scene = r.sim.scenes_store().get(&rec.episode.scene).map_err(ApiError::internal)?;
    let png = tokio::task::spawn_blocking(move || {
        let f = sim::render::render(&scene.world, &pose, 160);
        sim::image::png_bytes(f.width, f.height, &f.rgb)
    })
    .await
    .map_err(ApiError::internal)?;
    Ok(([(header::CONTENT_TYPE, "image/png")], png).into_response())
}

/// Prometheus text exposition.
async fn metrics(State(r): State<Arc<Runner>>) -> Response {
    let s = r.stats.lock().unwrap_or_else(|p| p.into_inner()).clone();
    let (p50, p99) = s.latency();
    let (queued, running) = r.load();
    let mut out = String::new();
    let mut put = |name: &str, kind: &str, help: &str, lines: &[(String, f64)]| {
        out.push_str(&format!("# HELP {name} {help}\n# TYPE {name} {kind}\n"));
        for (labels, v) in lines {
            out.push_str(&format!("{name}{labels} {v}\n"));
        }
    };
    put("sagenav_episodes_total", "counter", "Episodes ended since start, by status.", &[
        ("{status=\"done\"}".into(), s.episodes_done as f64),
        ("{status=\"failed\"}".into(), s.episodes_failed as f64),
        ("{status=\"cancelled\"}".into(), s.episodes_cancelled as f64),
    ]);
    put("sagenav_successes_total", "counter", "Successful episodes since start.", &[(String::new(), s.successes as f64)]);
    put("sagenav_steps_total", "counter", "Control steps run since start.", &[(String::new(), s.steps as f64)]);
    put("sagenav_plans_total", "counter", "Plans asked for by finished episodes.", &[(String::new(), s.plans as f64)]);
    put("sagenav_plans_failed_total", "counter", "Plans that failed (the episode kept its previous plan).", &[(String::new(), s.plans_failed as f64)]);
    put("sagenav_llm_invocations_total", "counter", "LLM backend calls made by finished episodes' plans.", &[(String::new(), s.llm_invocations as f64)]);
    put("sagenav_step_latency_ms", "gauge", "Control-step latency over the latest steps.", &[("{quantile=\"0.5\"}".into(), p50), ("{quantile=\"0.99\"}".into(), p99)]);
    put("sagenav_episodes_queued", "gauge", "Episodes waiting for a worker.", &[(String::new(), queued as f64)]);
    put("sagenav_episodes_running", "gauge", "Episodes running now.", &[(String::new(), running as f64)]);
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response()
}

/// A hand-written OpenAPI 3 description of the routes above.
pub fn openapi() -> Value {
    let err = json!({ "description": "bad request; `field` names what was wrong", "content": { "application/json": { "schema": { "$ref": "#/components/schemas/Error" } } } });
    let id = json!({ "name": "id", "in": "path", "required": true, "schema": { "type": "integer", "minimum": 1 } });
    json!({
        "openapi": "3.0.3",
        "info": { "title": "SageNav orchestrator", "version": env!("CARGO_PKG_VERSION") },
        "paths": {
            "/api/health": { "get": { "summary": "Liveness and queue depth", "responses": { "200": { "description": "ok" } } } },
            "/api/tables": { "get": { "summary": "SR/SPL/DTS per benchmark, split, agent and planner over stored episodes", "responses": { "200": { "description": "rows" } } } },
            "/api/episodes": {
                "get": { "summary": "Stored episodes, newest first", "parameters": [
                    { "name": "benchmark", "in": "query", "schema": { "type": "string", "enum": ["ithor", "robothor"] } },
                    { "name": "split", "in": "query", "schema": { "type": "string", "enum": ["train", "val", "test"] } },
                    { "name": "agent", "in": "query", "schema": { "type": "string" } },
                    { "name": "success", "in": "query", "schema": { "type": "boolean" } },
                    { "name": "run", "in": "query", "schema": { "type": "string" } },
                    { "name": "offset", "in": "query", "schema": { "type": "integer", "minimum": 0 } },
                    { "name": "limit", "in": "query", "schema": { "type": "integer", "minimum": 1, "maximum": 500 } }
                ], "responses": { "200": { "description": "a page" }, "400": err } },
                "post": { "summary": "Queue an episode", "requestBody": { "content": { "application/json": { "schema": { "$ref": "#/components/schemas/NewEpisode" } } } },
                          "responses": { "201": { "description": "queued; its id" }, "400": err } }
            },
            "/api/episodes/{id}": { "get": { "summary": "One episode whole: trajectory, actions, plans, timings, metrics", "parameters": [id], "responses": { "200": { "description": "the episode" }, "404": { "description": "no such episode" } } } },
            "/api/episodes/{id}/cancel": { "post": { "summary": "Stop a queued or running episode", "parameters": [id], "responses": { "202": { "description": "cancelling" }, "409": { "description": "already over" } } } },
            "/api/episodes/{id}/live": { "get": { "summary": "Server-sent events: `step` per control step, then `end`", "parameters": [id], "responses": { "200": { "description": "text/event-stream" } } } },
            "/api/episodes/{id}/trajectory.svg": { "get": { "summary": "Top-down map with the trajectory and the last plan's waypoints", "parameters": [id], "responses": { "200": { "description": "image/svg+xml" } } } },
            "/api/episodes/{id}/frames/{step}": { "get": { "summary": "The egocentric frame at a step (PNG)", "parameters": [id, { "name": "step", "in": "path", "required": true, "schema": { "type": "integer" } }], "responses": { "200": { "description": "image/png" } } } },
            "/api/scenes/{name}/map.svg": { "get": { "summary": "A scene's top-down map", "parameters": [{ "name": "name", "in": "path", "required": true, "schema": { "type": "string" } }], "responses": { "200": { "description": "image/svg+xml" } } } },
            "/metrics": { "get": { "summary": "Prometheus metrics", "responses": { "200": { "description": "text/plain" } } } }
        },
        "components": { "schemas": {
            "Error": { "type": "object", "properties": { "error": { "type": "string" }, "field": { "type": "string" } }, "required": ["error"] },
            "NewEpisode": { "type": "object", "required": ["scene", "target"], "properties": {
                "scene": { "type": "string", "example": "FloorPlan1" }, "target": { "type": "string", "example": "Toaster" },
                "agent": { "type": "string", "enum": ["sage-nav", "random", "oracle"], "default": "sage-nav" },
                "planner": { "type": "string", "enum": ["heuristic", "embedded", "openai"], "default": "heuristic" },
                "start": { "type": "object", "properties": { "x": { "type": "number" }, "z": { "type": "number" }, "yaw": { "type": "integer" }, "pitch": { "type": "integer" } } },
                "seed": { "type": "integer", "minimum": 0 }
            } }
        } }
    })
}
