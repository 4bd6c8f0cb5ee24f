#!/usr/bin/env python3
"""PyTorch reference of lilad's certified rollout x_{k+1} = gamma(x_k) G(x_k | C).

The same G and V (train_step.py's model; V with a one-output head and the warp
V = sigma(c tanh(Vraw(x)) - c tanh(Vraw(0))) + eps |x|^2, sigma the smoothed ReLU), the same
certified step as crates/certify/src/gamma.rs: the target t(x) = max(beta (1 - margin) V(x), B)
- 2 r in float64 (r = 8 c eps_f32 the resolution of V, B = 4 r the band), the search for gamma
with H(lo) < 0 <= H(hi) kept at every evaluation, g cast to float32 before it scales G(x), the
step to the origin where G(x) or V is not finite, V at a step's states the previous step's V at
its next states, and the certificate (V(x_{k+1}) <= max(beta V(x_k), B)) checked on the values
the steps computed (lilad's default; --reevaluate evaluates V afresh at every state). The search is
lilad's, ITP's points; the cached form also runs with the paper's bisection, a fixed number of
halvings (form cached-bisection), which finds another point of a bracket as narrow. The forms:

- plain: as a PyTorch user writes it, batched under torch.no_grad(): each query is a full
  forward pass over its context and itself (the context repeated for every query, in batches
  of --query-batch queries); its cost grows linearly with the states past one batch, so it
  rolls out the first --plain-states (256) of a case's states and its rate is theirs;
- cached: the context's keys and values computed once per layer, each query one token
  attending to them and to itself, as lilad's query path does;
- cached-bisection: the cached form with the paper's bisection.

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


def resolution(setup):
    """r = 8 c eps_f32, the absolute resolution of V in float32 (CertifiedModel::resolution)."""
    return 8.0 * setup["warp"]["c"] * 2.0**-23


def targets(setup, v_state):
    """t(x) = max(beta (1 - margin) V(x), B) - 2 r in float64, B = 4 r."""
    r = resolution(setup)
    scaled = setup["beta"] * (1.0 - setup["margin"]) * v_state.double()
    return scaled.clamp_min(4.0 * r) - 2.0 * r


def bisection(models, p, t, setup, form):
    """The paper's search: a fixed number of halvings of [0, 1]; the lower end."""
    torch = models.torch
    lo = torch.zeros(t.shape[0], dtype=torch.float64)
    hi = torch.ones(t.shape[0], dtype=torch.float64)
    v_lo = torch.zeros(t.shape[0], dtype=torch.float32)
    for _ in range(setup["halvings"]):
        mid = 0.5 * (lo + hi)
        v = models.lyapunov(mid.float()[:, None] * p, form)
        below = torch.isfinite(v) & (v.double() < t)
        lo = torch.where(below, mid, lo)
        v_lo = torch.where(below, v, v_lo)
        hi = torch.where(below, hi, mid)
    return lo, v_lo


def itp(models, p, t, v_full, setup, form):
    """lilad's search (gamma.rs, `Itp`): from [0, 1] with V(0) = 0 and V(G(x)) known, the ITP
    points (regula falsi, truncated towards the midpoint, projected), each narrowing the
    bracket by the sign of H; a state leaves when its bracket is within the tolerance, V at its
    lower end is within the tolerance of the target relative to it, or its evaluations are
    spent. Only the states still searching are queried. Returns (gamma, V(gamma G(x)))."""
    torch = models.torch
    tol, n0, kappa = setup["tolerance"], setup["itp_n0"], setup["itp_kappa1"]
    n = t.shape[0]
    lo = torch.zeros(n, dtype=torch.float64)
    hi = torch.ones(n, dtype=torch.float64)
    v_lo = torch.zeros(n, dtype=torch.float64)
    v_hi = v_full.double()
    steps = min(setup["halvings"] + n0, setup["max_iterations"])
    done_after = torch.zeros(n, dtype=torch.int64)
    while True:
        active = ((hi - lo > tol) & (t - v_lo > tol * t) & (done_after < steps)).nonzero()[:, 0]
        if active.numel() == 0:
            return lo, v_lo.float()
        a_lo, a_hi, f_lo = lo[active], hi[active], v_lo[active] - t[active]
        f_hi = torch.where(torch.isfinite(v_hi[active]), v_hi[active] - t[active],
                           torch.full_like(a_lo, float("inf")))
        half = 0.5 * (a_lo + a_hi)
        usable = torch.isfinite(f_hi) & (f_hi > f_lo)
        falsi = torch.where(usable, (a_hi * f_lo - a_lo * f_hi) / (f_lo - f_hi), half)
        sigma = torch.where(half >= falsi, 1.0, -1.0).double()
        width = a_hi - a_lo
        delta = kappa * width * width
        truncated = torch.where(delta <= (half - falsi).abs(), falsi + sigma * delta, half)
        exponent = (steps - done_after[active]).double()
        rho = (0.5 * tol * torch.pow(2.0, exponent) - 0.5 * width).clamp_min(0.0)
        point = torch.where((truncated - half).abs() <= rho, truncated, half - sigma * rho)
        point = torch.where((point > a_lo) & (point < a_hi), point, half)
        v = models.lyapunov(point.float()[:, None] * p[active], form).double()
        below = torch.isfinite(v) & (v < t[active])
        lo[active] = torch.where(below, point, a_lo)
        v_lo[active] = torch.where(below, v, v_lo[active])
        hi[active] = torch.where(below, a_hi, point)
        v_hi[active] = torch.where(below, v_hi[active], v)
        done_after[active] += 1


def certified_step(models, states, v_state, form, search):
    """One certified step of every state, V at them given (None: queried):
    (next states, gamma float64, V at the states, V at the next states)."""
    torch = models.torch
    setup = models.setup
    prediction = models.query(models.g, states, form)
    if v_state is None:
        v_state = models.lyapunov(states, form)
    v_full = models.lyapunov(prediction, form)
    target = targets(setup, v_state)
    finite = torch.isfinite(prediction).all(1) & torch.isfinite(v_state) & torch.isfinite(v_full)
    gamma = torch.ones(states.shape[0], dtype=torch.float64)
    gamma[~finite] = 0.0
    v_next = torch.where(finite, v_full, 0.0)
    todo = (finite & (v_full.double() >= target)).nonzero()[:, 0]
    if todo.numel() > 0:
        p, t = prediction[todo], target[todo]
        if search == "itp":
            gamma[todo], v_next[todo] = itp(models, p, t, v_full[todo], setup, form)
        else:
            gamma[todo], v_next[todo] = bisection(models, p, t, setup, form)
    # Exactly the origin where G(x) or V is not finite (0 * inf would be NaN).
    next_states = torch.where(finite[:, None], prediction * gamma.float()[:, None], 0.0)
    return next_states, gamma, v_state, v_next


def rollout(models, x0, steps, form, search, budget, reevaluate):
    """Certified rollouts of x0 [n, d]: (trajectories [n, k + 1, d], gammas [n, k], k, s)."""
    torch = models.torch
    start = time.perf_counter()
    states, trajectory, gammas, v, values = x0, [x0], [], None, []
    for _ in range(steps):
        states, gamma, v_state, v = certified_step(models, states, v, form, search)
        values += [v_state, v] if not values else [v]
        trajectory.append(states)
        gammas.append(gamma)
        if time.perf_counter() - start > budget:
            break
    trajectories = torch.stack(trajectory, dim=1)
    # The certificate: the decrease checked at every step, on V as the steps computed it, or
    # on V afresh at every state.
    n, k1, d = trajectories.shape
    if reevaluate:
        values = models.lyapunov(trajectories.reshape(n * k1, d), form).reshape(n, k1)
    else:
        values = torch.stack(values, dim=1)
    values = values.double()
    band = 4.0 * resolution(models.setup)
    decrease = values[:, 1:] <= (models.setup["beta"] * values[:, :-1]).clamp_min(band)
    decrease &= torch.isfinite(values).all(1, keepdim=True)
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
        query, search = ("cached", "bisection") if form == "cached-bisection" else (form, "itp")
        with torch.no_grad():
            trajectories, gammas, steps, seconds, held = rollout(
                models, x0, case["steps"], query, search, args.budget, args.reevaluate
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
    parser.add_argument(
        "--forms", default="plain,cached", help="comma-separated: plain, cached, cached-bisection"
    )
    parser.add_argument("--keep", type=int, default=64, help="trajectories returned per case")
    parser.add_argument(
        "--query-batch", type=int, default=256, help="queries per forward pass of the plain form"
    )
    parser.add_argument(
        "--plain-states", type=int, default=256, help="states the plain form rolls out at most"
    )
    parser.add_argument(
        "--reevaluate",
        action="store_true",
        help="the certificate on V afresh at every state (lilad's CertifyConfig::reevaluate)",
    )
    args = parser.parse_args(argv)
    args.sizes = [key.strip() for key in args.sizes.split(",") if key.strip()]
    args.forms = [form.strip() for form in args.forms.split(",") if form.strip()]
    if not args.sizes:
        parser.error("--sizes: name at least one")
    forms = ("plain", "cached", "cached-bisection")
    if any(form not in forms for form in args.forms) or not args.forms:
        parser.error("--forms: choose from plain, cached, cached-bisection")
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
