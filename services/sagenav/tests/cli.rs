//! The `sagenav` binary as a user runs it: deterministic JSON, seeds that change the
//! episodes, pictures written, and clear errors for bad input.

use std::process::{Command, Output};

use serde_json::Value;

/// This test process's own episode database, so that tests never write into the tree.
fn db() -> std::path::PathBuf {
    std::env::temp_dir().join(format!("sagenav-cli-{}", std::process::id())).join("episodes.sqlite")
}

fn sagenav(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sagenav")).args(args).env("SAGENAV__STORE__PATH", db()).output().expect("run sagenav")
}

fn json(args: &[&str]) -> Value {
    let out = sagenav(args);
    assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("one JSON object on stdout")
}

fn without_timing(mut v: Value) -> Value {
    v.as_object_mut().unwrap().remove("timing");
    v
}

#[test]
fn eval_json_is_identical_between_runs_outside_timing() {
    let args = ["eval", "--benchmark", "ithor", "--split", "test", "--agent", "random", "--episodes", "80", "--json"];
    let (a, b) = (json(&args), json(&args));
    for key in ["benchmark", "split", "agent", "episodes", "seed", "all", "long", "long_m", "provenance", "timing"] {
        assert!(a.get(key).is_some(), "missing {key}");
    }
    for key in ["sr", "spl", "spl_metric", "dts", "optimal_steps_mean", "steps_mean"] {
        assert!(a["all"][key].is_number(), "all.{key}");
    }
    assert_eq!(a["episodes"], 80);
    assert_eq!(without_timing(a), without_timing(b));
}

#[test]
fn a_second_eval_resumes_from_the_database() {
    let args = ["eval", "--benchmark", "ithor", "--split", "val", "--agent", "random", "--episodes", "12", "--json"];
    let first = sagenav(&args);
    assert!(first.status.success());
    let second = sagenav(&args);
    assert!(String::from_utf8_lossy(&second.stderr).contains("12 of 12 episodes were already in"), "{}", String::from_utf8_lossy(&second.stderr));
    let (a, b): (Value, Value) = (serde_json::from_slice(&first.stdout).unwrap(), serde_json::from_slice(&second.stdout).unwrap());
    assert_eq!(b["timing"]["resumed_episodes"], 12);
    // The steps' latencies are stored with the episodes, so a read-back reports them.
    assert!(a["timing"]["step_latency_ms"]["p99"].as_f64().unwrap() > 0.0, "{}", a["timing"]);
    assert_eq!(b["timing"]["step_latency_ms"], a["timing"]["step_latency_ms"], "the latencies the episodes were measured with");
    assert_eq!(a["timing"]["setup_ms"]["episodes"], 12, "{}", a["timing"]);
    assert_eq!(b["timing"]["setup_ms"], a["timing"]["setup_ms"], "the setups stored with the episodes");
    assert_eq!(without_timing(a), without_timing(b), "resumed results are the same results");
    // --no-db neither reads nor writes it.
    let mut fresh = args.to_vec();
    fresh.push("--no-db");
    let c: Value = serde_json::from_slice(&sagenav(&fresh).stdout).unwrap();
    assert_eq!(c["timing"]["resumed_episodes"], 0);
}

#[test]
fn a_seed_changes_the_episodes() {
    let base = ["eval", "--benchmark", "ithor", "--split", "val", "--agent", "oracle", "--episodes", "40", "--json"];
    let a = json(&base);
    let mut seeded = base.to_vec();
    seeded.extend(["--seed", "9"]);
    let b = json(&seeded);
    assert_eq!(b["seed"], 9);
    assert_eq!(b["all"]["sr"], 100.0);
    assert_ne!(a["all"]["optimal_steps_mean"], b["all"]["optimal_steps_mean"]);
}

#[test]
fn zero_shot_keeps_only_unseen_targets() {
    let v = json(&["eval", "--benchmark", "ithor", "--split", "test", "--agent", "oracle", "--zero-shot", "--json"]);
    let committed = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../episodes/v1/ithor-test.jsonl")).unwrap();
    let unseen = committed.lines().filter(|l| l.contains("\"unseen\":true")).count();
    assert_eq!(v["episodes"].as_u64().unwrap() as usize, unseen);
    assert_eq!(v["zero_shot"], true);
}

#[test]
fn generated_apartments_are_evaluated_by_range_and_bad_ranges_are_named() {
    let v = json(&["eval", "--benchmark", "robothor", "--generated", "2001-2002", "--agent", "oracle", "--no-db", "--json"]);
    assert_eq!(v["episodes"], 40, "20 episodes per apartment");
    assert_eq!(v["split"], "generated 2001-2002");
    assert_eq!(v["all"]["sr"], 100.0);
    for bad in ["0-3", "5-4", "1-100001", "7", "a-b"] {
        let out = sagenav(&["eval", "--benchmark", "robothor", "--generated", bad, "--agent", "oracle", "--no-db"]);
        assert!(!out.status.success(), "{bad}");
        assert!(String::from_utf8_lossy(&out.stderr).contains("--generated"), "{bad}: {}", String::from_utf8_lossy(&out.stderr));
    }
    let out = sagenav(&["eval", "--benchmark", "ithor", "--generated", "1-2", "--agent", "oracle", "--no-db"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--generated: generated apartments are RoboTHOR-like"));
}

#[test]
fn episodes_command_reproduces_the_committed_file() {
    let out = sagenav(&["episodes", "--benchmark", "robothor", "--split", "val"]);
    assert!(out.status.success());
    let committed = std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/../../episodes/v1/robothor-val.jsonl")).unwrap();
    assert!(out.stdout == committed, "stdout differs from episodes/v1/robothor-val.jsonl");
}

#[test]
fn render_and_map_write_pictures() {
    let dir = std::env::temp_dir().join(format!("sagenav-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let png = dir.join("view.png");
    let out = sagenav(&["render", "--scene", "FloorPlan5", "--resolution", "96", "--out", png.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    let svg = dir.join("map.svg");
    assert!(sagenav(&["map", "--scene", "FloorPlan5", "--out", svg.to_str().unwrap()]).status.success());
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.starts_with("<svg") && text.contains(">Fridge<") && text.contains(">kitchen<"));
    let map_png = dir.join("map.png");
    assert!(sagenav(&["map", "--scene", "FloorPlan_Val2_1", "--out", map_png.to_str().unwrap()]).status.success());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bad_input_fails_clearly() {
    let out = sagenav(&["render", "--scene", "FloorPlan999", "--out", "/tmp/never.png"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("scene not found: FloorPlan999"));
    let out = sagenav(&["render", "--scene", "FloorPlan5", "--pose", "nan,1,0,0", "--out", "/tmp/never.png"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("`pose.x`"), "{}", String::from_utf8_lossy(&out.stderr));
    let out = sagenav(&["eval", "--benchmark", "habitat"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("benchmark"));
    let out = sagenav(&["map", "--scene", "FloorPlan5", "--out", "/tmp/map.gif"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains(".svg or .png"));
}

#[test]
fn graph_show_prints_the_hierarchy_and_rejects_unknown_noise() {
    let v = json(&["graph", "show", "--scene", "FloorPlan205", "--json"]);
    let nodes = v["nodes"].as_array().unwrap();
    assert!(nodes.iter().any(|n| n["level"] == "room"));
    assert!(nodes.iter().filter(|n| n["level"] == "object").count() > 5);
    assert!(v["edges"].as_array().unwrap().iter().any(|e| e["relation"] == "child_of"));
    let out = sagenav(&["graph", "show", "--scene", "FloorPlan205", "--noise", "loud"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--noise must be off or default"));
}

#[test]
fn models_path_reports_the_cache() {
    let out = sagenav(&["models", "path"]);
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("all-minilm-l6-v2"));
}

#[test]
fn plan_prints_grounded_waypoints_and_a_virtual_target_when_hidden() {
    let v = json(&["plan", "--scene", "FloorPlan_Val2_3", "--target", "AlarmClock", "--backend", "heuristic", "--hide-target", "--json"]);
    assert_eq!(v["backend"], "heuristic");
    for k in ["waypoints", "virtual_target", "llm_invocations", "cache_hits", "latency_ms"] {
        assert!(v.get(k).is_some(), "missing {k}: {v}");
    }
    assert!(v["virtual_target"]["cluster"].as_u64().is_some(), "{v}");
    let wps = v["waypoints"].as_array().unwrap();
    assert!(!wps.is_empty());
    assert!(wps.iter().all(|w| w["category"] != "AlarmClock"), "the hidden target is never a waypoint");
    assert!(wps.iter().all(|w| w["position"].as_array().unwrap().len() == 3 && ["object", "group"].contains(&w["level"].as_str().unwrap())));
    // A seen target is planned first and needs no virtual node.
    let seen = json(&["plan", "--scene", "FloorPlan_Val2_3", "--target", "AlarmClock", "--backend", "heuristic", "--json"]);
    assert!(seen["virtual_target"].is_null());
    assert_eq!(seen["waypoints"][0]["category"], "AlarmClock");
}

#[test]
fn plan_rejects_unknown_backends_targets_and_scenes_by_name() {
    for (args, needle) in [
        (vec!["plan", "--scene", "FloorPlan_Val2_3", "--target", "AlarmClock", "--backend", "gpt9"], "--backend"),
        (vec!["plan", "--scene", "FloorPlan_Val2_3", "--target", "Unicorn", "--backend", "heuristic"], "--target"),
        (vec!["plan", "--scene", "Atlantis", "--target", "AlarmClock", "--backend", "heuristic"], "--scene"),
        (vec!["plan", "--scene", "FloorPlan_Val2_3", "--target", "AlarmClock", "--backend", "openai"], "--llm-url"),
    ] {
        let out = sagenav(&args);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

/// `eval --sim grpc://…` runs the same evaluation against a simulator server: the same
/// JSON outside timing and provenance as in process.
#[test]
fn eval_over_a_simulator_server_matches_in_process() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let addr = format!("127.0.0.1:{port}");
    let mut server = Command::new(env!("CARGO_BIN_EXE_sagenav")).args(["serve", "simulator", "--addr", &addr]).stderr(std::process::Stdio::null()).spawn().unwrap();
    let args = ["eval", "--benchmark", "ithor", "--split", "val", "--agent", "random", "--episodes", "10", "--no-db", "--json"];
    let local = json(&args);
    let mut remote_args = args.to_vec();
    let url = format!("grpc://{addr}");
    remote_args.extend(["--sim", &url]);
    // The server may take a moment to bind.
    let mut remote = None;
    for _ in 0..50 {
        let out = sagenav(&remote_args);
        if out.status.success() {
            remote = Some(serde_json::from_slice::<Value>(&out.stdout).unwrap());
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    server.kill().ok();
    let remote = remote.expect("eval over gRPC succeeded");
    assert_eq!(without_timing(local), without_timing(remote));
    let out = sagenav(&["eval", "--agent", "random", "--episodes", "2", "--no-db", "--sim", &format!("grpc://127.0.0.1:{}", std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port())]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--sim"), "{}", String::from_utf8_lossy(&out.stderr));
}

/// Killing `eval` mid-run (SIGKILL: no chance to clean up) and running it again
/// completes the evaluation: every episode stored exactly once, the finished ones
/// read back, and the JSON equal to an uninterrupted run's.
#[test]
fn a_killed_evaluation_resumes_without_losing_or_duplicating_episodes() {
    let dir = std::env::temp_dir().join(format!("sagenav-kill-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let db = dir.join("kill.sqlite");
    let args = ["eval", "--benchmark", "robothor", "--split", "test", "--agent", "random", "--json"];
    let run = || {
        let mut c = Command::new(env!("CARGO_BIN_EXE_sagenav"));
        c.args(args).env("SAGENAV__STORE__PATH", &db);
        c
    };
    let count = || -> i64 {
        rusqlite::Connection::open(&db).ok().and_then(|c| c.query_row("SELECT COUNT(*) FROM episodes", [], |r| r.get(0)).ok()).unwrap_or(0)
    };
    let mut child = run().stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
    let t0 = std::time::Instant::now();
    while count() < 20 {
        assert!(t0.elapsed().as_secs() < 120, "no episode was stored in 2 minutes");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let stored = count();
    assert!((20..1000).contains(&stored), "killed mid-run: {stored} of 1000 stored");
    let out = run().output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let resumed: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(resumed["timing"]["resumed_episodes"].as_i64(), Some(stored), "every stored episode was read back, none re-run");
    assert_eq!(count(), 1000, "each episode stored exactly once");
    let mut straight_args = args.to_vec();
    straight_args.push("--no-db");
    let (mut a, mut b) = (without_timing(resumed), without_timing(json(&straight_args)));
    for v in [&mut a, &mut b] {
        v.as_object_mut().unwrap().remove("run");
    }
    assert_eq!(a, b, "the same results as an uninterrupted run");
}

/// `eval --paper` on a small subset: all four tables written, each row either measured
/// or naming the command that trains its checkpoint, and a second run (resumed from the
/// database) gives the same JSON outside timing.
#[test]
fn eval_paper_writes_four_tables_and_a_second_run_agrees() {
    let dir = std::env::temp_dir().join(format!("sagenav-paper-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out = dir.to_str().unwrap();
    let args = ["eval", "--paper", "--episodes", "2", "--backend", "heuristic", "--out", out];
    let tables = |args: &[&str]| -> Value {
        let o = sagenav(args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_str(&std::fs::read_to_string(dir.join("tables.json")).unwrap()).unwrap()
    };
    let first = tables(&args);
    let md = std::fs::read_to_string(dir.join("tables.md")).unwrap();
    for t in ["Table I ", "Table II ", "Table III ", "Table IV "] {
        assert!(md.contains(t), "{t} missing from tables.md");
    }
    let rows = first["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 18);
    for r in rows {
        assert!(r["paper"].is_array(), "the paper's figures beside ours");
        match r["missing"].as_str() {
            Some(m) => assert!(m.contains("sagenav train --benchmark") && r["ours"].is_null(), "{m}"),
            None => assert_eq!(r["ours"]["episodes"], 2, "{r}"),
        }
    }
    let random = rows.iter().find(|r| r["row"] == "Random" && r["benchmark"] == "ithor").unwrap();
    assert!(random["ours"]["all"]["sr"].is_number(), "Random needs no checkpoint, so it is always measured");
    let strip = |mut v: Value| {
        for r in v["rows"].as_array_mut().unwrap() {
            r.as_object_mut().unwrap().remove("timing");
        }
        v
    };
    assert_eq!(strip(first), strip(tables(&args)), "a second run gives identical JSON outside timing");
}

/// `eval --paper --tables IV --policies DIR`: only Table IV's rows, each checkpoint looked
/// up in DIR. The full network's (rows 4 and 7) is there and measured; the others are
/// reported missing, with a train command that writes into DIR. `--ablations DIR` moves
/// only Table IV, and Table I's baseline (Table IV's ID 1), there.
#[test]
fn eval_paper_takes_its_checkpoints_from_policies_and_runs_only_the_tables_named() {
    let dir = std::env::temp_dir().join(format!("sagenav-paper-policies-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let policies = dir.join("policies");
    std::fs::create_dir_all(policies.join("ithor-full")).unwrap();
    let committed = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/policy/ithor-full");
    for f in ["config.json", "policy.safetensors"] {
        std::fs::copy(committed.join(f), policies.join("ithor-full").join(f)).unwrap();
    }
    let out = dir.join("out");
    let (p, o, db) = (policies.to_str().unwrap(), out.to_str().unwrap(), dir.join("db.sqlite"));
    let run = sagenav(&["eval", "--paper", "--tables", "iv", "--policies", p, "--episodes", "2", "--backend", "heuristic", "--out", o, "--db", db.to_str().unwrap()]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(out.join("tables.json")).unwrap()).unwrap();
    let rows = doc["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 7, "Table IV's seven rows and no others");
    for r in rows {
        assert_eq!(r["table"], "IV");
        // Only row 7: row 4 (w/o H-GP) is a network of its own, trained without waypoints.
        let full_net = r["without"] == "";
        if full_net {
            assert_eq!(r["ours"]["episodes"], 2, "{r}");
            assert!(r["ours"]["provenance"]["policy"]["checkpoint"].as_str().unwrap().starts_with(p), "{r}");
        } else {
            let m = r["missing"].as_str().unwrap();
            assert!(m.contains(&format!("no checkpoint at {p}/ithor-no-")) && m.contains(&format!("--out {p}/ithor-no-")), "{m}");
        }
    }
    let md = std::fs::read_to_string(out.join("tables.md")).unwrap();
    assert!(md.contains("Table IV ") && !md.contains("Table I ") && !md.contains("Table II "), "{md}");
    // With --ablations, Table IV reads that set and the other tables keep --policies:
    // the same full network is two runs, one per checkpoint.
    let run = sagenav(&["eval", "--paper", "--tables", "i,iv", "--ablations", p, "--episodes", "2", "--backend", "heuristic", "--out", o, "--db", db.to_str().unwrap()]);
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(out.join("tables.json")).unwrap()).unwrap();
    let checkpoint = |table: &str, row: &str| -> String {
        let r = doc["rows"].as_array().unwrap().iter().find(|r| r["table"] == table && r["row"] == row && r["benchmark"] == "ithor").unwrap_or_else(|| panic!("Table {table} {row}"));
        r["ours"]["provenance"]["policy"]["checkpoint"].as_str().unwrap_or_else(|| panic!("{r}")).to_string()
    };
    assert!(checkpoint("IV", "7 (full)").starts_with(p), "Table IV from --ablations");
    let headline = checkpoint("I", "SAGE-Nav");
    assert!(!headline.starts_with(p) && headline.ends_with("models/policy/ithor-full"), "Table I from --policies: {headline}");
    let baseline = doc["rows"].as_array().unwrap().iter().find(|r| r["table"] == "I" && r["benchmark"] == "ithor" && r["row"].as_str().unwrap().starts_with("Baseline")).unwrap();
    assert!(baseline["missing"].as_str().unwrap().contains(&format!("no checkpoint at {p}/ithor-no-hgp-hsge-gafn")), "Table I's baseline is Table IV's ID 1, from --ablations: {baseline}");
    let md = std::fs::read_to_string(out.join("tables.md")).unwrap();
    assert!(md.contains(&format!("(Table IV's and Table I's baseline from `{p}`)")), "{md}");
    let bad = sagenav(&["eval", "--paper", "--tables", "I,V", "--out", o, "--no-db"]);
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("--tables: \"V\""), "{}", String::from_utf8_lossy(&bad.stderr));
}

/// `sagenav up --policy-addr`: the policy server's `Info` says how its checkpoint was
/// trained, so with RoboTHOR's (trained with exploration) the episodes explore, as
/// `eval` does, and record it with the checkpoint's digest.
#[test]
fn up_with_a_remote_policy_follows_its_checkpoints_exploration() {
    let dir = std::env::temp_dir().join(format!("sagenav-up-remote-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let free = || std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let (policy_port, http_port) = (free(), free());
    let checkpoint = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/policy/robothor-full");
    let mut server = Command::new(env!("CARGO_BIN_EXE_sagenav"))
        .args(["serve", "policy", "--checkpoint", checkpoint.to_str().unwrap(), "--addr", &format!("127.0.0.1:{policy_port}")])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", policy_port)).is_err() {
        assert!(t0.elapsed().as_secs() < 60, "the policy server did not listen within a minute");
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let db = dir.join("up.sqlite");
    let mut up = Command::new(env!("CARGO_BIN_EXE_sagenav"))
        .args(["up", "--http", &format!("127.0.0.1:{http_port}"), "--benchmark", "robothor", "--agent", "sage-nav", "--backend", "heuristic"])
        .args(["--policy-addr", &format!("grpc://127.0.0.1:{policy_port}"), "--db", db.to_str().unwrap()])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let c = reqwest::blocking::Client::builder().timeout(std::time::Duration::from_secs(10)).build().unwrap();
    let base = format!("http://127.0.0.1:{http_port}");
    let t0 = std::time::Instant::now();
    let id = loop {
        if let Ok(page) = c.get(format!("{base}/api/episodes?status=done&agent=sage-nav")).send().and_then(|r| r.json::<Value>()) {
            if let Some(id) = page["episodes"][0]["id"].as_i64() {
                break id;
            }
        }
        assert!(t0.elapsed().as_secs() < 180, "no sage-nav episode finished within 3 minutes");
        std::thread::sleep(std::time::Duration::from_millis(300));
    };
    let ep = c.get(format!("{base}/api/episodes/{id}")).send().unwrap().json::<Value>().unwrap();
    let config: Value = serde_json::from_str(&std::fs::read_to_string(checkpoint.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["policy"]["explore"], true, "the checkpoint was trained with exploration");
    assert_eq!(ep["provenance"]["explore"], true, "{}", ep["provenance"]);
    assert_eq!(ep["provenance"]["sha256"].as_str().map(str::len), Some(64), "the served checkpoint's digest: {}", ep["provenance"]);
    for child in [&mut up, &mut server] {
        child.kill().unwrap();
        child.wait().unwrap();
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `sagenav up` as a user starts it: it serves the dashboard and the API, and episodes
/// run and are stored without anyone posting them; a restart keeps them.
#[test]
fn up_serves_the_dashboard_with_episodes_running() {
    let dir = std::env::temp_dir().join(format!("sagenav-up-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let db = dir.join("up.sqlite");
    let c = reqwest::blocking::Client::builder().timeout(std::time::Duration::from_secs(10)).build().unwrap();
    let start = || {
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let child = Command::new(env!("CARGO_BIN_EXE_sagenav"))
            .args(["up", "--http", &format!("127.0.0.1:{port}"), "--agent", "oracle", "--backend", "heuristic", "--db", db.to_str().unwrap()])
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        (child, format!("http://127.0.0.1:{port}"))
    };
    let episodes_when = |base: &str, want: u64| -> u64 {
        let t0 = std::time::Instant::now();
        loop {
            if let Ok(h) = c.get(format!("{base}/api/health")).send().and_then(|r| r.json::<Value>()) {
                let n = h["episodes"].as_u64().unwrap_or(0);
                if n >= want {
                    return n;
                }
            }
            assert!(t0.elapsed().as_secs() < 120, "fewer than {want} episodes after 2 minutes");
            std::thread::sleep(std::time::Duration::from_millis(200));
        }
    };
    let (mut up, base) = start();
    episodes_when(&base, 3);
    let page = c.get(format!("{base}/")).send().unwrap().text().unwrap();
    assert!(page.contains("<title>SageNav dashboard</title>"));
    let done = c.get(format!("{base}/api/episodes?status=done&agent=oracle")).send().unwrap().json::<Value>().unwrap();
    assert!(done["total"].as_u64().unwrap() >= 1, "{done}");
    assert_eq!(done["episodes"][0]["success"], true, "the oracle's episodes succeed");
    up.kill().unwrap();
    up.wait().unwrap();
    let (mut again, base) = start();
    let before = done["total"].as_u64().unwrap();
    episodes_when(&base, before); // answers once it is up
    let after = c.get(format!("{base}/api/episodes?status=done")).send().unwrap().json::<Value>().unwrap()["total"].as_u64().unwrap();
    assert!(after >= before, "{after} done after the restart, {before} before: finished episodes survive it");
    again.kill().unwrap();
    again.wait().unwrap();
}

/// A binary run from inside a checkout reads that checkout's `models/`, found above the
/// working directory, not the one it was built in; a checkpoint there that does not load
/// stops `bench loop` with an error naming it, instead of measuring fresh weights.
#[test]
fn the_checkpoints_are_found_above_the_working_directory() {
    let root = std::env::temp_dir().join(format!("sagenav-models-{}", std::process::id()));
    let full = root.join("models/policy/ithor-full");
    std::fs::create_dir_all(&full).unwrap();
    std::fs::write(full.join("config.json"), "{ not json").unwrap();
    let below = root.join("a/b");
    std::fs::create_dir_all(&below).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_sagenav"))
        .args(["bench", "loop", "--backend", "heuristic", "--episodes", "1", "--rounds", "1", "--warm", "false", "--json"])
        .current_dir(&below)
        .env_remove("SAGENAV_MODELS")
        .env("SAGENAV__STORE__PATH", db())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "measured something: {}", String::from_utf8_lossy(&out.stdout));
    assert!(stderr.contains(&full.display().to_string()) && stderr.contains("config.json"), "{stderr}");
    assert!(stderr.contains("SAGENAV_MODELS"), "{stderr}");
    let _ = std::fs::remove_dir_all(&root);
}

/// `bench loop` over both transports and the three planner conditions: a row each, an
/// episode's setup timed apart from its steps, and with `--steps` every timed step in a
/// CSV file whose rows add up to the rows' step counts.
#[test]
fn bench_loop_reports_every_condition_and_writes_its_steps() {
    let csv = std::env::temp_dir().join(format!("sagenav-bench-loop-{}.csv", std::process::id()));
    let v = json(&["bench", "loop", "--backend", "heuristic", "--episodes", "2", "--rounds", "1", "--warm", "false", "--slow-ms", "100", "--json", "--steps", csv.to_str().unwrap()]);
    let rows = v["results"].as_array().unwrap();
    let conditions: Vec<(String, String)> = rows.iter().map(|r| (r["transport"].as_str().unwrap().into(), r["planner"].as_str().unwrap().into())).collect();
    for t in ["inproc", "grpc"] {
        for p in ["normal", "slow", "down"] {
            assert!(conditions.contains(&(t.into(), p.into())), "no row for {t}/{p}");
        }
    }
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("transport,planner,episode,step,total_ms,observe_ms,perceive_ms,act_ms,simulate_ms"));
    let steps: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    for r in rows {
        let (t, p) = (r["transport"].as_str().unwrap(), r["planner"].as_str().unwrap());
        let mine: Vec<&Vec<&str>> = steps.iter().filter(|s| s[0] == t && s[1] == p).collect();
        assert_eq!(mine.len() as u64, r["steps"].as_u64().unwrap(), "{t}/{p}: one CSV row per timed step");
        assert_eq!(mine.iter().filter(|s| s[3] == "0").count(), 2, "{t}/{p}: each episode's steps start at 0");
        assert_eq!(r["setup"]["episodes"], 2, "{t}/{p}: a setup per episode");
        for s in &mine {
            let ms: Vec<f64> = s[4..].iter().map(|x| x.parse().unwrap()).collect();
            assert!(ms.iter().all(|x| x.is_finite()) && ms[0] >= ms[1] + ms[2] + ms[3] - 1e-3, "{t}/{p}: {s:?}");
        }
    }
    let _ = std::fs::remove_file(&csv);
}

/// `train --val-escape` belongs to evaluation's navigation: without `--dagger-rules` it is
/// refused before anything is loaded or written, naming both flags.
#[test]
fn train_refuses_the_validation_escape_without_the_rules() {
    let out_dir = std::env::temp_dir().join(format!("sagenav-val-escape-{}", std::process::id()));
    let out = sagenav(&["train", "--benchmark", "ithor", "--val-escape", "3", "--out", out_dir.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("--val-escape 3") && err.contains("--dagger-rules"), "{err}");
    assert!(!out_dir.exists(), "nothing was written");
}
