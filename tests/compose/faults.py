#!/usr/bin/env python3
"""End-to-end over real containers, with real faults.

Brings up docker-compose.yml (simulator ×3, policy ×2, one each of the rest), waits for
every container to be healthy, runs episodes through the REST API, then injects faults
and asserts on each:

  1. baseline: episodes spread over the simulator and policy replicas, all complete;
  2. the planner stopped mid-run: episodes keep stepping on the fallback planner and
     complete; started again, the planner service's plans resume;
  3. the policy killed: the affected episodes end with a recorded error, none is lost
     or half-written; restarted, new episodes run;
  4. the orchestrator restarted: finished episodes are still in the database and the
     dashboard (a real headless Chromium) shows them;
  5. one simulator replica cut off its network: its episodes fail clearly (or had
     finished), the others' complete, and new episodes avoid it.

Figures go to stdout and to results/compose.json. The stack is torn down at the end,
whatever happened. Needs: docker with docker-compose, the sagenav image
(deploy/build-images.sh), the model cache, chromium.
"""

import json
import os
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PROJECT = os.environ.get("SAGENAV_E2E_PROJECT", "sagenave2e")
PORT = int(os.environ.get("SAGENAV_E2E_PORT", "18080"))
BASE = f"http://127.0.0.1:{PORT}"
SCALE = {"simulator": 3, "policy": 2, "scene-graph": 2}
TERMINAL = {"done", "failed", "cancelled"}

ENV = dict(
    os.environ,
    SAGENAV_HTTP_PORT=str(PORT),
    SAGENAV_IDLE="true",  # only the episodes this test posts run
    SAGENAV_WORKERS="2",
    # The planner service's backend. The heuristic by default: on 2 shared cores an
    # embedded-LLM plan takes longer than these short episodes last (README, Deployment).
    SAGENAV_PLANNER_BACKEND=os.environ.get("SAGENAV_E2E_PLANNER", "heuristic"),
    SAGENAV_MODELS_DIR=os.environ.get("SAGENAV_MODELS_DIR", str(ROOT / ".cache/models")),
)
figures = {}


def log(msg):
    print(f"compose-e2e: {msg}", file=sys.stderr, flush=True)


def compose(*args, capture=False, check=True):
    cmd = ["docker-compose", "-p", PROJECT, "-f", str(ROOT / "docker-compose.yml"), *args]
    r = subprocess.run(cmd, env=ENV, text=True, capture_output=capture)
    if check and r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({r.returncode}): {r.stderr if capture else ''}")
    return r.stdout if capture else ""


def docker(*args, check=True):
    r = subprocess.run(["docker", *args], text=True, capture_output=True)
    if check and r.returncode != 0:
        raise SystemExit(f"docker {' '.join(args)}: {r.stderr.strip()}")
    return r.stdout.strip()


def containers(service):
    return [c for c in compose("ps", "-q", service, capture=True).split() if c]


def health(cid):
    return docker("inspect", "-f", "{{if .State.Health}}{{.State.Health.Status}}{{else}}{{.State.Status}}{{end}}", cid, check=False)


def ip_of(cid):
    return docker("inspect", "-f", "{{range .NetworkSettings.Networks}}{{.IPAddress}} {{end}}", cid).split()[0]


def wait_healthy(services, timeout=300):
    t0 = time.time()
    while True:
        states = {s: [health(c) for c in containers(s)] for s in services}
        if all(v and all(h == "healthy" for h in v) for v in states.values()):
            return time.time() - t0
        if time.time() - t0 > timeout:
            raise SystemExit(f"not healthy after {timeout} s: {states}")
        time.sleep(1)


def api(method, path, body=None, timeout=30):
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(BASE + path, data=data, method=method, headers={"content-type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read() or b"null")
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read() or b"null")


def wait_api(timeout=120):
    t0 = time.time()
    while time.time() - t0 < timeout:
        try:
            if api("GET", "/api/health", timeout=2)[0] == 200:
                return
        except OSError:
            pass
        time.sleep(0.5)
    raise SystemExit(f"{BASE}/api/health did not answer in {timeout} s")


# Scene/target pairs from the committed iTHOR val list, in order.
PAIRS = [(e["scene"], e["target"]) for e in map(json.loads, open(ROOT / "episodes/v1/ithor-val.jsonl"))]
_next = 0


def post(n, agent="sage-nav", planner="remote"):
    global _next
    ids = []
    for _ in range(n):
        scene, target = PAIRS[_next % len(PAIRS)]
        _next += 1
        status, body = api("POST", "/api/episodes", {"scene": scene, "target": target, "agent": agent, "planner": planner})
        assert status == 201, f"POST /api/episodes: {status} {body}"
        ids.append(body["id"])
    return ids


def get(i):
    status, rec = api("GET", f"/api/episodes/{i}")
    assert status == 200, f"GET /api/episodes/{i}: {status} {rec}"
    return rec


def wait_terminal(ids, timeout=240):
    t0 = time.time()
    while True:
        recs = {i: get(i) for i in ids}
        if all(r["status"] in TERMINAL for r in recs.values()):
            return recs
        if time.time() - t0 > timeout:
            left = {i: r["status"] for i, r in recs.items() if r["status"] not in TERMINAL}
            raise SystemExit(f"episodes not finished after {timeout} s: {left}")
        time.sleep(0.5)


def wait_running(ids, timeout=60):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if any(get(i)["status"] in ("running", "done") for i in ids):
            return
        time.sleep(0.05)
    raise SystemExit("no episode started")


def whole(rec):
    """A finished record is whole: done ones have metrics and one pose per action plus
    the start; failed ones have an error. Nothing in between."""
    i, s = rec["id"], rec["status"]
    if s == "done":
        assert rec["metrics"] is not None, f"episode {i}: done without metrics"
        assert len(rec["poses"]) == len(rec["actions"]) + 1, f"episode {i}: {len(rec['poses'])} poses for {len(rec['actions'])} actions"
        assert len(rec["step_ms"]) == len(rec["actions"]), f"episode {i}: step timings do not match its actions"
    elif s == "failed":
        assert rec["error"], f"episode {i}: failed without an error"
    else:
        raise AssertionError(f"episode {i}: unexpected status {s}")


def run_all_done(n, what, all_ids, planner="remote"):
    """Posts n episodes and asserts that every one completes."""
    ids = post(n, planner=planner)
    all_ids += ids
    recs = wait_terminal(ids)
    for r in recs.values():
        whole(r)
        assert r["status"] == "done", f"{what}: episode {r['id']} {r['status']}: {r['error']}"
    return recs


def plan_steps(rec):
    """Steps per plan backend: which backend made the plan each step used."""
    t = rec.get("trace") or {}
    backend = {p["id"]: p["backend"] for p in t.get("plans", [])}
    out = {}
    for pid in t.get("step_plans", []):
        if pid is not None:
            out[backend[pid]] = out.get(backend[pid], 0) + 1
    return out


def percentile(v, q):
    v = sorted(v)
    return v[min(len(v) - 1, int(q * len(v)))] if v else float("nan")


def chromium_dom(url):
    return subprocess.run(
        ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--virtual-time-budget=10000", "--dump-dom", url],
        text=True, capture_output=True, timeout=120,
    ).stdout


def main():
    all_ids = []
    compose("down", "-v", "--remove-orphans", "-t", "1", check=False)  # leftovers of an aborted run
    t_up = time.time()
    compose("up", "-d", "--no-build", *[f"--scale={s}={n}" for s, n in SCALE.items()])
    services = ["simulator", "scene-graph", "planner", "policy", "orchestrator"]
    figures["healthy_after_s"] = round(wait_healthy(services), 1)
    wait_api()
    for s, n in SCALE.items():
        assert len(containers(s)) == n, f"{s}: {len(containers(s))} containers, want {n}"
    log(f"stack healthy after {time.time() - t_up:.0f} s")

    # 1. Baseline: every episode completes, spread over the replicas.
    recs = run_all_done(12, "baseline", all_ids)
    ids = list(recs)
    sims = {r["provenance"]["simulator"].rsplit(":", 1)[0] for r in recs.values()}
    pols = {r["provenance"]["policy"].rsplit(":", 1)[0] for r in recs.values()}
    want_sims = {ip_of(c) for c in containers("simulator")}
    want_pols = {ip_of(c) for c in containers("policy")}
    assert sims == want_sims, f"episodes ran on simulators {sims}, replicas are {want_sims}"
    assert pols == want_pols, f"episodes ran on policies {pols}, replicas are {want_pols}"
    graphs = {r["provenance"].get("scene_graph", "").rsplit(":", 1)[0] for r in recs.values()}
    want_graphs = {ip_of(c) for c in containers("scene-graph")}
    assert graphs == want_graphs, f"episodes built their graphs on {graphs}, the scene-graph replicas are {want_graphs}"
    step_ms = [ms for r in recs.values() for ms in r["step_ms"]]
    figures["baseline"] = {"episodes": len(recs), "steps": len(step_ms), "step_ms_p50": round(percentile(step_ms, 0.5), 2), "step_ms_p99": round(percentile(step_ms, 0.99), 2), "simulator_replicas": len(sims), "policy_replicas": len(pols), "scene_graph_replicas": len(graphs)}
    log(f"baseline: {figures['baseline']}")

    # The episode's trace id is in the logs of the replicas it ran on.
    by_ip = {ip_of(c): c for c in containers("simulator") + containers("policy") + containers("scene-graph")}
    r = recs[ids[0]]
    for service in ("simulator", "policy", "scene_graph"):
        cid = by_ip[r["provenance"][service].rsplit(":", 1)[0]]
        logs = subprocess.run(["docker", "logs", cid], text=True, capture_output=True).stderr
        assert f"trace_id=ep-{r['id']}" in logs, f"{service} {cid[:12]}: no log line carries trace_id=ep-{r['id']}"

    # 2. The planner stopped mid-run, then started again. More episodes are posted
    #    while it is down, so that some surely step without it.
    ids = post(12)
    wait_running(ids)
    planner = containers("planner")
    docker("stop", "-t", "2", *planner)
    ids += post(12)
    all_ids += ids
    recs = wait_terminal(ids)
    fallback_steps = 0
    for r in recs.values():
        whole(r)
        assert r["status"] == "done", f"episode {r['id']} did not survive the planner stopping: {r['status']} {r['error']}"
        fallback_steps += plan_steps(r).get("heuristic-fallback", 0)
    assert fallback_steps > 0, "no step ran on the fallback planner while the planner was down"
    docker("start", *planner)
    wait_healthy(["planner"])
    time.sleep(4)  # the fallback's hold (3 s) runs out: the service is asked again
    resumed, llm_calls = {}, 0
    for _ in range(10):  # the service's plans land once an episode outlives one plan
        for r in run_all_done(6, "after the planner restart", all_ids).values():
            for b, n in plan_steps(r).items():
                resumed[b] = resumed.get(b, 0) + n
            llm_calls += sum(p["llm_invocations"] for p in (r.get("trace") or {}).get("plans", []) if not p["backend"].endswith("-fallback"))
        if any(not b.endswith("-fallback") for b in resumed):
            break
    service_steps = sum(n for b, n in resumed.items() if not b.endswith("-fallback"))
    assert service_steps > 0, f"the planner service's plans did not resume: {resumed}"
    figures["planner_stopped"] = {"episodes": len(recs), "completed": sum(r["status"] == "done" for r in recs.values()), "fallback_steps": fallback_steps, "steps_after_restart_by_backend": resumed, "llm_invocations_after_restart": llm_calls}
    log(f"planner stopped: {figures['planner_stopped']}")

    # 3. Every policy replica killed mid-run, then started again. Episodes are posted
    #    faster than two workers run them, so the kill lands with a queue behind it.
    ids = post(60)
    all_ids += ids
    policy = containers("policy")
    docker("kill", *policy)
    # While no policy runs, a new sage-nav episode is refused, naming the service.
    status, body = api("POST", "/api/episodes", {"scene": PAIRS[0][0], "target": PAIRS[0][1], "agent": "sage-nav", "planner": "remote"})
    assert status == 503 and "policy" in body["error"], f"POST while the policy is down: {status} {body}"
    recs = wait_terminal(ids)
    for r in recs.values():
        whole(r)
    failed = [r for r in recs.values() if r["status"] == "failed"]
    assert failed, "killing the policy failed no episode"
    assert all("policy" in r["error"] for r in failed), [r["error"] for r in failed]
    docker("start", *policy)
    wait_healthy(["policy"])
    after = run_all_done(4, "after the policy restart", all_ids)
    figures["policy_killed"] = {"episodes": len(recs), "failed_with_error": len(failed), "completed": len(recs) - len(failed), "after_restart_completed": len(after), "example_error": failed[0]["error"]}
    log(f"policy killed: {figures['policy_killed']}")

    # 4. The orchestrator restarted: the database keeps every episode; the dashboard shows them.
    before = {i: get(i)["status"] for i in all_ids}
    docker("restart", "-t", "5", *containers("orchestrator"))
    wait_healthy(["orchestrator"])
    wait_api()
    after_restart = {i: get(i)["status"] for i in all_ids}
    assert after_restart == before, "episodes changed across the orchestrator's restart"
    status, page = api("GET", f"/api/episodes?limit=500")
    assert status == 200 and page["total"] >= len(all_ids), page
    shown = max(all_ids)
    dom = chromium_dom(f"{BASE}/#episode={shown}")
    assert f'data-id="{shown}"' in dom, "the dashboard's episode table does not list the stored episodes"
    figures["orchestrator_restarted"] = {"episodes_kept": len(after_restart), "dashboard_rows": dom.count("data-id=")}
    log(f"orchestrator restarted: {figures['orchestrator_restarted']}")

    # 5. One simulator replica cut off its network mid-run.
    victim = containers("simulator")[0]
    victim_ip = ip_of(victim)
    network = f"{PROJECT}_sagenav"
    ids = post(30)
    all_ids += ids
    wait_running(ids)
    docker("network", "disconnect", network, victim)
    cut_at = time.time()
    recs = wait_terminal(ids)
    on_victim = [r for r in recs.values() if r["provenance"].get("simulator", "").startswith(victim_ip + ":")]
    others = [r for r in recs.values() if r not in on_victim]
    for r in recs.values():
        whole(r)
    for r in on_victim:
        assert r["status"] == "done" or "simulator at" in r["error"], f"episode {r['id']} on the cut replica: {r['error']}"
    for r in others:
        assert r["status"] == "done", f"episode {r['id']} on a healthy replica: {r['status']} {r['error']}"
    later = run_all_done(6, "after the cut", all_ids)
    for r in later.values():
        assert not r["provenance"]["simulator"].startswith(victim_ip + ":"), f"episode {r['id']} was sent to the cut replica"
    docker("network", "connect", network, victim)
    figures["simulator_cut"] = {
        "episodes": len(recs),
        "on_cut_replica": len(on_victim),
        "failed_on_cut_replica": sum(r["status"] == "failed" for r in on_victim),
        "completed_elsewhere": len(others),
        "after_cut_completed": len(later),
        "seconds_to_settle": round(time.time() - cut_at, 1),
    }
    log(f"simulator cut: {figures['simulator_cut']}")

    # None lost: every episode posted is stored, whole, in a final state.
    final = {i: get(i) for i in all_ids}
    for r in final.values():
        whole(r)
    figures["totals"] = {
        "episodes_posted": len(all_ids),
        "episodes_completed": sum(r["status"] == "done" for r in final.values()),
        "episodes_failed_with_error": sum(r["status"] == "failed" for r in final.values()),
        "episodes_lost": len(all_ids) - len(final),
        "fallback_steps": fallback_steps,
    }
    log(f"totals: {figures['totals']}")


if __name__ == "__main__":
    ok = False
    try:
        main()
        ok = True
    finally:
        if not ok:
            log("failed; the orchestrator's last log lines:")
            compose("logs", "--tail=40", "orchestrator", check=False)
        compose("down", "-v", "--remove-orphans", "-t", "2", check=False)
    out = ROOT / "results/compose.json"
    out.write_text(json.dumps(figures, indent=2) + "\n")
    print(json.dumps(figures, indent=2))
