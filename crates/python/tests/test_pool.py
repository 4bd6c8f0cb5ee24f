"""Pools from Python against `lilad pool --from`, and their files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import lilad
from conftest import SHIFT, recorded_trajectories, run_cli


def test_pool_from_arrays_equals_pool_from_npy_files(recorded_dir: Path, shifted_pool: Path) -> None:
    from_cli = lilad.load_pool(shifted_pool)
    trajectories = recorded_trajectories()
    from_arrays = lilad.pool_from_arrays(trajectories, shift=SHIFT, holdout=1, name="recorded")
    assert from_arrays.system == from_cli.system == "recorded"
    assert (from_arrays.tasks, from_arrays.pairs_per_task, from_arrays.dim) == (
        from_cli.tasks, from_cli.pairs_per_task, from_cli.dim)
    assert np.array_equal(from_arrays.states, from_cli.states)
    assert np.array_equal(from_arrays.next_states, from_cli.next_states)
    header, cli_header = from_arrays.recorded, from_cli.recorded
    assert header is not None and cli_header is not None
    for key in ("task_names", "shift", "sampling_interval"):
        assert header[key] == cli_header[key], key
    held, cli_held = from_arrays.held_out, from_cli.held_out
    assert list(held) == list(cli_held)
    for task in held:
        arrays = list(held[task].values())
        cli_arrays = [cli_held[task][f"{j}.npy"] for j in range(len(arrays))]
        assert all(np.array_equal(a, b) for a, b in zip(arrays, cli_arrays))


def test_pool_from_dir_equals_the_command(recorded_dir: Path, shifted_pool: Path, tmp_path: Path) -> None:
    pool = lilad.pool_from_dir(recorded_dir, shift=SHIFT, holdout=1)
    pool.save(tmp_path / "again.pool")
    assert pool.path == tmp_path / "again.pool"
    assert (tmp_path / "again.pool").read_bytes() == shifted_pool.read_bytes()


def test_generated_pool_equals_lilad_generate(tmp_path: Path) -> None:
    run_cli("generate", "--system", "sp", "--tasks", "4", "--pairs", "16", "--out", tmp_path / "sp.pool")
    pool = lilad.generate_pool("sp", tasks=4, pairs_per_task=16)
    pool.save(tmp_path / "py.pool")
    assert (tmp_path / "py.pool").read_bytes() == (tmp_path / "sp.pool").read_bytes()
    again = lilad.load_pool(tmp_path / "py.pool")
    assert again.states.shape == (4, 16, 2)
    assert np.array_equal(again.states, pool.states)


def test_simulate_equals_lilad_simulate() -> None:
    states = lilad.simulate("sp", [0.5, -0.2], 30)
    assert states.shape == (31, 2) and states.dtype == np.float64
    cli = run_cli("simulate", "--system", "sp", "--x0", "0.5,-0.2", "--steps", "30", "--format", "json")
    import json
    assert np.array_equal(states, np.array(json.loads(cli.stdout)["states"]))


def test_systems_lists_every_builtin() -> None:
    names = [s["name"] for s in lilad.systems()]
    assert names == ["sp", "dp", "mg", "seir", "pde"]
    assert lilad.system("sp")["state_names"] and lilad.suggest_beta(lilad.generate_pool("sp", 3, 40))["tasks"]


def test_offset_data_need_a_shift_or_allow_offset() -> None:
    trajectories = recorded_trajectories()
    with pytest.raises(ValueError, match=r"do not settle near the origin.*shift.*allow_offset"):
        lilad.pool_from_arrays(trajectories, holdout=1)
    with pytest.warns(UserWarning, match="do not settle"):
        lilad.pool_from_arrays(trajectories, holdout=1, allow_offset=True)
