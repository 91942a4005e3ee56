#!/usr/bin/env python3
"""Table IV over training seeds (session 29): per-seed SR from each eval's JSON, and the
SR difference to the full network paired over the same 1,000 test episodes, from
successes.csv (one column per evaluation, one row per episode, exported from the run's
SQLite store). python3 table.py [DIR] reads DIR (default: this directory); the seeds are
those DIR holds evaluations for."""
import csv, glob, json, math, os, re, statistics, sys

HERE = sys.argv[1] if len(sys.argv) > 1 else os.path.dirname(os.path.abspath(__file__))
ROWS = [(1, "no-hgp-hsge-gafn", "no H-GP, HSGE, GAFN"), (2, "no-hsge-gafn", "no HSGE, GAFN"),
        (3, "no-hgp-gafn", "no H-GP, GAFN"), (4, "no-hgp", "no H-GP"), (5, "no-hsge", "no HSGE"),
        (6, "no-gafn", "no GAFN"), (7, "full", "full")]
SEEDS = sorted({int(re.match(r"ev-s(\d+)-", os.path.basename(p)).group(1)) for p in glob.glob(os.path.join(HERE, "ev-s*-*.json"))})

def load(seed, name):
    path = os.path.join(HERE, f"ev-s{seed}-{name}.json")
    return json.load(open(path)) if os.path.exists(path) else None

with open(os.path.join(HERE, "successes.csv")) as f:
    rows = list(csv.DictReader(f))
success = {col: {r["episode_id"]: int(r[col]) for r in rows} for col in rows[0] if col != "episode_id"}

def interval(diffs):
    m, se = statistics.mean(diffs), statistics.stdev(diffs) / math.sqrt(len(diffs))
    return f"{100*m:+.1f} [{100*(m-1.96*se):+.1f}, {100*(m+1.96*se):+.1f}]"

print("| ID | network | " + " | ".join(f"seed {s} SR [95 %] / SPL" for s in SEEDS) + " | mean SR (range) | mean SPL |")
print("|---|---|" + "---|" * len(SEEDS) + "---|---|")
for i, name, label in ROWS:
    cells, sr, spl = [], [], []
    for s in SEEDS:
        d = load(s, name)
        if d is None:
            cells.append("—"); continue
        a = d["all"]; lo, hi = a["sr_ci95"]
        cells.append(f"{a['sr']:.1f} [{lo:.1f}, {hi:.1f}] / {a['spl']:.2f}")
        sr.append(a["sr"]); spl.append(a["spl"])
    if not sr:
        print(f"| {i} | {label} | " + " | ".join(cells) + " | — | — |"); continue
    print(f"| {i} | {label} | " + " | ".join(cells) +
          f" | {statistics.mean(sr):.1f} ({min(sr):.1f}–{max(sr):.1f}) | {statistics.mean(spl):.2f} |")

print()
print("| ID | " + " | ".join(f"SR − full, seed {s} [95 %]" for s in SEEDS) + " | over the seeds [95 %] |")
print("|---|" + "---|" * len(SEEDS) + "---|")
for i, name, _ in ROWS[:-1]:
    cells, seeds = [], []
    for s in SEEDS:
        a, f = success.get(f"s{s}-{name}"), success.get(f"s{s}-full")
        if a is None or f is None:
            cells.append("—"); continue
        cells.append(interval([a[e] - f[e] for e in sorted(a)]))
        seeds.append((a, f))
    if not seeds:
        print(f"| {i} | " + " | ".join(cells) + " | — |"); continue
    ids = sorted(seeds[0][0])
    mean_diff = [statistics.mean(a[e] for a, _ in seeds) - statistics.mean(f[e] for _, f in seeds) for e in ids]
    print(f"| {i} | " + " | ".join(cells) + f" | {interval(mean_diff)} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''}) |")
