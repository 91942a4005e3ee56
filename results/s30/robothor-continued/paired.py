"""Paired SR and step-SPL differences between two checkpoints over the same episodes
(successes.csv: per-episode results exported from the runs' SQLite stores).

Run: python3 results/s30/robothor-continued/paired.py            (session 30: s30 − s18)
     python3 results/s30/robothor-continued/paired.py results/s31/rejected-robothor-round2/successes.csv s30 rt3
"""
import csv, math, os, sys
from collections import defaultdict

here = os.path.dirname(os.path.abspath(__file__))
path, base, new = (sys.argv[1:4] if len(sys.argv) >= 4 else (os.path.join(here, 'successes.csv'), 's18', 's30'))
rows = defaultdict(dict)
with open(path) as fh:
    for r in csv.DictReader(fh):
        rows[(r['checkpoint'], r['split'])][r['episode']] = (float(r['success']), float(r['spl']))
for split in sorted({s for _, s in rows}):
    a, b = rows.get((base, split), {}), rows.get((new, split), {})
    common = sorted(set(a) & set(b))
    if len(common) < 2:
        continue
    for k, name in ((0, 'SR'), (1, 'SPL')):
        d = [100.0 * (b[e][k] - a[e][k]) for e in common]
        n, m = len(d), sum(d) / len(d)
        half = 1.96 * math.sqrt(sum((x - m) ** 2 for x in d) / (n - 1)) / math.sqrt(n)
        print(f"{split} {name}: n {n}, {new} − {base} {m:+.2f} [{m - half:+.2f}, {m + half:+.2f}]")
