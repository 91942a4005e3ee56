"""Run from the repository root: python3 results/s45/heldout.py results/s45/successes.csv

Paired s45 − shipped over val 500 without the 60 episodes training's validation chose the weights on
(stratified_subset(val, 60): RoboTHOR's strata are its scenes; each scene's first episodes in list order)."""
import csv, json, math, sys
from collections import defaultdict
eps = [json.loads(l) for l in open('episodes/v1/robothor-val.jsonl')]
scenes = []
for e in eps:
    if e['scene'] not in scenes: scenes.append(e['scene'])
g, n = len(scenes), 60
sel = set()
for k, s in enumerate(scenes):
    q = n // g + (1 if k < n % g else 0)
    sel |= set([e['id'] for e in eps if e['scene'] == s][:q])
rows = defaultdict(dict)
for r in csv.DictReader(open(sys.argv[1])):
    if r['split'] == 'val':
        rows[r['checkpoint']][r['episode']] = (float(r['success']), float(r['spl']))
for name, keep in (('selection 60', lambda e: e in sel), ('held-out', lambda e: e not in sel)):
    common = sorted(e for e in rows['shipped'] if e in rows['s45'] and keep(e))
    for k, m in ((0, 'SR'), (1, 'SPL')):
        d = [100 * (rows['s45'][e][k] - rows['shipped'][e][k]) for e in common]
        mu = sum(d) / len(d); h = 1.96 * math.sqrt(sum((x - mu) ** 2 for x in d) / (len(d) - 1) / len(d))
        a = 100 * sum(rows['s45'][e][k] for e in common) / len(common)
        print(f"{name} {m}: n {len(common)}, s45 {a:.2f}, s45 − shipped {mu:+.2f} [{mu - h:+.2f}, {mu + h:+.2f}]")
