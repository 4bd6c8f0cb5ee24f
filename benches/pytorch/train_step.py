#!/usr/bin/env python3
"""PyTorch reference of the training step of lilad's in-context transformer G.

The same model as crates/icl-transformer (GPT-2 layout, one token per context prefix, exact
GELU, LayerNorm eps 1e-5, causal mask, linear head, no dropout), the same inputs as
lilad_benches::TrainStepBench (benches/src/lib.rs), MSE loss, backward pass and one Adam step
with burn's defaults (lr 1e-4, betas 0.9/0.999, eps 1e-5). Times the step at each size and
prints JSON on stdout; progress goes to stderr.

    python3 benches/pytorch/train_step.py [--threads 2] [--steps 20] [--warmup 3]
        [--sizes small,paper] [--weights-dir DIR] [--attention math|sdpa]

With --weights-dir, the initial weights of size S are read from DIR/S.json as
`cargo xtask compare-pytorch` writes them (the Rust model's own initial weights), so the
step-0 losses of both implementations can be compared directly. Without it the weights are
drawn here with GPT-2's initialisation from torch's generator (seed 0).
"""

import argparse
import json
import math
import statistics
import sys
import time
import warnings

# Exit code when torch cannot be imported, so a caller can tell it from other failures.
EXIT_NO_TORCH = 3

# Mirrors lilad_benches (benches/src/lib.rs): BATCH, STATE_DIM, LEARNING_RATE, INPUT_SEEDS,
# STEP_SIZES.
BATCH = 32
STATE_DIM = 2
LEARNING_RATE = 1e-4
INPUT_SEEDS = (1, 2)
SIZES = {
    "small": {"d_model": 64, "n_layer": 2, "n_head": 4, "context": 64},
    "paper": {"d_model": 128, "n_layer": 6, "n_head": 4, "context": 128},
}
LAYER_NORM_EPS = 1e-5
INIT_STD = 0.02
# burn's AdamConfig defaults.
ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-5


def import_torch():
    """torch, or exit with EXIT_NO_TORCH and how to install it."""
    warnings.filterwarnings("ignore", message="Failed to initialize NumPy")
    try:
        import torch  # noqa: PLC0415
    except ImportError as err:
        print(
            f"error: cannot import torch ({err}); install it with\n"
            "  python3 -m pip install -r benches/pytorch/requirements.txt",
            file=sys.stderr,
        )
        sys.exit(EXIT_NO_TORCH)
    return torch


def buffer(seed, length):
    """lilad_benches::buffer: deterministic values in [-1, 1), exact in float32."""
    return [
        (((i * 2654435761 + seed * 40503) & 0xFFFFFFFF) >> 8) / (1 << 23) - 1.0
        for i in range(length)
    ]


def build_model(torch, size, output_dim=None):
    """The in-context transformer at `size` (a SIZES entry, with `state_dim` if not 2) with
    `output_dim` outputs (the state's dimension by default)."""
    nn = torch.nn
    functional = torch.nn.functional
    d_model, n_layer, n_head = size["d_model"], size["n_layer"], size["n_head"]
    state_dim = size.get("state_dim", STATE_DIM)
    output_dim = state_dim if output_dim is None else output_dim
    head_dim = d_model // n_head

    class SelfAttention(nn.Module):
        def __init__(self, attention):
            super().__init__()
            self.c_attn = nn.Linear(d_model, 3 * d_model)
            self.c_proj = nn.Linear(d_model, d_model)
            self.attention = attention

        def forward(self, hidden, causal_mask):
            batch, tokens, _ = hidden.shape
            q, k, v = self.c_attn(hidden).split(d_model, dim=2)
            q, k, v = (
                part.view(batch, tokens, n_head, head_dim).transpose(1, 2)
                for part in (q, k, v)
            )
            if self.attention == "sdpa":
                attended = functional.scaled_dot_product_attention(q, k, v, is_causal=True)
            else:
                scores = (q * head_dim**-0.5) @ k.transpose(2, 3) + causal_mask
                attended = torch.softmax(scores, dim=3) @ v
            merged = attended.transpose(1, 2).reshape(batch, tokens, d_model)
            return self.c_proj(merged)

    class Mlp(nn.Module):
        def __init__(self):
            super().__init__()
            self.c_fc = nn.Linear(d_model, 4 * d_model)
            self.c_proj = nn.Linear(4 * d_model, d_model)

        def forward(self, hidden):
            return self.c_proj(functional.gelu(self.c_fc(hidden)))

    class Block(nn.Module):
        def __init__(self, attention):
            super().__init__()
            self.ln_1 = nn.LayerNorm(d_model, eps=LAYER_NORM_EPS)
            self.attn = SelfAttention(attention)
            self.ln_2 = nn.LayerNorm(d_model, eps=LAYER_NORM_EPS)
            self.mlp = Mlp()

        def forward(self, hidden, causal_mask):
            hidden = hidden + self.attn(self.ln_1(hidden), causal_mask)
            return hidden + self.mlp(self.ln_2(hidden))

    class Embedding(nn.Module):
        def __init__(self):
            super().__init__()
            self.wte = nn.Linear(3 * state_dim, d_model)
            self.wpe = nn.Parameter(torch.zeros(size["context"] + 1, d_model))

        def forward(self, x, y):
            # Token j reads the pair before it (zeros for j = 0) and the query x_j.
            batch, pairs, _ = x.shape
            zero_pair = x.new_zeros(batch, 1, 2 * state_dim)
            previous = torch.cat([zero_pair, torch.cat([x, y], dim=2)], dim=1)[:, :pairs]
            return self.wte(torch.cat([previous, x], dim=2)) + self.wpe[:pairs]

    class InContextTransformer(nn.Module):
        def __init__(self, attention):
            super().__init__()
            self.embedding = Embedding()
            self.h = nn.ModuleList(Block(attention) for _ in range(n_layer))
            self.ln_f = nn.LayerNorm(d_model, eps=LAYER_NORM_EPS)
            self.head = nn.Linear(d_model, output_dim)

        def forward(self, x, y):
            pairs = x.shape[1]
            causal_mask = torch.full((pairs, pairs), float("-inf")).triu(1)
            hidden = self.embedding(x, y)
            for block in self.h:
                hidden = block(hidden, causal_mask)
            return self.head(self.ln_f(hidden))

    return InContextTransformer


def gpt2_init(torch, model, n_layer):
    """GPT-2 initialisation, as crates/icl-transformer/src/init.rs draws it (other numbers)."""
    residual_std = INIT_STD / math.sqrt(2 * n_layer)
    with torch.no_grad():
        for name, param in model.named_parameters():
            if ".ln_" in name or name.startswith("ln_f"):
                param.fill_(1.0 if name.endswith("weight") else 0.0)
            elif name.endswith("bias"):
                param.zero_()
            else:
                std = residual_std if name.endswith("c_proj.weight") else INIT_STD
                param.normal_(0.0, std)


def rust_name(torch_name, param):
    """The GPT-2 name of a parameter in the Rust model, and whether its layout is transposed.

    burn's linear layers compute x W + b with W of shape [d_in, d_out] (torch: [d_out, d_in]);
    its LayerNorms call their parameters gamma and beta.
    """
    if ".ln_" in torch_name or torch_name.startswith("ln_f."):
        return torch_name.replace(".weight", ".gamma").replace(".bias", ".beta"), False
    return torch_name, torch_name.endswith(".weight") and param.dim() == 2


def load_weights(torch, model, path):
    """Copies the weights in `path` (written by `cargo xtask compare-pytorch`) into `model`."""
    try:
        with open(path, encoding="utf-8") as file:
            stored = json.load(file)["tensors"]
    except (OSError, ValueError, KeyError) as err:
        raise SystemExit(f"error: {path}: cannot read the weights ({err})") from err
    used = set()
    with torch.no_grad():
        for name, param in model.named_parameters():
            source, transposed = rust_name(name, param)
            if source not in stored:
                raise SystemExit(f"error: {path}: no tensor `{source}` (for `{name}`)")
            entry = stored[source]
            value = torch.tensor(entry["values"], dtype=torch.float32).reshape(entry["shape"])
            value = value.t() if transposed else value
            if value.shape != param.shape:
                raise SystemExit(
                    f"error: {path}: `{source}` has shape {list(entry['shape'])}, "
                    f"the model needs {list(param.shape)}{' transposed' if transposed else ''}"
                )
            param.copy_(value)
            used.add(source)
    unused = sorted(set(stored) - used)
    if unused:
        raise SystemExit(f"error: {path}: tensors the model does not have: {', '.join(unused)}")


def time_size(torch, key, args):
    """Median ms per step, the step-0 loss and the last step's loss at one size."""
    size = SIZES[key]
    model_class = build_model(torch, size)
    torch.manual_seed(0)
    model = model_class(args.attention)
    if args.weights_dir:
        load_weights(torch, model, f"{args.weights_dir}/{key}.json")
    else:
        gpt2_init(torch, model, size["n_layer"])
    model.train()
    shape = (BATCH, size["context"] + 1, size.get("state_dim", STATE_DIM))
    count = math.prod(shape)
    x, y = (torch.tensor(buffer(seed, count), dtype=torch.float32).reshape(shape)
            for seed in INPUT_SEEDS)
    optimizer = torch.optim.Adam(
        model.parameters(), lr=LEARNING_RATE, betas=ADAM_BETAS, eps=ADAM_EPS
    )

    def step():
        optimizer.zero_grad(set_to_none=True)
        loss = (model(x, y) - y).pow(2).mean()
        loss.backward()
        optimizer.step()
        return loss.item()

    loss_step0 = step()
    for _ in range(max(args.warmup - 1, 0)):
        step()
    times = []
    for _ in range(args.steps):
        start = time.perf_counter()
        loss_last = step()
        times.append((time.perf_counter() - start) * 1e3)
    median = statistics.median(times)
    print(f"pytorch {key}: {median:.2f} ms/step (median of {args.steps})", file=sys.stderr)
    return {
        "size": key,
        **size,
        "batch": BATCH,
        "state_dim": size.get("state_dim", STATE_DIM),
        "ms_per_step_median": median,
        "ms_per_step": times,
        "loss_step0": loss_step0,
        "loss_last": loss_last,
    }


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads (2)")
    parser.add_argument("--steps", type=int, default=20, help="timed steps per size (20)")
    parser.add_argument(
        "--warmup", type=int, default=3, help="untimed steps first, step 0 among them (3)"
    )
    parser.add_argument("--sizes", default="small,paper", help="comma-separated: small, paper")
    parser.add_argument("--weights-dir", help="initial weights DIR/<size>.json from Rust")
    parser.add_argument(
        "--custom-sizes",
        help="a JSON file of more sizes: {key: {d_model, n_layer, n_head, context, state_dim}}",
    )
    parser.add_argument(
        "--attention",
        choices=("math", "sdpa"),
        default="math",
        help="math: the same operations as the Rust model; sdpa: "
        "torch's fused scaled_dot_product_attention",
    )
    args = parser.parse_args(argv)
    if args.custom_sizes:
        try:
            with open(args.custom_sizes, encoding="utf-8") as file:
                SIZES.update(json.load(file))
        except (OSError, ValueError) as err:
            parser.error(f"--custom-sizes {args.custom_sizes}: cannot read it ({err})")
    args.sizes = [key.strip() for key in args.sizes.split(",") if key.strip()]
    unknown = [key for key in args.sizes if key not in SIZES]
    if unknown or not args.sizes:
        parser.error(f"--sizes: unknown size(s) {unknown}; choose from {', '.join(SIZES)}")
    if args.threads < 1 or args.steps < 1:
        parser.error("--threads and --steps must be at least 1")
    return args


def main(argv):
    args = parse_args(argv)
    torch = import_torch()
    torch.set_num_threads(args.threads)
    report = {
        "torch_version": torch.__version__,
        "threads": torch.get_num_threads(),
        "steps": args.steps,
        "warmup": args.warmup,
        "attention": args.attention,
        "weights": "rust" if args.weights_dir else "torch-gpt2-init",
        "sizes": [time_size(torch, key, args) for key in args.sizes],
    }
    json.dump(report, sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main(sys.argv[1:])
