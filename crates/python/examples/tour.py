"""The tour of docs/python.md: simulate, pool, train, adapt, predict, certificates, evaluate,
on the spring-pendulum system `sp` and on recorded trajectories.

    python tour.py [WORK_DIR]

Runs on the smoke profile (tiny models, seconds of training); CI runs it and type-checks it
with mypy --strict, so the documentation cannot go stale.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import numpy as np

import lilad


def main(work: Path) -> None:
    pools = Path(os.environ.get("LILAD_TOUR_POOLS", work / "pools"))

    # 1. A system and its ground truth.
    sp = lilad.system("sp")
    print(f"{sp['name']}: {sp['title']}, states {sp['state_names']}, beta {sp['beta']}")
    truth = lilad.simulate("sp", np.array([0.8, -0.2]), steps=40)  # [41, 2]

    # 2. Train LILAD on the system's generated pool (its ICL first, as `lilad train` does).
    model = lilad.train("sp", "lilad", "smoke", out=work / "sp-lilad", pools=pools,
                        show_progress=False)
    print(f"trained {model.method} on {model.info['system']}: {model.path}")

    # 3. Adapt to a context of pairs [N, 2d] from the trajectory, roll out from many states.
    context = np.hstack([truth[:-1], truth[1:]])[:24]
    adapted = model.adapt(context)
    x0 = np.random.default_rng(0).uniform(-1.0, 1.0, size=(64, 2))
    prediction = adapted.predict(x0, steps=50)
    assert prediction.states.shape == (64, 51, 2)
    assert prediction.gamma is not None and prediction.V is not None
    summary = prediction.summary
    assert summary is not None
    print(f"{summary.held} of {summary.held + summary.failed} rollouts certified; "
          f"min gamma {summary.min_gamma:.3f}")
    first = prediction.certificates[0]
    print(f"first rollout: holds={first.holds}, {100 * first.attenuated_fraction:.1f}% attenuated")

    # 4. Recorded trajectories: one list of [T, d] arrays a task, settling at x* = (0.4, -0.25).
    x_star = np.array([0.4, -0.25])
    mean = sp["parameters"]["mean"][0]
    name = sp["parameters"]["names"][0]
    recorded = {
        f"run{i}": [lilad.simulate("sp", np.array(s), 60, {name: mean * f}) + x_star
                    for s in ([1.0, 0.0], [-0.5, 0.8], [0.3, -1.0])]
        for i, f in enumerate([0.8, 0.9, 1.0, 1.1, 1.2])
    }
    pool = lilad.pool_from_arrays(recorded, shift=x_star, holdout=1, name="bench")
    pool.save(work / "bench.pool")
    print(pool, "suggested beta:", lilad.suggest_beta(pool)["beta"])

    # 5. Train ICL on it; predict in the recorded coordinates.
    icl = lilad.train(pool, "icl", "smoke", out=work / "bench-icl", show_progress=False)
    held = next(iter(pool.held_out.values()))
    trajectory = next(iter(held.values())) + x_star
    rollout = icl.adapt(np.hstack([trajectory[:-1], trajectory[1:]])[:16]).predict(trajectory[16], 20)
    print("ICL from the held-out state", trajectory[16], "ends at", rollout.states[0, -1])

    # 6. Train the MAML baseline on it; evaluate ICL, MAML and stable-linear on the held-out
    #    task.
    maml = lilad.train(pool, "maml", "smoke", out=work / "bench-maml", show_progress=False)
    report = lilad.evaluate(pool, [icl, maml], stable_linear=True)
    for row in report["methods"]:
        print(f"{row['method']}: open-loop RMSE {row['open_loop_rmse']['mean']:.4f}, "
              f"diverged {row['diverged']} of {row['trajectories']}")


if __name__ == "__main__":
    if len(sys.argv) > 1:
        main(Path(sys.argv[1]))
    else:
        with tempfile.TemporaryDirectory() as directory:
            main(Path(directory))
