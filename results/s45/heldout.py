"""Run from the repository root:
    python3 results/s45/heldout.py CSV [N BASE NEW]
e.g. `results/s45/successes.csv` (N 60, BASE shipped, NEW s45: the defaults) or
`results/s46/successes.csv 100 shipped s46`.

Paired NEW − BASE over val 500, split into the N episodes training's validation chose the
weights on (`stratified_subset(val, N)`: RoboTHOR's strata are its scenes, each scene's
first episodes in list order) and the rest."""
import csv, json, math, sys
from collections import defaultdict

path = sys.argv[1]
n, base, new = (int(sys.argv[2]), sys.argv[3], sys.argv[4]) if len(sys.argv) > 2 else (60, 'shipped', 's45')
eps = [json.loads(l) for l in open('episodes/v1/robothor-val.jsonl')]
scenes = []
for e in eps:
    if e['scene'] not in scenes:
        scenes.append(e['scene'])
g = len(scenes)
sel = set()
for k, s in enumerate(scenes):
    q = n // g + (1 if k < n % g else 0)
    sel |= set([e['id'] for e in eps if e['scene'] == s][:q])
rows = defaultdict(dict)
for r in csv.DictReader(open(path)):
    if r['split'] == 'val':
        rows[r['checkpoint']][r['episode']] = (float(r['success']), float(r['spl']))
for name, keep in ((f'selection {n}', lambda e: e in sel), ('held-out', lambda e: e not in sel)):
    common = sorted(e for e in rows[base] if e in rows[new] and keep(e))
    for k, m in ((0, 'SR'), (1, 'SPL')):
        d = [100 * (rows[new][e][k] - rows[base][e][k]) for e in common]
        mu = sum(d) / len(d)
        h = 1.96 * math.sqrt(sum((x - mu) ** 2 for x in d) / (len(d) - 1) / len(d))
        a = 100 * sum(rows[new][e][k] for e in common) / len(common)
        b = 100 * sum(rows[base][e][k] for e in common) / len(common)
        print(f"{name} {m}: n {len(common)}, {base} {b:.2f}, {new} {a:.2f}, "
              f"{new} − {base} {mu:+.2f} [{mu - h:+.2f}, {mu + h:+.2f}]")
