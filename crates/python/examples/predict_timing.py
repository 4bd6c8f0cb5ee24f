"""Times `adapted.predict` against `lilad predict --x0-file` on the same model, context and
initial states, in one run, and checks that the arrays are the same bit for bit.

    python predict_timing.py LILAD_BIN MODEL_DIR [--states 8192] [--steps 100] [--repeat 3]

Each side is timed whole: the command from its start to its exit (loading the model, encoding
the context, the rollouts, writing the .npy arrays), Python from `lilad.load` to the returned
prediction. The best of `--repeat` runs of each is reported.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import lilad


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("lilad_bin")
    parser.add_argument("model")
    parser.add_argument("--states", type=int, default=8192)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp())
    trajectory = lilad.simulate("sp", np.array([0.9, -0.3]), 32)
    context = np.hstack([trajectory[:-1], trajectory[1:]])
    x0 = np.random.default_rng(0).uniform(-1.5, 1.5, size=(args.states, 2))
    np.save(work / "context.npy", context)
    np.save(work / "x0.npy", x0)

    cli_times, py_times = [], []
    for _ in range(args.repeat):
        start = time.perf_counter()
        subprocess.run(
            [args.lilad_bin, "predict", "--model", args.model, "--context", work / "context.npy",
             "--x0-file", work / "x0.npy", "--steps", str(args.steps), "--out", work / "states.npy",
             "--gamma-out", work / "gamma.npy", "--lyapunov-out", work / "v.npy"],
            check=True, capture_output=True)
        cli_times.append(time.perf_counter() - start)

        start = time.perf_counter()
        prediction = lilad.load(args.model).adapt(context).predict(x0, args.steps)
        py_times.append(time.perf_counter() - start)

    same = all(
        a is not None and np.array_equal(np.asarray(a).view(np.uint64), np.load(work / f).view(np.uint64))
        for a, f in [(prediction.states, "states.npy"), (prediction.gamma, "gamma.npy"),
                     (prediction.V, "v.npy")]
    )
    cli, py = min(cli_times), min(py_times)
    print(f"{args.states} states x {args.steps} steps: lilad predict --x0-file {cli:.3f} s, "
          f"Python {py:.3f} s, ratio {py / cli:.3f}; bit-identical: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
