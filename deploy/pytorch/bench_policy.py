#!/usr/bin/env python3
"""The policy network in PyTorch, checked against ours and timed on the same inputs.

    sagenav bench policy --export /tmp/inputs.safetensors      # inputs + candle's outputs
    .cache/torch-venv/bin/python deploy/pytorch/bench_policy.py \
        --checkpoint models/policy/ithor-full --inputs /tmp/inputs.safetensors --json

The network is written here from the paper's formulas as DESIGN.md §6 and
`services/policy/src/{hsge,gafn,model}.rs` read them, the way a PyTorch user would write
it: `F.linear`, `F.layer_norm`, `nn.LSTMCell`'s fused kernel, the three level encoders'
weights stacked once and the relations folded into one product, as ours are. It loads
the checkpoint's own `policy.safetensors` (stored in f16, computed in f32, as ours).

Before timing, it checks that it computes what candle computed on the exported inputs:
every sample alone from the initial state, all of them as one batch, and all of them in
order as one episode with the recurrent state carried. A gap above `--tolerance` is an
error, so the timings are of the same function.

Timed like `sagenav bench policy`'s in-process rows: batches of 1, 16 and 64 (samples
repeated in turn), each call from the previous call's state, for `--seconds` each,
including building the padded tensors from the per-sample inputs, as `Policy::step_batch`
does. Threads: `--threads` (default 1, as candle's one matmul thread).
"""

import argparse
import json
import math
import sys
import time

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

LEVELS, RELATIONS = 3, 3


class Net:
    def __init__(self, weights, config):
        self.c = config
        w = {k: v.float() for k, v in weights.items()}
        self.w = w
        if config["without"]["hsge"] or config["without"]["gafn"]:
            sys.exit("only the full network (no --without hsge/gafn) is written here")
        hid = config["hidden"]
        self.hidden = hid
        lv = [f"hsge.level{i}" for i in range(LEVELS)]
        # [W_in per level | W_res per level], (in, 2·L·hid); the input bias (L·hid).
        self.w_in = torch.cat([w[f"{l}.input.weight"].t() for l in lv] + [w[f"{l}.residual.weight"].t() for l in lv], 1).contiguous()
        self.b_in = torch.cat([w[f"{l}.input.bias"] for l in lv])
        self.depths = []
        for d in range(config["rgcn_layers"]):
            p = [f"{l}.layer{d}" for l in lv]
            weight = torch.stack([torch.cat([w[f"{q}.self.weight"].t()] + [w[f"{q}.rel{r}.weight"].t() for r in range(RELATIONS)], 1) for q in p])
            bias = torch.stack([w[f"{q}.self.bias"] for q in p]).unsqueeze(1)
            norm_w = torch.stack([w[f"{q}.norm.weight"] for q in p]).unsqueeze(1)
            norm_b = torch.stack([w[f"{q}.norm.bias"] for q in p]).unsqueeze(1)
            self.depths.append((weight.contiguous(), bias, norm_w, norm_b))
        self.lstm = []
        for i in range(2):
            p = f"lstm{i}"
            ih = w[f"{p}.weight_ih_l0"]
            cell = torch.nn.LSTMCell(ih.shape[1], ih.shape[0] // 4)
            with torch.no_grad():
                cell.weight_ih.copy_(ih)
                cell.weight_hh.copy_(w[f"{p}.weight_hh_l0"])
                cell.bias_ih.copy_(w[f"{p}.bias_ih_l0"])
                cell.bias_hh.copy_(w[f"{p}.bias_hh_l0"])
            cell.requires_grad_(False)
            self.lstm.append(cell)

    def lin(self, x, name):
        return F.linear(x, self.w[f"{name}.weight"], self.w.get(f"{name}.bias"))

    def initial_state(self, b):
        z = torch.zeros(b, self.c["lstm_dim"])
        return [(z, z), (z, z)]

    def prepare(self, samples):
        """The batch's tensors from the per-sample inputs: F_v, the waypoints, the
        graphs padded to the largest with their row-normalized adjacency and level masks,
        and the memory's features."""
        c = self.c
        b = len(samples)
        n = max(1, max(s["nodes"].shape[0] for s in samples))
        node_dim = samples[0]["waypoint"].shape[0]
        x = np.zeros((b, n, node_dim), np.float32)
        adj = np.zeros((b, n, RELATIONS, n), np.float32)
        mask = np.zeros((LEVELS, b, n, 1), np.float32)
        for s_i, s in enumerate(samples):
            k = s["nodes"].shape[0]
            x[s_i, :k] = s["nodes"]
            mask[s["levels"], s_i, np.arange(k), 0] = 1.0
            e = s["edges"]
            if len(e):
                keep = (e[:, 0] < k) & (e[:, 1] < k) & (e[:, 0] != e[:, 1])
                e = e[keep]
                adj[s_i, e[:, 1], e[:, 2], e[:, 0]] = 1.0
        deg = adj.sum(3, keepdims=True)
        adj = np.divide(adj, deg, out=np.zeros_like(adj), where=deg > 0)
        t = {
            "n": n,
            "x": torch.from_numpy(x).reshape(b * n, node_dim),
            "adj": torch.from_numpy(adj).reshape(b, n, RELATIONS * n),
            "mask": torch.from_numpy(mask),
            "visual": torch.from_numpy(np.stack([s["visual"] for s in samples])),
            "waypoint": torch.from_numpy(np.stack([s["waypoint"] for s in samples])),
        }
        if not c.get("reach", False):
            t["visual"] = t["visual"][:, :, :-1]
        if c.get("last_action", False):
            t["last_action"] = torch.from_numpy(np.stack([s["last_action"] for s in samples]))
        if c.get("ego_map", False):
            t["ego_map"] = torch.from_numpy(np.stack([s["ego_map"] for s in samples]))
        return t

    def hsge(self, t, x_w):
        b, hid, n = x_w.shape[0], self.hidden, t["n"]
        x, adj, mask = t["x"], t["adj"], t["mask"]
        xw = x @ self.w_in  # (B·n, 2·L·hid)
        to_levels = lambda t: t.reshape(b * n, LEVELS, hid).transpose(0, 1)
        h = to_levels(xw[:, : LEVELS * hid] + self.b_in)  # (L, B·n, hid)
        residual = to_levels(xw[:, LEVELS * hid :])
        for weight, bias, norm_w, norm_b in self.depths:
            hw = torch.bmm(h, weight)  # (L, B·n, (1+R)·hid)
            own = hw[:, :, :hid] + bias
            rel = hw[:, :, hid:].reshape(LEVELS, b, n, RELATIONS, hid).permute(1, 3, 2, 0, 4).reshape(b, RELATIONS * n, LEVELS * hid)
            heard = torch.bmm(adj, rel).reshape(b, n, LEVELS, hid).permute(2, 0, 1, 3).reshape(LEVELS, b * n, hid)
            m = own + heard
            h = F.relu(F.layer_norm(m, (hid,), eps=1e-5) * norm_w + norm_b)
        h = (h + residual).reshape(LEVELS, b, n, hid)
        count = mask.sum(2)  # (L, B, 1)
        inv = (count >= 1).float() / count.clamp(min=1.0)
        pools = (h * mask).sum(2) * inv + inv * x_w.unsqueeze(0)  # (L, B, hid)
        pools = pools.transpose(0, 1)  # (B, L, hid)
        e_w = self.lin(F.relu(self.lin(pools.reshape(b, LEVELS * hid), "hsge.mlp1")), "hsge.mlp2")
        tokens = torch.cat([pools, x_w.unsqueeze(1)], 1)
        return e_w, tokens

    def gafn(self, visual, tokens, e_w):
        b = visual.shape[0]
        width = self.c["fusion_width"]
        f_v = self.lin(visual, "gafn.visual")
        e = self.lin(e_w, "gafn.e_w").unsqueeze(1)
        q, k, v = self.lin(f_v, "gafn.q"), self.lin(tokens, "gafn.k"), self.lin(tokens, "gafn.v")
        att = torch.softmax(q @ k.transpose(1, 2) / math.sqrt(width), -1)
        f_a = att @ v
        dot = (f_v * e).sum(-1, keepdim=True)
        norms = f_v.norm(dim=-1, keepdim=True) * e.norm(dim=-1, keepdim=True)
        alignment = dot / (norms + 1e-6)
        gate_in = torch.cat([f_v, f_a, e.expand_as(f_v), alignment], -1)
        raw = torch.sigmoid(self.lin(F.relu(self.lin(gate_in, "gafn.gate1")), "gafn.gate2"))
        gate = raw * (1.0 - self.c["eta"] * torch.sigmoid(self.c["kappa"] * alignment))
        fused = gate * f_v + (1.0 - gate) * f_a
        return self.lin(self.lin(fused, "gafn.squeeze").reshape(b, -1), "gafn.out")

    def step(self, samples, state):
        return self.forward(self.prepare(samples), state)

    def forward(self, t, state):
        x_w = self.lin(t["waypoint"], "hsge.waypoint")
        e_w, tokens = self.hsge(t, x_w)
        parts = [self.gafn(t["visual"], tokens, e_w), e_w]
        if "last_action" in t:
            parts.append(t["last_action"])
        if "ego_map" in t:
            parts.append(F.relu(self.lin(t["ego_map"], "ego_map")))
        x = torch.cat(parts, -1)
        h0, c0 = self.lstm[0](x, state[0])
        h1, c1 = self.lstm[1](h0, state[1])
        return self.lin(h1, "pi"), self.lin(h1, "v"), [(h0, c0), (h1, c1)]


def load_inputs(path):
    t = load_file(path)
    n = sum(1 for k in t if k.startswith("visual."))
    samples = []
    for i in range(n):
        samples.append({k: t[f"{k}.{i}"].numpy() for k in ("visual", "nodes", "levels", "edges", "waypoint", "last_action", "ego_map")})
        samples[-1]["edges"] = samples[-1]["edges"].reshape(-1, 3)
    return samples, {k: t[k] for k in ("single.logits", "single.value", "batch.logits", "sequence.logits")}


def check(net, samples, ref, tolerance):
    gaps = {}
    logits, values = [], []
    for s in samples:
        l, v, _ = net.step([s], net.initial_state(1))
        logits.append(l)
        values.append(v)
    gaps["single.logits"] = (torch.cat(logits) - ref["single.logits"]).abs().max().item()
    gaps["single.value"] = (torch.cat(values) - ref["single.value"]).abs().max().item()
    l, _, _ = net.step(samples, net.initial_state(len(samples)))
    gaps["batch.logits"] = (l - ref["batch.logits"]).abs().max().item()
    state, seq = net.initial_state(1), []
    for s in samples:
        l, _, state = net.step([s], state)
        seq.append(l)
    gaps["sequence.logits"] = (torch.cat(seq) - ref["sequence.logits"]).abs().max().item()
    scale = ref["single.logits"].abs().max().item()
    bad = {k: g for k, g in gaps.items() if not g <= tolerance}
    if bad:
        sys.exit(f"PyTorch and candle disagree beyond {tolerance}: {bad} (logits reach {scale:.3f})")
    return {k: float(f"{g:.3g}") for k, g in gaps.items()}, scale


def pct(v, q):
    v = sorted(v)
    return v[round((len(v) - 1) * q)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default="models/policy/ithor-full")
    ap.add_argument("--inputs", required=True, help="a file written by `sagenav bench policy --export`")
    ap.add_argument("--batches", default="1,16,64")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--tolerance", type=float, default=1e-3)
    ap.add_argument("--compile", action="store_true", help="time the network through torch.compile (checked in eager mode first)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    config = json.load(open(f"{a.checkpoint}/config.json"))["policy"]
    net = Net(load_file(f"{a.checkpoint}/policy.safetensors"), config)
    samples, ref = load_inputs(a.inputs)
    rows = []
    with torch.inference_mode():
        gaps, scale = check(net, samples, ref, a.tolerance)
        if a.compile:
            eager = net.forward
            net.forward = torch.compile(eager, dynamic=False)
            # The compiled network must compute what the checked one does.
            t = net.prepare(samples[:16])
            want, got = eager(t, net.initial_state(16))[0], net.forward(t, net.initial_state(16))[0]
            gap = (want - got).abs().max().item()
            if not gap <= a.tolerance:
                sys.exit(f"torch.compile changed the logits by {gap}")
            gaps["compiled.logits"] = gap
        for b in [int(x) for x in a.batches.split(",")]:
            batch = [samples[i % len(samples)] for i in range(b)]
            prepared = net.prepare(batch)
            # "step": from the per-sample inputs, as `Policy::step_batch` runs; "network":
            # on tensors prepared once, what the network alone costs in PyTorch.
            for what, call in (("step", lambda s: net.step(batch, s)), ("network", lambda s: net.forward(prepared, s))):
                state = net.initial_state(b)
                # Warm-up: three calls, so that torch.compile has specialized on the
                # first state (zeros, h and c one tensor) and on the later ones.
                for _ in range(3):
                    _, _, state = call(state)
                lat = []
                t0 = time.perf_counter()
                while time.perf_counter() - t0 < a.seconds or len(lat) < 5:
                    t = time.perf_counter()
                    _, _, state = call(state)
                    lat.append((time.perf_counter() - t) * 1000.0)
                mean = sum(lat) / len(lat)
                rows.append({"transport": "inproc", "framework": "pytorch", "timed": what, "batch": b, "p50_ms": round(pct(lat, 0.5), 3), "p99_ms": round(pct(lat, 0.99), 3), "steps_per_sec": round(b * 1000.0 / mean)})
    mean_nodes = sum(s["nodes"].shape[0] for s in samples) / len(samples)
    out = {
        "dimensions": {"torch": torch.__version__, "threads": torch.get_num_threads(), "compiled": a.compile, "checkpoint": a.checkpoint, "samples": len(samples), "mean_graph_nodes": round(mean_nodes, 1)},
        "agreement": {"max_abs_gap": gaps, "max_abs_logit": round(scale, 3), "tolerance": a.tolerance},
        "results": rows,
    }
    if a.json:
        print(json.dumps(out))
    else:
        print(f"PyTorch {torch.__version__}, {torch.get_num_threads()} thread(s); agrees with candle within {gaps} (logits up to {scale:.3f})")
        print("| timed | batch | p50 ms | p99 ms | steps/s |\n|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['timed']} | {r['batch']} | {r['p50_ms']} | {r['p99_ms']} | {r['steps_per_sec']} |")


if __name__ == "__main__":
    main()
