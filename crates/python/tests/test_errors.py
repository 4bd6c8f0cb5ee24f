"""Bad input raises the named exception with a message naming the argument, row and column."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import lilad
from conftest import recorded_trajectories


@pytest.fixture(scope="module")
def model(sp_lilad: Path) -> lilad.Model:
    return lilad.load(sp_lilad / "model")


def test_context_of_the_wrong_width(model: lilad.Model) -> None:
    with pytest.raises(ValueError, match=r"^context: rows of 3 columns, expected 4"):
        model.adapt(np.zeros((5, 3)))


def test_context_with_a_nan_names_row_and_column(model: lilad.Model) -> None:
    context = np.ones((6, 4)) * 0.1
    context[3, 2] = np.nan
    with pytest.raises(ValueError, match=r"^context: row 3 \(0-based\), column 2 \(0-based\) is NaN"):
        model.adapt(context)


def test_three_dimensional_context(model: lilad.Model) -> None:
    with pytest.raises(ValueError, match=r"^context: holds a 3-dimensional array of shape \(2, 3, 4\)"):
        model.adapt(np.zeros((2, 3, 4)))


def test_empty_context(model: lilad.Model) -> None:
    with pytest.raises(ValueError, match=r"^context: the array of shape \(0, 4\) is empty"):
        model.adapt(np.zeros((0, 4)))


def test_integer_context_is_a_type_error(model: lilad.Model) -> None:
    with pytest.raises(TypeError, match=r"^context: holds elements of type <i8 \(int64\); lilad reads float32 or float64"):
        model.adapt(np.zeros((4, 4), dtype=np.int64))


def test_initial_states_of_the_wrong_width(model: lilad.Model) -> None:
    adapted = model.adapt(np.full((4, 4), 0.1))
    with pytest.raises(ValueError, match=r"^x0: an array of shape \(3, 3\), but the model takes one state \[2\]"):
        adapted.predict(np.zeros((3, 3)), 5)
    with pytest.raises(ValueError, match=r"^x0: row 1 \(0-based\), column 0 \(0-based\) is inf"):
        adapted.predict(np.array([[0.0, 0.0], [np.inf, 0.0]]), 5)


def test_initial_states_beyond_float32_are_refused_before_any_work(model: lilad.Model) -> None:
    """Finite in float64, infinite once in the model's float32 coordinates: the command's
    check, with the limit."""
    adapted = model.adapt(np.full((4, 4), 0.1))
    with pytest.raises(
        ValueError,
        match=r"^x0: row 1, column 0 \(0-based; x0\[1, 0\]\): 1e39 is beyond the model's float32 "
        r"range once divided by its state scale \([^)]*\): \|x\| must stay below about .*; drop the "
        r"state or bring it within that range$",
    ):
        adapted.predict(np.array([[0.0, 0.0], [1e39, 0.0]]), 5)
    with pytest.raises(ValueError, match=r"^x0: value 1 \(0-based\): -1e39 is beyond"):
        adapted.predict(np.array([0.0, -1e39]), 5)


def test_a_missing_model_directory(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no such directory"):
        lilad.load(tmp_path / "nothing")


def test_a_directory_that_is_not_a_model(tmp_path: Path) -> None:
    with pytest.raises((ValueError, FileNotFoundError), match=str(tmp_path)):
        lilad.load(tmp_path)


def test_a_trajectory_with_a_nan_names_task_and_trajectory() -> None:
    trajectories = recorded_trajectories()
    trajectories["task2"][1] = trajectories["task2"][1].copy()
    trajectories["task2"][1][7, 1] = np.nan
    with pytest.raises(ValueError, match=r"^trajectories\[2\]\[1\]: row 7 \(0-based\), column 1 \(0-based\) is NaN"):
        lilad.pool_from_arrays(trajectories, shift=[0.4, -0.25], holdout=1)


def test_a_trajectory_of_one_row() -> None:
    with pytest.raises(ValueError, match=r"^trajectories\[0\]\[0\]: 1 row\(s\); a trajectory needs at least 2 rows"):
        lilad.pool_from_arrays([[np.zeros((1, 2))], [np.zeros((4, 2))]])


def test_unknown_system_and_method(tmp_path: Path) -> None:
    with pytest.raises((ValueError, FileNotFoundError), match="nosuch"):
        lilad.simulate("nosuch", [0.0, 0.0], 3)
    with pytest.raises(ValueError, match="^method: unknown method `nosuch`: expected icl, lilad, maml or cvar"):
        lilad.train("sp", "nosuch", "smoke", out=tmp_path)  # type: ignore[call-overload]
    with pytest.raises(ValueError, match="^seed, resume: apply to icl and lilad; MAML trains"):
        lilad.train("sp", "maml", "smoke", out=tmp_path, seed=3, resume=True)  # type: ignore[call-overload]
    with pytest.raises(ValueError, match="^x0 needs 2 values for system `sp`, got 3"):
        lilad.simulate("sp", [0.0, 0.0, 0.0], 3)
