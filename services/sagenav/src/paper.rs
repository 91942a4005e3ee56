//! `sagenav eval --paper`: the paper's four tables on our benchmark, with the paper's own
//! figures beside ours. Every row is an ordinary evaluation through the database, so an
//! interrupted run resumes where it stopped; a row whose checkpoint has not been trained
//! is reported as missing, with the command that trains it.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use domain::{Benchmark, Split};
use serde_json::{json, Value};

use crate::commands::{run_eval, AgentKind, EvalArgs, COMMIT};

/// What one row evaluates.
#[derive(Clone)]
struct Row {
    table: &'static str,
    label: &'static str,
    benchmark: Benchmark,
    agent: AgentKind,
    without: &'static str,
    zero_shot: bool,
    /// `None`: the run's backend; `Some("heuristic")`: the row is "without the LLM".
    backend: Option<&'static str>,
    /// The paper's figures: SR, SPL, DTS for ALL then L≥5 (Table II: ALL only).
    paper: Vec<Option<f64>>,
}

fn p(v: &[f64]) -> Vec<Option<f64>> {
    v.iter().map(|&x| Some(x)).collect()
}

fn rows() -> Vec<Row> {
    use AgentKind::*;
    use Benchmark::*;
    let r = |table, label, benchmark, agent, without, zero_shot, backend, paper| Row { table, label, benchmark, agent, without, zero_shot, backend, paper };
    vec![
        r("I", "Random", Ithor, Random, "", false, None, p(&[3.72, 1.93, 1.45, 0.21, 0.08, 1.95])),
        r("I", "Baseline (ID 1: no H-GP, HSGE, GAFN)", Ithor, SageNav, "hgp,hsge,gafn", false, None, p(&[74.21, 40.23, 0.48, 65.53, 39.75, 0.62])),
        r("I", "SAGE-Nav", Ithor, SageNav, "", false, None, p(&[82.47, 42.34, 0.32, 77.22, 43.73, 0.43])),
        r("I", "Random", Robothor, Random, "", false, None, p(&[0.0, 0.0, 2.50, 0.0, 0.0, 3.10])),
        r("I", "Baseline (ID 1: no H-GP, HSGE, GAFN)", Robothor, SageNav, "hgp,hsge,gafn", false, None, vec![None; 6]),
        r("I", "SAGE-Nav", Robothor, SageNav, "", false, None, p(&[52.35, 30.12, 0.72, 40.82, 22.95, 1.10])),
        r("II", "w/o Unseen Inference", Ithor, SageNav, "unseen", true, None, p(&[73.84, 33.50, 0.40])),
        r("II", "w/o LLM Reasoning", Ithor, SageNav, "", true, Some("heuristic"), p(&[73.30, 33.19, 0.42])),
        r("II", "w/o Alignment Fusion", Ithor, SageNav, "gafn", true, None, p(&[70.65, 30.80, 0.47])),
        r("II", "SAGE-Nav", Ithor, SageNav, "", true, None, p(&[75.05, 34.05, 0.38])),
        r("III", "SAGE-Nav", Robothor, SageNav, "", false, None, p(&[52.4, 30.1])),
        r("IV", "1", Ithor, SageNav, "hgp,hsge,gafn", false, None, p(&[74.21, 40.23, 0.48, 65.53, 39.75, 0.62])),
        r("IV", "2 (H-GP)", Ithor, SageNav, "hsge,gafn", false, None, p(&[76.80, 41.93, 0.41, 71.33, 43.71, 0.54])),
        r("IV", "3 (HSGE)", Ithor, SageNav, "hgp,gafn", false, None, p(&[75.62, 42.50, 0.45, 67.15, 41.87, 0.57])),
        r("IV", "4 (w/o H-GP)", Ithor, SageNav, "hgp", false, None, p(&[79.52, 41.36, 0.31, 74.35, 42.81, 0.46])),
        r("IV", "5 (w/o HSGE)", Ithor, SageNav, "hsge", false, None, p(&[80.15, 40.85, 0.35, 75.10, 42.26, 0.48])),
        r("IV", "6 (w/o GAFN)", Ithor, SageNav, "gafn", false, None, p(&[78.65, 43.73, 0.39, 73.95, 44.94, 0.50])),
        r("IV", "7 (full)", Ithor, SageNav, "", false, None, p(&[82.47, 42.34, 0.32, 77.22, 43.73, 0.43])),
    ]
}

/// The paper's Table III efficiency columns: latency (s per step) and LLM calls per episode.
const PAPER_III: [f64; 2] = [0.42, 9.1];

/// Where the tables go.
pub struct PaperArgs {
    pub out: PathBuf,
}

/// The tables `--tables` names, checked: `I`, `II`, `III` or `IV`, comma-separated.
fn parse_tables(list: &str) -> anyhow::Result<Vec<&'static str>> {
    let mut out = Vec::new();
    for t in list.split(',').map(str::trim).filter(|t| !t.is_empty()) {
        let t = ["I", "II", "III", "IV"].into_iter().find(|k| k.eq_ignore_ascii_case(t)).with_context(|| format!("--tables: {t:?} is not a table; use I, II, III or IV, comma-separated"))?;
        if !out.contains(&t) {
            out.push(t);
        }
    }
    anyhow::ensure!(!out.is_empty(), "--tables: no table named; use I, II, III or IV, comma-separated");
    Ok(out)
}

/// The train command that makes a row's missing checkpoint at `dir`: the recipe the
/// other checkpoints of its set were trained with, when one of them has a one-stage
/// command for the same benchmark and split, else the bare command.
fn train_command(r: &Row, dir: &std::path::Path) -> String {
    let without = policy::Without::parse(r.without).unwrap_or_default();
    let net = policy::Without { unseen: false, ..without };
    let variant = [(net.hgp, "hgp"), (net.hsge, "hsge"), (net.gafn, "gafn")].iter().filter(|x| x.0).map(|x| x.1).collect::<Vec<_>>().join(",");
    if let Some(c) = recipe_of_set(r, dir, &variant) {
        return c;
    }
    let mut c = format!("sagenav train --benchmark {}", r.benchmark.name());
    if !variant.is_empty() {
        c.push_str(&format!(" --without {variant}"));
    }
    if r.zero_shot {
        c.push_str(" --zero-shot");
    }
    if dir != policy::checkpoint::default_dir(r.benchmark.name(), net, r.zero_shot) {
        c.push_str(&format!(" --out {}", shown(dir)));
    }
    c
}

/// A sibling checkpoint's one-stage `train` command (no `&&`, no `--init`) for the same
/// benchmark and split, in name order, with `--without` and `--out` set for `dir`.
fn recipe_of_set(r: &Row, dir: &std::path::Path, variant: &str) -> Option<String> {
    let mut siblings: Vec<PathBuf> = std::fs::read_dir(dir.parent()?).ok()?.filter_map(|e| Some(e.ok()?.path())).collect();
    siblings.sort();
    siblings.into_iter().find_map(|sib| {
        let doc: Value = serde_json::from_str(&std::fs::read_to_string(sib.join("config.json")).ok()?).ok()?;
        let t = &doc["training"];
        let same = t["benchmark"].as_str() == Some(r.benchmark.name()) && t["zero_shot"].as_bool().unwrap_or(false) == r.zero_shot;
        let cmd = t["command"].as_str().filter(|c| same && c.starts_with("train ") && !c.contains("&&"))?;
        // Arguments were joined by single spaces, so an empty `--without` value survives.
        let mut args: Vec<String> = cmd.split(' ').map(str::to_string).collect();
        if args.iter().any(|a| a == "--init" || a.starts_with("--init=")) {
            return None;
        }
        set_option(&mut args, "--without", variant);
        set_option(&mut args, "--out", &shown(dir));
        Some(format!("sagenav {}", args.join(" ")))
    })
}

/// Sets `flag`'s value in `args` (removing the flag when `value` is empty).
fn set_option(args: &mut Vec<String>, flag: &str, value: &str) {
    if let Some(i) = args.iter().position(|a| a == flag) {
        args.drain(i..(i + 2).min(args.len()));
    }
    if !value.is_empty() {
        args.extend([flag.to_string(), value.to_string()]);
    }
}

/// A checkpoint path as the README spells it: under `models/`, when it is.
fn shown(dir: &std::path::Path) -> String {
    let models = policy::checkpoint::models_dir();
    match dir.strip_prefix(&models) {
        Ok(rest) => format!("models/{}", rest.display()),
        Err(_) => dir.display().to_string(),
    }
}

fn fmt(v: Option<f64>, d: usize) -> String {
    v.map(|x| format!("{x:.d$}")).unwrap_or_else(|| "—".into())
}

/// Runs every row that can run and writes the tables. `base` carries the run-wide
/// options (episodes subset, backend, noise, database).
pub fn paper(base: &EvalArgs, a: &PaperArgs) -> anyhow::Result<()> {
    let tables = parse_tables(&base.tables)?;
    let rows: Vec<Row> = rows().into_iter().filter(|r| tables.contains(&r.table)).collect();
    let mut done: BTreeMap<String, Value> = BTreeMap::new();
    let mut out_rows = Vec::new();
    for (k, r) in rows.iter().enumerate() {
        let backend = r.backend.map(str::to_string).unwrap_or_else(|| base.planner.backend.clone());
        let agent = match r.agent {
            AgentKind::Random => "random",
            AgentKind::Oracle => "oracle",
            AgentKind::SageNav => "sage-nav",
        };
        // Table I's baseline is Table IV's ID 1, so it comes from the same set.
        let root = match &base.ablations {
            Some(set) if r.table == "IV" || r.label.starts_with("Baseline (ID 1") => set,
            _ => &base.policies,
        };
        let without = policy::Without::parse(r.without).map_err(anyhow::Error::msg)?;
        let dir = policy::checkpoint::dir_in(root, r.benchmark.name(), without, r.zero_shot);
        // Rows of different tables share a run only when they share the checkpoint too.
        let key = format!("{}/{agent}/{}/{}/{backend}/{}", r.benchmark, r.without, r.zero_shot, dir.display());
        let needs_checkpoint = matches!(r.agent, AgentKind::SageNav);
        let missing = needs_checkpoint && !(dir.join("config.json").is_file() && dir.join("policy.safetensors").is_file());
        let ours = if missing {
            None
        } else if let Some(v) = done.get(&key) {
            Some(v.clone())
        } else {
            eprintln!("eval --paper: [{}/{}] Table {} {} ({}, {})", k + 1, rows.len(), r.table, r.label, r.benchmark, backend);
            let mut args = base.clone();
            args.benchmark = r.benchmark;
            args.split = Split::Test;
            args.agent = r.agent;
            args.without = r.without.into();
            args.zero_shot = r.zero_shot;
            args.planner.backend = backend.clone();
            args.policies = root.clone();
            let report = run_eval(&args, true).with_context(|| format!("Table {} row {:?}", r.table, r.label))?;
            let j = report.to_json();
            done.insert(key.clone(), j.clone());
            Some(j)
        };
        out_rows.push(json!({
            "table": r.table,
            "row": r.label,
            "benchmark": r.benchmark.name(),
            "agent": agent,
            "without": r.without,
            "zero_shot": r.zero_shot,
            "planner": if needs_checkpoint { backend.as_str() } else { "—" },
            "ours": ours.as_ref().map(|j| json!({
                "episodes": j["episodes"], "all": j["all"], "long": j["long"],
                "llm_invocations_per_episode": j["llm_invocations_per_episode"],
                "planner_requests_per_episode": j["planner_requests_per_episode"],
                "provenance": j["provenance"], "run": j["run"],
            })),
            "timing": ours.as_ref().map(|j| j["timing"].clone()),
            "missing": missing.then(|| format!("no checkpoint at {}; train it with `{}`", shown(&dir), train_command(r, &dir))),
            "paper": r.paper,
        }));
    }
    let command = std::env::args().skip(1).collect::<Vec<_>>().join(" ");
    let doc = json!({ "commit": COMMIT, "command": format!("sagenav {command}"), "episodes_per_row": base.episodes, "policies": shown(&base.policies), "ablations": base.ablations.as_deref().map(shown), "rows": out_rows });
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    std::fs::write(a.out.join("tables.json"), serde_json::to_string_pretty(&doc)?)?;
    let md = markdown(&doc);
    std::fs::write(a.out.join("tables.md"), &md)?;
    print!("{md}");
    eprintln!("wrote {} and {}", a.out.join("tables.md").display(), a.out.join("tables.json").display());
    Ok(())
}

fn markdown(doc: &Value) -> String {
    let rows = doc["rows"].as_array().expect("rows");
    let mut s = format!(
        "# The paper's tables on our benchmark\n\nCommit `{}`, command `{}`{}, checkpoints from `{}`{}. Ours are measured on our simulator, not AI2-THOR; the paper's figures are printed beside them, marked *paper*. — means not run (see the notes) or not reported.\n",
        doc["commit"].as_str().unwrap_or(""),
        doc["command"].as_str().unwrap_or(""),
        doc["episodes_per_row"].as_u64().map(|n| format!(", a stratified subset of {n} test episodes per row")).unwrap_or_default(),
        doc["policies"].as_str().unwrap_or("models/policy"),
        doc["ablations"].as_str().map(|a| format!(" (Table IV's and Table I's baseline from `{a}`)")).unwrap_or_default(),
    );
    let mut notes = Vec::new();
    let fig = |r: &Value, bucket: &str, key: &str| r["ours"][bucket][key].as_f64();
    // SR with its 95 % interval, as the ablation ordering is read against it.
    let sr = |r: &Value, bucket: &str| match (fig(r, bucket, "sr"), r["ours"][bucket]["sr_ci95"].as_array()) {
        (Some(v), Some(ci)) if ci.len() == 2 => format!("{v:.2} [{}, {}]", fmt(ci[0].as_f64(), 1), fmt(ci[1].as_f64(), 1)),
        (v, _) => fmt(v, 2),
    };
    let paper = |r: &Value, i: usize| r["paper"].get(i).and_then(Value::as_f64);
    let mut note = |r: &Value| {
        if let Some(m) = r["missing"].as_str() {
            let n = format!("Table {} {} ({}): {m}", r["table"].as_str().unwrap_or(""), r["row"].as_str().unwrap_or(""), r["benchmark"].as_str().unwrap_or(""));
            if !notes.contains(&n) {
                notes.push(n);
            }
        }
    };
    for (table, title) in [("I", "Table I — iTHOR and RoboTHOR"), ("II", "Table II — zero-shot (iTHOR, the six unseen categories)"), ("III", "Table III — performance vs. efficiency (RoboTHOR)"), ("IV", "Table IV — modules (iTHOR)")] {
        if !rows.iter().any(|r| r["table"] == table) {
            continue;
        }
        s.push_str(&format!("\n## {title}\n\n"));
        match table {
            "I" | "IV" => {
                s.push_str("| Benchmark | Row | Planner | Episodes | ALL SR [95 %] | ALL SPL | ALL DTS | L≥5 SR [95 %] | L≥5 SPL | L≥5 DTS | *paper* ALL SR / SPL / DTS | *paper* L≥5 SR / SPL / DTS |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n");
                for r in rows.iter().filter(|r| r["table"] == table) {
                    note(r);
                    s.push_str(&format!(
                        "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} / {} / {} | {} / {} / {} |\n",
                        r["benchmark"].as_str().unwrap_or(""), r["row"].as_str().unwrap_or(""), r["planner"].as_str().unwrap_or(""),
                        r["ours"]["episodes"].as_u64().map(|n| n.to_string()).unwrap_or_else(|| "—".into()),
                        sr(r, "all"), fmt(fig(r, "all", "spl"), 2), fmt(fig(r, "all", "dts"), 2),
                        sr(r, "long"), fmt(fig(r, "long", "spl"), 2), fmt(fig(r, "long", "dts"), 2),
                        fmt(paper(r, 0), 2), fmt(paper(r, 1), 2), fmt(paper(r, 2), 2), fmt(paper(r, 3), 2), fmt(paper(r, 4), 2), fmt(paper(r, 5), 2),
                    ));
                }
            }
            "II" => {
                s.push_str("| Row | Planner | Episodes | SR | SPL | DTS | *paper* SR / SPL / DTS |\n|---|---|---|---|---|---|---|\n");
                for r in rows.iter().filter(|r| r["table"] == table) {
                    note(r);
                    s.push_str(&format!(
                        "| {} | {} | {} | {} | {} | {} | {} / {} / {} |\n",
                        r["row"].as_str().unwrap_or(""), r["planner"].as_str().unwrap_or(""),
                        r["ours"]["episodes"].as_u64().map(|n| n.to_string()).unwrap_or_else(|| "—".into()),
                        fmt(fig(r, "all", "sr"), 2), fmt(fig(r, "all", "spl"), 2), fmt(fig(r, "all", "dts"), 2),
                        fmt(paper(r, 0), 2), fmt(paper(r, 1), 2), fmt(paper(r, 2), 2),
                    ));
                }
            }
            _ => {
                s.push_str("| Row | Planner | Episodes | SR | SPL | step latency p50 / p99 (ms) | LLM calls per episode | *paper* SR / SPL / latency (s) / LLM calls |\n|---|---|---|---|---|---|---|---|\n");
                for r in rows.iter().filter(|r| r["table"] == table) {
                    note(r);
                    let t = &r["timing"]["step_latency_ms"];
                    s.push_str(&format!(
                        "| {} | {} | {} | {} | {} | {} / {} | {} | {} / {} / {} / {} |\n",
                        r["row"].as_str().unwrap_or(""), r["planner"].as_str().unwrap_or(""),
                        r["ours"]["episodes"].as_u64().map(|n| n.to_string()).unwrap_or_else(|| "—".into()),
                        fmt(fig(r, "all", "sr"), 2), fmt(fig(r, "all", "spl"), 2), fmt(t["p50"].as_f64(), 2), fmt(t["p99"].as_f64(), 2),
                        fmt(r["ours"]["llm_invocations_per_episode"].as_f64(), 2),
                        fmt(paper(r, 0), 1), fmt(paper(r, 1), 1), PAPER_III[0], PAPER_III[1],
                    ));
                }
            }
        }
    }
    if !notes.is_empty() {
        s.push_str("\n## Not run\n\n");
        for n in notes {
            s.push_str(&format!("- {n}\n"));
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A missing row of a set trained with one recipe is given that recipe, with its
    /// own variant and directory; a set without one gets the bare command.
    #[test]
    fn a_missing_rows_command_is_its_sets_recipe() {
        let set = std::env::temp_dir().join(format!("sagenav-recipe-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&set);
        std::fs::create_dir_all(set.join("ithor-full")).unwrap();
        let rows = rows();
        let id5 = rows.iter().find(|r| r.table == "IV" && r.without == "hsge").unwrap();
        let zero_shot = rows.iter().find(|r| r.table == "II" && r.without == "gafn").unwrap();
        let missing = set.join("ithor-no-hsge");
        let bare = format!("sagenav train --benchmark ithor --without hsge --out {}", missing.display());
        assert_eq!(train_command(id5, &missing), bare, "no sibling has a config");
        let write = |command: &str, zero_shot: bool| {
            let doc = json!({ "training": { "benchmark": "ithor", "zero_shot": zero_shot, "command": command } });
            std::fs::write(set.join("ithor-full/config.json"), doc.to_string()).unwrap();
        };
        let recipe = format!("train --benchmark ithor --without  --episodes 1500 --teacher waypoint --seed 1 --out {}", set.join("ithor-full").display());
        write(&recipe, false);
        assert_eq!(train_command(id5, &missing), format!("sagenav train --benchmark ithor --episodes 1500 --teacher waypoint --seed 1 --without hsge --out {}", missing.display()));
        // Without H-GP is a network of its own, trained without waypoints.
        let id1 = rows.iter().find(|r| r.table == "IV" && r.without == "hgp,hsge,gafn").unwrap();
        let id1_dir = policy::checkpoint::dir_in(&set, "ithor", policy::Without::parse(id1.without).unwrap(), false);
        assert_eq!(id1_dir, set.join("ithor-no-hgp-hsge-gafn"));
        assert_eq!(train_command(id1, &id1_dir), format!("sagenav train --benchmark ithor --episodes 1500 --teacher waypoint --seed 1 --without hgp,hsge,gafn --out {}", id1_dir.display()));
        // The recipe is for the other split, or is several stages, or starts from weights.
        let zs_missing = set.join("ithor-zeroshot-no-gafn");
        assert_eq!(train_command(zero_shot, &zs_missing), format!("sagenav train --benchmark ithor --without gafn --zero-shot --out {}", zs_missing.display()));
        write(&format!("{recipe} && train --benchmark ithor --init x"), false);
        assert_eq!(train_command(id5, &missing), bare);
        write(&format!("{recipe} --init x"), false);
        assert_eq!(train_command(id5, &missing), bare);
        std::fs::remove_dir_all(&set).unwrap();
    }
}
