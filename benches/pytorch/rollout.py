#!/usr/bin/env python3
"""PyTorch reference of lilad's certified rollout x_{k+1} = gamma(x_k) G(x_k | C).

The same G and V (train_step.py's model; V with a one-output head and the warp
V = sigma(c tanh(Vraw(x)) - c tanh(Vraw(0))) + eps |x|^2, sigma the smoothed ReLU), the same
bisection as crates/certify/src/gamma.rs (the same test V(g G(x)) < beta (1 - margin) V(x) in
float64, the same number of halvings, g cast to float32 before it scales G(x)), and V evaluated
afresh at every state of the finished trajectories for the certificate. Two forms:

- plain: as a PyTorch user writes it, batched under torch.no_grad(): each query is a full
  forward pass over its context and itself (the context repeated for every query, in batches
  of --query-batch queries); its cost grows linearly with the states past one batch, so it
  rolls out the first --plain-states (256) of a case's states and its rate is theirs;
- cached: the context's keys and values computed once per layer, each query one token
  attending to them and to itself, as lilad's query path does.

    python3 benches/pytorch/rollout.py --weights-dir DIR [--threads 2] [--budget 20]

DIR holds, per size S, S-dynamics.json and S-lyapunov.json (the weights, as train_step.py
reads them) and S-rollout.json (the context, the initial states of each case, beta and the
bisection's settings), as `cargo xtask compare-pytorch --rollouts` writes them. A case stops
after the step during which its time passed --budget seconds; the steps it did are reported.
JSON on stdout: per size, case and form the seconds, the steps done and the first --keep
trajectories and gammas for the agreement check. Progress goes to stderr.
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import train_step  # noqa: E402


def read_json(path):
    try:
        with open(path, encoding="utf-8") as file:
            return json.load(file)
    except (OSError, ValueError) as err:
        raise SystemExit(f"error: {path}: cannot read it ({err})") from err


class Models:
    """G and V of one size, the context, and both forms of a query."""

    def __init__(self, torch, key, weights_dir, query_batch):
        self.torch = torch
        setup = read_json(f"{weights_dir}/{key}-rollout.json")
        self.setup = setup
        self.dim = setup["state_dim"]
        size = {**setup["model"], "state_dim": self.dim}
        self.g = train_step.build_model(torch, size)("math")
        train_step.load_weights(torch, self.g, f"{weights_dir}/{key}-dynamics.json")
        self.v = train_step.build_model(torch, size, output_dim=1)("math")
        train_step.load_weights(torch, self.v, f"{weights_dir}/{key}-lyapunov.json")
        self.g.eval()
        self.v.eval()
        pairs = setup["pairs"]
        self.cx = torch.tensor(setup["context_x"], dtype=torch.float32).reshape(pairs, self.dim)
        self.cy = torch.tensor(setup["context_y"], dtype=torch.float32).reshape(pairs, self.dim)
        self.query_batch = query_batch
        self.size = size
        self.caches = {id(m): self.encode(m) for m in (self.g, self.v)}
        zero = torch.zeros(1, self.dim)
        self.origin = {
            form: self.squash(self.query(self.v, zero, form)[0, 0]) for form in ("plain", "cached")
        }

    def squash(self, raw):
        return self.setup["warp"]["c"] * self.torch.tanh(raw)

    # The plain form: every query a sequence of its context's tokens and its own.
    def plain(self, model, queries):
        torch = self.torch
        pairs = self.cx.shape[0]
        out = []
        for chunk in queries.split(self.query_batch):
            n = chunk.shape[0]
            x = torch.cat([self.cx.expand(n, pairs, self.dim), chunk[:, None, :]], dim=1)
            y = torch.cat([self.cy.expand(n, pairs, self.dim), torch.zeros(n, 1, self.dim)], dim=1)
            out.append(model(x, y)[:, -1, :])
        return torch.cat(out)

    # The cached form: the context's keys and values once per layer.
    def encode(self, model):
        torch = self.torch
        d_model, n_head = self.size["d_model"], self.size["n_head"]
        head_dim = d_model // n_head
        pairs = self.cx.shape[0]
        hidden = model.embedding(self.cx[None], self.cy[None])
        mask = torch.full((pairs, pairs), float("-inf")).triu(1)
        layers = []
        for block in model.h:
            _, k, v = block.attn.c_attn(block.ln_1(hidden)).split(d_model, dim=2)
            layers.append(
                tuple(part[0].view(pairs, n_head, head_dim).transpose(0, 1) for part in (k, v))
            )
            hidden = block(hidden, mask)
        previous = torch.cat([self.cx[-1], self.cy[-1]])
        return layers, previous

    def cached(self, model, queries):
        torch = self.torch
        d_model, n_head = self.size["d_model"], self.size["n_head"]
        head_dim = d_model // n_head
        layers, previous = self.caches[id(model)]
        n = queries.shape[0]
        pairs = self.cx.shape[0]
        tokens = torch.cat([previous.expand(n, 2 * self.dim), queries], dim=1)
        hidden = model.embedding.wte(tokens) + model.embedding.wpe[pairs]
        for block, (keys, values) in zip(model.h, layers):
            q, k, v = block.attn.c_attn(block.ln_1(hidden)).split(d_model, dim=1)
            q, k, v = (part.view(n, n_head, head_dim) for part in (q, k, v))
            q = q * head_dim**-0.5
            scores = torch.cat(
                [torch.einsum("nhd,hpd->nhp", q, keys), (q * k).sum(2, keepdim=True)], dim=2
            )
            weights = torch.softmax(scores, dim=2)
            attended = torch.einsum("nhp,hpd->nhd", weights[:, :, :pairs], values)
            attended = attended + weights[:, :, pairs:] * v
            hidden = hidden + block.attn.c_proj(attended.reshape(n, d_model))
            hidden = hidden + block.mlp(block.ln_2(hidden))
        return model.head(model.ln_f(hidden))

    def query(self, model, queries, form):
        return self.plain(model, queries) if form == "plain" else self.cached(model, queries)

    def lyapunov(self, states, form):
        """V(x | C) of states [n, d], float32 [n]."""
        torch = self.torch
        warp = self.setup["warp"]
        origin = self.origin[form]
        squashed = self.squash(self.query(self.v, states, form)[:, 0])
        squashed = torch.where(states.abs().sum(1) == 0, origin, squashed)
        positive = (squashed - origin).clamp_min(0.0)
        delta = warp["delta"]
        network = torch.where(
            positive < delta, positive * positive / (2.0 * delta), positive - delta / 2.0
        )
        return network + (states * states).sum(1) * warp["eps"]


def certified_step(models, states, form):
    """One certified step of every state: (next states, gamma float64)."""
    torch = models.torch
    setup = models.setup
    prediction = models.query(models.g, states, form)
    v_state = models.lyapunov(states, form)
    v_full = models.lyapunov(prediction, form)
    target = setup["beta"] * (1.0 - setup["margin"]) * v_state.double()
    finite = torch.isfinite(prediction).all(1) & torch.isfinite(v_state) & torch.isfinite(v_full)
    to_origin = ~finite | (v_state <= 0)
    gamma = torch.ones(states.shape[0], dtype=torch.float64)
    gamma[to_origin] = 0.0
    todo = (~to_origin & (v_full.double() >= target)).nonzero()[:, 0]
    if todo.numel() > 0:
        lo = torch.zeros(todo.numel(), dtype=torch.float64)
        hi = torch.ones(todo.numel(), dtype=torch.float64)
        p, t = prediction[todo], target[todo]
        for _ in range(setup["halvings"]):
            mid = 0.5 * (lo + hi)
            v = models.lyapunov(mid.float()[:, None] * p, form)
            below = torch.isfinite(v) & (v.double() < t)
            lo = torch.where(below, mid, lo)
            hi = torch.where(below, hi, mid)
        gamma[todo] = lo
    return prediction * gamma.float()[:, None], gamma


def rollout(models, x0, steps, form, budget):
    """Certified rollouts of x0 [n, d]: (trajectories [n, k + 1, d], gammas [n, k], k, s)."""
    torch = models.torch
    start = time.perf_counter()
    states, trajectory, gammas = x0, [x0], []
    for _ in range(steps):
        states, gamma = certified_step(models, states, form)
        trajectory.append(states)
        gammas.append(gamma)
        if time.perf_counter() - start > budget:
            break
    trajectories = torch.stack(trajectory, dim=1)
    # The certificate: V afresh at every state, the decrease checked at every step.
    n, k1, d = trajectories.shape
    values = models.lyapunov(trajectories.reshape(n * k1, d), form).reshape(n, k1).double()
    resolution = 8.0 * models.setup["warp"]["c"] * 2.0**-23
    decrease = values[:, 1:] <= models.setup["beta"] * values[:, :-1] + resolution
    held = int(decrease.all(1).sum())
    seconds = time.perf_counter() - start
    return trajectories, torch.stack(gammas, dim=1), k1 - 1, seconds, held


def run_case(torch, models, case, args):
    n = case["states"]
    all_x0 = torch.tensor(case["x0"], dtype=torch.float32).reshape(n, models.dim)
    out = {"states": n, "forms": {}}
    for form in args.forms:
        # The plain form's cost is linear in the states past one query batch: its rate is
        # measured on the first --plain-states of them.
        x0 = all_x0[: args.plain_states] if form == "plain" else all_x0
        n = x0.shape[0]
        with torch.no_grad():
            trajectories, gammas, steps, seconds, held = rollout(
                models, x0, case["steps"], form, args.budget
            )
        rate = n * steps / seconds
        print(
            f"pytorch {form}: {n} states x {steps} steps in {seconds:.2f} s "
            f"({rate:.0f} state-steps/s)",
            file=sys.stderr,
        )
        keep = min(n, args.keep)
        out["forms"][form] = {
            "states_run": n,
            "steps": steps,
            "seconds": seconds,
            "held": held,
            "trajectories": trajectories[:keep].reshape(-1).tolist(),
            "gamma": gammas[:keep].reshape(-1).tolist(),
        }
    return out


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--weights-dir", required=True, help="written by compare-pytorch")
    parser.add_argument(
        "--sizes", default="small,paper", help="comma-separated keys of DIR/<key>-rollout.json"
    )
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (2)")
    parser.add_argument("--budget", type=float, default=20.0, help="seconds a case may take")
    parser.add_argument("--forms", default="plain,cached", help="comma-separated: plain, cached")
    parser.add_argument("--keep", type=int, default=64, help="trajectories returned per case")
    parser.add_argument(
        "--query-batch", type=int, default=256, help="queries per forward pass of the plain form"
    )
    parser.add_argument(
        "--plain-states", type=int, default=256, help="states the plain form rolls out at most"
    )
    args = parser.parse_args(argv)
    args.sizes = [key.strip() for key in args.sizes.split(",") if key.strip()]
    args.forms = [form.strip() for form in args.forms.split(",") if form.strip()]
    if not args.sizes:
        parser.error("--sizes: name at least one")
    if any(form not in ("plain", "cached") for form in args.forms) or not args.forms:
        parser.error("--forms: choose from plain, cached")
    if min(args.threads, args.keep, args.query_batch, args.plain_states) < 1 or args.budget <= 0:
        parser.error("--threads, --keep, --query-batch, --plain-states at least 1, --budget above 0")
    return args


def main(argv):
    args = parse_args(argv)
    torch = train_step.import_torch()
    torch.set_num_threads(args.threads)
    sizes = []
    for key in args.sizes:
        with torch.no_grad():
            models = Models(torch, key, args.weights_dir, args.query_batch)
        cases = [run_case(torch, models, case, args) for case in models.setup["cases"]]
        sizes.append({"size": key, "cases": cases})
    report = {
        "torch_version": torch.__version__,
        "threads": torch.get_num_threads(),
        "budget_seconds": args.budget,
        "query_batch": args.query_batch,
        "sizes": sizes,
    }
    json.dump(report, sys.stdout)
    print()


if __name__ == "__main__":
    main(sys.argv[1:])
