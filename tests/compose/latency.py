#!/usr/bin/env python3
"""Step latency of the same episodes in one process and across containers.

Runs the first N episodes of the iTHOR val list (sage-nav) through `sagenav up --idle`
on this host, then through the compose stack (simulator ×3, policy ×2), and prints
p50/p99 of the per-step wall time each stored, and how many plans landed (were used by
a step) per episode. Usage: tests/compose/latency.py [N, default 48] [planner backend:
heuristic (default) or embedded]
"""

import json
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(__file__))
import faults  # noqa: E402

N = int(sys.argv[1]) if len(sys.argv) > 1 else 48
BACKEND = sys.argv[2] if len(sys.argv) > 2 else "heuristic"
faults.ENV["SAGENAV_PLANNER_BACKEND"] = BACKEND


def measure(label, planner):
    faults._next = 0
    recs = faults.run_all_done(N, label, [], planner=planner)
    ms = [m for r in recs.values() for m in r["step_ms"]]
    plans = [p for r in recs.values() for p in r["trace"]["plans"]]
    landed = [p for p in plans if p["applied_at"] is not None]
    row = {
        "where": label,
        "planner": BACKEND,
        "episodes": len(recs),
        "steps": len(ms),
        "p50_ms": round(faults.percentile(ms, 0.5), 2),
        "p99_ms": round(faults.percentile(ms, 0.99), 2),
        "plans_asked": len(plans),
        "plans_landed": len(landed),
        "landed_by_backend": {b: sum(p["backend"] == b for p in landed) for b in sorted({p["backend"] for p in landed})},
    }
    print(json.dumps(row), flush=True)
    return row


rows = []
port = 18181
with tempfile.TemporaryDirectory() as d:
    up = subprocess.Popen([str(faults.ROOT / "target/release/sagenav"), "up", "--idle", "--workers", "2", "--planner", BACKEND, "--http", f"127.0.0.1:{port}", "--db", f"{d}/l.sqlite"], stderr=subprocess.DEVNULL)
    try:
        faults.BASE = f"http://127.0.0.1:{port}"
        faults.wait_api()
        rows.append(measure("one process", BACKEND))
    finally:
        up.terminate()
        up.wait()

faults.BASE = f"http://127.0.0.1:{faults.PORT}"
try:
    faults.compose("up", "-d", "--no-build", *[f"--scale={s}={n}" for s, n in faults.SCALE.items()])
    faults.wait_healthy(["simulator", "scene-graph", "planner", "policy", "orchestrator"])
    faults.wait_api()
    rows.append(measure("containers", "remote"))
finally:
    faults.compose("down", "-v", "--remove-orphans", "-t", "2", check=False)
out = faults.ROOT / f"results/compose-latency-{BACKEND}.json"
out.write_text(json.dumps(rows, indent=2) + "\n")
