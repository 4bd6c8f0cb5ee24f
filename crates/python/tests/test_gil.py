"""Long calls release the GIL: another Python thread runs while a prediction does."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np

import lilad


def test_another_thread_runs_during_predict(sp_lilad: Path) -> None:
    model = lilad.load(sp_lilad / "model")
    trajectory = lilad.simulate("sp", np.array([0.9, -0.3]), 24)
    adapted = model.adapt(np.hstack([trajectory[:-1], trajectory[1:]]))
    x0 = np.random.default_rng(0).uniform(-1.0, 1.0, (512, 2))

    counter = [0]
    during: list[int] = []
    finished = threading.Event()

    def predict() -> None:
        before = counter[0]
        adapted.predict(x0, 200)
        during.append(counter[0] - before)
        finished.set()

    # No forced switches: the GIL changes hands only where a thread gives it up, so the
    # counter can move between `before` and the line after predict only if predict does.
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1000.0)
    try:
        worker = threading.Thread(target=predict)
        worker.start()
        while not finished.is_set():
            counter[0] += 1
            time.sleep(0)
        worker.join()
    finally:
        sys.setswitchinterval(interval)
    assert during[0] > 0, "no Python bytecode ran while predict held the interpreter"
