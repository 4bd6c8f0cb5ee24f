"""Type stubs of the extension module ``lilad._lilad`` (the Rust layer under ``lilad``)."""

from typing import Any, Callable, Sequence

import numpy as np
import numpy.typing as npt

__version__: str

_Array = npt.NDArray[np.float64]
_Progress = Callable[[str, str, int, int, str], object]

def builtin_systems() -> list[str]: ...
def system_json(system: str) -> str: ...
def simulate(
    system: str, x0: Any, steps: int, params: list[tuple[str, float]] | None = None
) -> _Array: ...
def suggest_beta_json(pool: Pool) -> str: ...

class Pool:
    @staticmethod
    def generate(
        system: str,
        tasks: int | None = None,
        pairs_per_task: int | None = None,
        seed: int | None = None,
    ) -> Pool: ...
    @staticmethod
    def from_dir(
        directory: str,
        name: str | None = None,
        shift: list[float] | None = None,
        holdout: int | None = None,
        seed: int = 0,
        pairs_per_task: int | None = None,
        dt: float | None = None,
        allow_offset: bool = False,
    ) -> tuple[Pool, list[str]]: ...
    @staticmethod
    def from_arrays(
        tasks: Sequence[tuple[str, Sequence[tuple[str, Any]]]],
        source: str,
        name: str,
        shift: list[float] | None = None,
        holdout: int | None = None,
        seed: int = 0,
        pairs_per_task: int | None = None,
        dt: float | None = None,
        allow_offset: bool = False,
    ) -> tuple[Pool, list[str]]: ...
    @staticmethod
    def load(path: str) -> Pool: ...
    def save(self, path: str) -> None: ...
    @property
    def system(self) -> str: ...
    @property
    def dim(self) -> int: ...
    @property
    def tasks(self) -> int: ...
    @property
    def pairs_per_task(self) -> int: ...
    @property
    def seed(self) -> int: ...
    @property
    def path(self) -> str | None: ...
    @property
    def states(self) -> _Array: ...
    @property
    def next_states(self) -> _Array: ...
    def recorded_json(self) -> str | None: ...
    def held_out(self) -> list[tuple[str, list[tuple[str, _Array]]]]: ...

class Model:
    @staticmethod
    def load(directory: str, backend: str | None = None) -> tuple[Model, str | None]: ...
    @property
    def method(self) -> str: ...
    @property
    def dim(self) -> int: ...
    @property
    def max_context(self) -> int: ...
    @property
    def path(self) -> str | None: ...
    def info_json(self) -> str: ...
    def adapt(
        self,
        context: Any,
        gamma_mode: str = "bisection",
        recheck: str = "f32",
        reevaluate: bool = False,
    ) -> tuple[Adapted, list[str]]: ...

class Adapted:
    @property
    def context_pairs(self) -> int: ...
    def predict(
        self, x0: Any, steps: int
    ) -> tuple[_Array, _Array | None, _Array | None, _Array | None, str | None, str, int]: ...

def train(
    system: str | None = None,
    pool: Pool | None = None,
    *,
    method: str,
    out: str,
    profile: str = "quick",
    seed: int | None = None,
    beta: float | None = None,
    config: str | None = None,
    resume: bool = False,
    backend: str | None = None,
    pools: str | None = None,
    dynamics_from: str | None = None,
    from_scratch: bool = False,
    progress: _Progress | None = None,
) -> Model: ...
def train_baseline(
    system: str | None = None,
    pool: Pool | None = None,
    *,
    method: str,
    out: str,
    profile: str = "quick",
    backend: str | None = None,
    pools: str | None = None,
    progress: _Progress | None = None,
) -> str: ...
def evaluate_json(
    pool: str | Pool,
    models: list[str],
    stable_linear: bool = False,
    context_pairs: int | None = None,
    gamma_mode: str = "bisection",
    backend: str | None = None,
) -> str: ...
def reproduce_table1(
    *,
    profile: str = "quick",
    systems: list[str] | None = None,
    methods: list[str] | None = None,
    seed: int | None = None,
    seeds: int = 1,
    out: str | None = None,
    force: bool = False,
    skip_stress: bool = False,
    backend: str | None = None,
    jobs: int | None = None,
    progress: _Progress | None = None,
) -> str: ...
