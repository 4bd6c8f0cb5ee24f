"""The tour of docs/python.md runs, and type-checks under mypy --strict against the stubs."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

TOUR = Path(__file__).resolve().parents[1] / "examples" / "tour.py"


def test_tour_runs(work: Path, tmp_path: Path) -> None:
    env = dict(os.environ, LILAD_TOUR_POOLS=os.fspath(work / "pools"))
    result = subprocess.run([sys.executable, os.fspath(TOUR), os.fspath(tmp_path)],
                            capture_output=True, text=True, env=env)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "certified" in result.stdout


def test_tour_type_checks() -> None:
    result = subprocess.run([sys.executable, "-m", "mypy", "--strict", os.fspath(TOUR)],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
