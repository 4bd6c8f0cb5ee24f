"""Shared fixtures: the `lilad` binary the Python results are compared against, and tiny
models (the smoke profile) trained once per session by that binary."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import lilad

# The equilibrium the recorded trajectories settle at, subtracted with --shift.
SHIFT = np.array([0.4, -0.25])


def run_cli(*args: str | os.PathLike[str], cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """`lilad ARGS`, failing the test with its stderr when it fails."""
    command = [os.fspath(lilad_binary()), *(os.fspath(a) for a in args)]
    result = subprocess.run(command, capture_output=True, text=True, cwd=cwd)
    if result.returncode != 0:
        pytest.fail(f"{' '.join(command)} failed ({result.returncode}):\n{result.stderr}")
    return result


def lilad_binary() -> Path:
    """$LILAD_BIN, else `lilad` on the PATH: the command built from the same checkout."""
    given = os.environ.get("LILAD_BIN")
    path = given or shutil.which("lilad")
    if not path or not Path(path).is_file():
        pytest.fail("the tests compare against the `lilad` command: set LILAD_BIN to it")
    return Path(path)


@pytest.fixture(scope="session")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("lilad")


@pytest.fixture(scope="session")
def sp_lilad(work: Path) -> Path:
    """LILAD on sp (smoke), trained by the command; its ICL is in `icl/`. The run directory."""
    out = work / "sp-lilad"
    run_cli("train", "--system", "sp", "--method", "lilad", "--profile", "smoke",
            "--out", out, "--pools", work / "pools", "--quiet")
    return out


def recorded_trajectories() -> dict[str, list[np.ndarray]]:
    """sp's ground truth under five parameter settings, three trajectories each, recorded in
    coordinates where the equilibrium is SHIFT."""
    tasks: dict[str, list[np.ndarray]] = {}
    parameters = lilad.system("sp")["parameters"]
    name, mean = parameters["names"][0], parameters["mean"][0]
    for i, factor in enumerate([0.8, 0.9, 1.0, 1.1, 1.2]):
        params = {name: mean * factor}
        tasks[f"task{i}"] = [
            lilad.simulate("sp", np.array(x0), 60, params) + SHIFT
            for x0 in ([1.0, 0.0], [-0.5, 0.8], [0.3, -1.0])
        ]
    return tasks


@pytest.fixture(scope="session")
def recorded_dir(work: Path) -> Path:
    """The recorded trajectories as `DIR/<task>/<trajectory>.npy`."""
    root = work / "recorded"
    for task, trajectories in recorded_trajectories().items():
        (root / task).mkdir(parents=True)
        for j, states in enumerate(trajectories):
            np.save(root / task / f"{j}.npy", states)
    return root


@pytest.fixture(scope="session")
def shifted_pool(work: Path, recorded_dir: Path) -> Path:
    """`lilad pool --from` on the recorded trajectories with their --shift, one task held out."""
    path = work / "recorded.pool"
    run_cli("pool", "--from", recorded_dir, "--out", path, "--holdout", "1",
            "--shift", ",".join(repr(float(v)) for v in SHIFT))
    return path


@pytest.fixture(scope="session")
def shifted_lilad(work: Path, shifted_pool: Path) -> Path:
    """LILAD trained by the command on the shifted pool; its ICL is in `icl/`."""
    out = work / "recorded-lilad"
    run_cli("train", "--pool", shifted_pool, "--method", "lilad", "--profile", "smoke",
            "--out", out, "--quiet")
    return out
