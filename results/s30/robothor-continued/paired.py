"""Paired SR and step-SPL differences, session 30's RoboTHOR checkpoint minus session
18's, over the same episodes (successes.csv: per-episode results exported from the
runs' SQLite stores). Run: python3 results/s30/robothor-continued/paired.py"""
import csv, math, os
from collections import defaultdict

rows = defaultdict(dict)
with open(os.path.join(os.path.dirname(__file__), 'successes.csv')) as fh:
    for r in csv.DictReader(fh):
        rows[(r['checkpoint'], r['split'])][r['episode']] = (float(r['success']), float(r['spl']))
for split in ('val500', 'test'):
    a, b = rows[('s18', split)], rows[('s30', split)]
    common = sorted(set(a) & set(b))
    for k, name in ((0, 'SR'), (1, 'SPL')):
        d = [100.0 * (b[e][k] - a[e][k]) for e in common]
        n, m = len(d), sum(d) / len(d)
        half = 1.96 * math.sqrt(sum((x - m) ** 2 for x in d) / (n - 1)) / math.sqrt(n)
        print(f"{split} {name}: n {n}, s30 − s18 {m:+.2f} [{m - half:+.2f}, {m + half:+.2f}]")
