"""`adapted.predict` against `lilad predict`: the same arrays bit for bit, for ICL and LILAD,
one state and a batch, with and without a shift."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import lilad
from conftest import SHIFT, run_cli

STEPS = 12


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal shape and equal bits (NaN included)."""
    a64, b64 = np.ascontiguousarray(a, np.float64), np.ascontiguousarray(b, np.float64)
    return a64.shape == b64.shape and bool(np.array_equal(a64.view(np.uint64), b64.view(np.uint64)))


def context_and_states(shifted: bool) -> tuple[np.ndarray, np.ndarray]:
    """A context of sp pairs `[24, 4]` and initial states `[5, 2]`, in recorded coordinates
    for a shifted model."""
    trajectory = lilad.simulate("sp", np.array([0.9, -0.3]), 24)
    offset = SHIFT if shifted else np.zeros(2)
    context = np.hstack([trajectory[:-1] + offset, trajectory[1:] + offset])
    x0 = np.array([[0.5, 0.1], [-0.7, 0.4], [0.05, -0.02], [1.2, -0.9], [0.0, 0.3]]) + offset
    return context, x0


def models(sp_lilad: Path, shifted_lilad: Path) -> dict[str, tuple[Path, bool]]:
    return {
        "icl": (sp_lilad / "icl" / "model", False),
        "lilad": (sp_lilad / "model", False),
        "icl-shifted": (shifted_lilad / "icl" / "model", True),
        "lilad-shifted": (shifted_lilad / "model", True),
    }


@pytest.mark.parametrize("which", ["icl", "lilad", "icl-shifted", "lilad-shifted"])
def test_batch_equals_x0_file(which: str, sp_lilad: Path, shifted_lilad: Path, tmp_path: Path) -> None:
    model_dir, shifted = models(sp_lilad, shifted_lilad)[which]
    context, x0 = context_and_states(shifted)
    np.save(tmp_path / "context.npy", context)
    np.save(tmp_path / "x0.npy", x0)
    certified = which.startswith("lilad")
    extra: list[str | Path] = (
        ["--gamma-out", tmp_path / "gamma.npy", "--lyapunov-out", tmp_path / "v.npy"] if certified else []
    )
    summary = json.loads(run_cli(
        "predict", "--model", model_dir, "--context", tmp_path / "context.npy",
        "--x0-file", tmp_path / "x0.npy", "--steps", str(STEPS), "--out", tmp_path / "states.npy",
        *extra,
    ).stdout)

    model = lilad.load(model_dir)
    assert (model.shift is not None) == shifted
    prediction = model.adapt(context).predict(x0, STEPS)
    assert prediction.states.shape == (5, STEPS + 1, 2)
    assert same_bits(prediction.states, np.load(tmp_path / "states.npy"))
    assert prediction.context_pairs == summary["context_pairs"]
    if certified:
        assert prediction.gamma is not None and prediction.V is not None
        assert same_bits(prediction.gamma, np.load(tmp_path / "gamma.npy"))
        assert same_bits(prediction.V, np.load(tmp_path / "v.npy"))
        # V afresh at every state: the same bits as the values the steps computed.
        run_cli(
            "predict", "--model", model_dir, "--context", tmp_path / "context.npy",
            "--x0-file", tmp_path / "x0.npy", "--steps", str(STEPS), "--out", tmp_path / "fresh.npy",
            "--lyapunov-out", tmp_path / "v-fresh.npy", "--reevaluate",
        )
        assert same_bits(prediction.V, np.load(tmp_path / "v-fresh.npy"))
        fresh = model.adapt(context, reevaluate=True).predict(x0, STEPS)
        assert same_bits(fresh.states, prediction.states) and same_bits(fresh.V, prediction.V)
        assert fresh.certificates == prediction.certificates
        assert len(prediction.certificates) == 5
        summary_py = prediction.summary
        assert summary_py is not None
        # The command's JSON leaves out `recheck` without recheck="f64".
        assert dataclasses.asdict(summary_py) == {"recheck": None, **summary["certificates"]}
    else:
        assert prediction.gamma is None and prediction.V is None and prediction.summary is None
        assert summary["certificates"] is None
    assert dataclasses.asdict(prediction.divergence) == summary["divergence"]


@pytest.mark.parametrize("which", ["icl", "lilad", "icl-shifted", "lilad-shifted"])
def test_one_state_equals_x0(which: str, sp_lilad: Path, shifted_lilad: Path, tmp_path: Path) -> None:
    model_dir, shifted = models(sp_lilad, shifted_lilad)[which]
    context, x0 = context_and_states(shifted)
    np.save(tmp_path / "context.npy", context)
    state = x0[1]
    cli = json.loads(run_cli(
        "predict", "--model", model_dir, "--context", tmp_path / "context.npy",
        "--x0", ",".join(repr(float(v)) for v in state), "--steps", str(STEPS), "--format", "json",
    ).stdout)

    # float32 and Fortran order in: the same values the command reads.
    prediction = lilad.load(model_dir).adapt(np.asfortranarray(context)).predict(state, STEPS)
    assert prediction.states.shape == (1, STEPS + 1, 2)
    assert same_bits(prediction.states[0], np.array(cli["states"]))
    if which.startswith("lilad"):
        assert prediction.gamma is not None and prediction.V is not None
        assert same_bits(prediction.gamma[0], np.array(cli["gamma"]))
        # JSON holds V as the shortest decimal of each f32.
        assert np.array_equal(prediction.V[0].astype(np.float32), np.array(cli["lyapunov"], np.float32))
        certificate = prediction.certificates[0]
        for key, value in cli["certificate"].items():
            assert getattr(certificate, key) == value, key
    else:
        assert cli["certificate"] is None and prediction.certificates == []


def test_float32_and_strided_inputs_are_the_values_they_hold(sp_lilad: Path) -> None:
    context, x0 = context_and_states(False)
    model = lilad.load(sp_lilad / "model")
    context32, x032 = context.astype(np.float32), x0.astype(np.float32)
    reference = model.adapt(context32.astype(np.float64)).predict(x032.astype(np.float64), STEPS)
    strided = np.zeros((5, 4), np.float32)
    strided[:, ::2] = x032
    prediction = model.adapt(context32).predict(strided[:, ::2], STEPS)
    assert same_bits(prediction.states, reference.states)
    assert prediction.states.flags.writeable and prediction.states.dtype == np.float64

