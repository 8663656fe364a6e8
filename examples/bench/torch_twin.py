"""The PyTorch twin of a d2rf training step, for `d2rf bench step --torch PYTHON` only.

Not part of the tool (PyTorch is never a dependency of d2rf): a bench-only environment with
`pip install torch` runs it. It replays the shapes of one recorded d2rf step — the first step's
grid lookups and matrix products in order, from the train manifest's `profile.first_step` — as the
same computation in PyTorch: each run of lookups is one field evaluation (bilinear planes and the
trilinear frame volume through `grid_sample`, features multiplied), its products the decoder
(features → hidden, ReLU; density and auxiliary heads; the colour head on the hidden units and the
direction encoding), every evaluation volume-rendered over its samples and compared with target
colours; then the backward pass and an Adam update of every grid and weight. What it leaves out:
d2rf's other loss terms (scene-flow priors, depth, flow, blend), which the profile puts at a few
per cent of the step. Timed eager and with `torch.compile`.

    python torch_twin.py OPS.json --samples 24 --threads 1 --steps 20
prints one JSON object: seconds per step (median of the timed steps) eager and compiled.
"""
import argparse
import json
import statistics
import sys
import time

import torch
import torch.nn.functional as F


def field_groups(ops):
    """[(points, [grid dims…], channels, [matmul (k, n)…])] in the recorded order."""
    groups = []
    for o in ops:
        if o["op"] == "lookup":
            if not groups or groups[-1][3]:
                groups.append((o["points"], [], o["channels"], []))
            groups[-1][1].append(tuple(o["dims"]))
        elif groups:
            groups[-1][3].append((o["k"], o["n"]))
    return groups


class Twin(torch.nn.Module):
    def __init__(self, groups):
        super().__init__()
        self.grids = torch.nn.ParameterDict()
        self.linears = torch.nn.ModuleDict()
        self.plan = []
        for points, dims, channels, mats in groups:
            key = "_".join("x".join(map(str, d)) for d in dims)
            for d in dims:
                gk = f"{key}__{'x'.join(map(str, d))}"
                if gk not in self.grids:
                    # (1, C, …) for grid_sample: a plane (R0, R1) as (C, R1, R0), a volume as (C, R2, R1, R0).
                    self.grids[gk] = torch.nn.Parameter(torch.empty((1, channels) + tuple(reversed(d))).uniform_(0.9, 1.1))
            for i, (k, n) in enumerate(mats):
                lk = f"{key}__{i}"
                if lk not in self.linears:
                    self.linears[lk] = torch.nn.Linear(k, n)
            self.plan.append((points, key, dims, len(mats)))

    def evaluate(self, points, key, dims, n_mats, coords):
        feat = None
        for d in dims:
            g = self.grids[f"{key}__{'x'.join(map(str, d))}"]
            c = coords[:, : len(d)]
            if len(d) == 2:
                f = F.grid_sample(g, c.view(1, 1, points, 2), align_corners=True)  # (1, C, 1, N)
            else:
                f = F.grid_sample(g, c.view(1, 1, 1, points, 3), align_corners=True)  # (1, C, 1, 1, N)
            f = f.reshape(g.shape[1], points).t()
            feat = f if feat is None else feat * f
        lin = [self.linears[f"{key}__{i}"] for i in range(n_mats)]
        h = torch.relu(lin[0](feat))
        sigma, h2 = None, None
        for layer in lin[1:]:
            k = layer.in_features
            if h2 is None and k == h.shape[1]:
                out = layer(h)
                sigma = out if sigma is None else sigma
            elif h2 is None:
                dirs = coords[:, :1].expand(points, k - h.shape[1])  # the direction encoding's width
                h2 = torch.relu(layer(torch.cat([h, dirs], 1)))
            else:
                rgb = layer(h2)
        return sigma, rgb

    def forward(self, coords, targets, samples):
        loss = 0.0
        for (points, key, dims, n_mats), c, tgt in zip(self.plan, coords, targets):
            sigma, rgb = self.evaluate(points, key, dims, n_mats, c)
            sigma = torch.relu(sigma).view(-1, samples)
            alpha = 1.0 - torch.exp(-sigma * (1.0 / samples))
            trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1] + 1e-10], 1), 1)
            w = alpha * trans
            colour = (w.unsqueeze(-1) * torch.sigmoid(rgb).view(-1, samples, 3)).sum(1)
            loss = loss + ((colour - tgt) ** 2).mean()
        return loss


def time_steps(model, step_fn, coords, targets, samples, warmup, steps):
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    times = []
    for i in range(warmup + steps):
        t = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss = step_fn(coords, targets, samples)
        loss.backward()
        opt.step()
        if i >= warmup:
            times.append(time.perf_counter() - t)
    return statistics.median(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("ops", help="JSON: the recorded first step (a list of ops, or an object with profile.first_step)")
    ap.add_argument("--samples", type=int, required=True)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--no-compile", action="store_true")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    data = json.load(open(a.ops))
    ops = data if isinstance(data, list) else data["profile"]["first_step"]
    groups = field_groups(ops)
    if not groups:
        sys.exit("torch_twin: the recorded step has no grid lookups (a plane-field preset is needed)")
    model = Twin(groups)
    coords = [torch.rand(p, 3) * 2 - 1 for p, _, _, _ in groups]
    targets = [torch.rand(p // a.samples, 3) for p, _, _, _ in groups]
    out = {"threads": a.threads, "torch": torch.__version__, "evaluations": len(groups),
           "points": sum(p for p, _, _, _ in groups),
           "parameters": sum(p.numel() for p in model.parameters())}
    out["eager_s"] = time_steps(model, model.forward, coords, targets, a.samples, 3, a.steps)
    if not a.no_compile:
        compiled = torch.compile(model.forward)
        t = time.perf_counter()
        try:
            out["compiled_s"] = time_steps(model, compiled, coords, targets, a.samples, 3, a.steps)
            out["compile_wall_s"] = time.perf_counter() - t
        except Exception as e:  # inductor needs a C++ compiler; say so instead of failing the bench
            out["compiled_error"] = f"{type(e).__name__}: {e}"[:500]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
