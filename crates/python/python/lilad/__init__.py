"""lilad from Python: numpy in, numpy out, the same numbers as the ``lilad`` command.

In-context learned dynamics models ``G(x | C)`` with a learned Lyapunov function
``V(x | C)`` and certified rollouts. Each call is a thin layer over the library the ``lilad``
command runs, so the same inputs give the same arrays bit for bit:

=====================================  ==============================================
Python                                 command line
=====================================  ==============================================
``lilad.systems()``                    ``lilad systems --json``
``lilad.simulate(system, x0, steps)``  ``lilad simulate``
``lilad.generate_pool(system)``        ``lilad generate``
``lilad.pool_from_arrays(...)``        ``lilad pool --from DIR`` (arrays as the files)
``lilad.pool_from_dir(dir)``           ``lilad pool --from DIR``
``lilad.load_pool(path)``, ``save``    pool files
``lilad.suggest_beta(pool)``           ``lilad beta --json``
``lilad.train(...)``                   ``lilad train`` (icl, lilad)
``lilad.load(dir)``                    ``lilad predict --model DIR``
``model.adapt(context)``               ``lilad predict --context FILE``
``adapted.predict(x0, steps)``         ``lilad predict --x0 / --x0-file``
``lilad.evaluate(pool, models)``       ``lilad evaluate`` (``evaluation.json``)
``lilad.reproduce_table1(...)``        ``lilad reproduce-table1`` (``table1.json``)
=====================================  ==============================================

Arrays are taken as float32 or float64 in any memory order; arrays returned are owned
float64 arrays. Bad input raises ``ValueError`` (``FileNotFoundError`` for a missing file,
``TypeError`` for a wrong element type) with the command line's message, naming the
argument, the row and the column. Long calls release the GIL; ``train`` stops cleanly on
Ctrl-C, leaving its run directory to resume with ``resume=True``.
"""

from __future__ import annotations

import json
import os
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import (
    Any,
    Callable,
    Iterator,
    Literal,
    Mapping,
    NamedTuple,
    Sequence,
    Union,
    overload,
)

import numpy as np
import numpy.typing as npt

from . import _lilad

__all__ = [
    "Adapted",
    "Baseline",
    "Certificate",
    "CertificateSummary",
    "DivergenceSummary",
    "Model",
    "Pool",
    "Prediction",
    "Progress",
    "evaluate",
    "generate_pool",
    "load",
    "load_pool",
    "pool_from_arrays",
    "pool_from_dir",
    "reproduce_table1",
    "simulate",
    "suggest_beta",
    "system",
    "systems",
    "train",
]

__version__: str = _lilad.__version__

PathLike = Union[str, "os.PathLike[str]"]
"""A file or directory."""

ArrayLike = npt.ArrayLike
"""An array: a numpy array of float32 or float64 (other sequences are converted to
float64)."""


def _array(value: ArrayLike) -> Any:
    """``value`` as the extension takes it: numpy arrays as they are (their dtype checked
    there), anything else converted to float64."""
    if isinstance(value, np.ndarray):
        return value
    return np.asarray(value, dtype=np.float64)


def _warn(messages: Sequence[str]) -> None:
    for message in messages:
        warnings.warn(message, stacklevel=3)


# Systems and their ground truth.


def systems() -> list[dict[str, Any]]:
    """Every built-in system's definition (name, title, state names, parameters, beta,
    discretisation, pool and test settings), as ``lilad systems`` lists them."""
    return [system(name) for name in _lilad.builtin_systems()]


def system(name_or_path: PathLike) -> dict[str, Any]:
    """One system's definition: a built-in name (``sp``, ``dp``, ``mg``, ``seir``, ``pde``)
    or the path of a system TOML file."""
    definition: dict[str, Any] = json.loads(_lilad.system_json(os.fspath(name_or_path)))
    return definition


def simulate(
    system: PathLike,
    x0: ArrayLike,
    steps: int,
    params: Mapping[str, float] | None = None,
) -> npt.NDArray[np.float64]:
    """The ground truth ``[steps + 1, d]`` from ``x0`` ``[d]``, with the parameters
    ``params`` (the others at their means): ``lilad simulate``."""
    overrides = None if params is None else [(k, float(v)) for k, v in params.items()]
    states: npt.NDArray[np.float64] = _lilad.simulate(
        os.fspath(system), _array(x0), int(steps), overrides
    )
    return states


# Pools.


class Pool:
    """A multi-task pool of state/next-state pairs: a system's generated one, or one built
    from recorded trajectories (with its held-out tasks for :func:`evaluate`)."""

    def __init__(self, inner: _lilad.Pool) -> None:
        self._inner = inner

    @property
    def system(self) -> str:
        """The system's (or the recorded data's) name."""
        return self._inner.system

    @property
    def dim(self) -> int:
        """State dimension ``d``."""
        return self._inner.dim

    @property
    def tasks(self) -> int:
        """Training tasks ``M``."""
        return self._inner.tasks

    @property
    def pairs_per_task(self) -> int:
        """Pairs a task ``N``."""
        return self._inner.pairs_per_task

    @property
    def seed(self) -> int:
        """The seed of the pool (its draws, or its hold-out choice and shuffle)."""
        return self._inner.seed

    @property
    def path(self) -> Path | None:
        """The file it was loaded from or last saved to."""
        path = self._inner.path
        return None if path is None else Path(path)

    @property
    def states(self) -> npt.NDArray[np.float64]:
        """States ``[M, N, d]``, in the pool's coordinates (after a shift)."""
        states: npt.NDArray[np.float64] = self._inner.states
        return states

    @property
    def next_states(self) -> npt.NDArray[np.float64]:
        """Next states ``[M, N, d]``."""
        next_states: npt.NDArray[np.float64] = self._inner.next_states
        return next_states

    @property
    def recorded(self) -> dict[str, Any] | None:
        """A recorded pool's header: source, task and state names, shift, sampling interval,
        held-out tasks; ``None`` for a generated pool."""
        text = self._inner.recorded_json()
        return None if text is None else dict(json.loads(text))

    @property
    def held_out(self) -> dict[str, dict[str, npt.NDArray[np.float64]]]:
        """The held-out tasks, kept whole: task name to trajectory name to ``[T, d]``, in the
        pool's coordinates."""
        return {task: dict(trajectories) for task, trajectories in self._inner.held_out()}

    def save(self, path: PathLike) -> None:
        """Writes the pool file (atomically); :func:`evaluate` then reads it from there."""
        self._inner.save(os.fspath(path))

    def __repr__(self) -> str:
        return self._inner.__repr__()


def generate_pool(
    system: PathLike,
    tasks: int | None = None,
    pairs_per_task: int | None = None,
    seed: int | None = None,
) -> Pool:
    """A system's pool (``lilad generate``): its ``[pool]`` sizes and seed unless given."""
    return Pool(_lilad.Pool.generate(os.fspath(system), tasks, pairs_per_task, seed))


Trajectories = Union[Sequence[Sequence[ArrayLike]], Mapping[str, Sequence[ArrayLike]]]
"""Recorded trajectories: one list of ``[T, d]`` arrays a task, or task name to that list."""


def pool_from_arrays(
    trajectories: Trajectories,
    *,
    shift: ArrayLike | None = None,
    holdout: int | None = None,
    seed: int = 0,
    pairs_per_task: int | None = None,
    dt: float | None = None,
    name: str = "recorded",
    allow_offset: bool = False,
) -> Pool:
    """A pool from recorded trajectories given as arrays, exactly as ``lilad pool --from DIR``
    builds it from the same trajectories as ``DIR/<task>/<trajectory>.npy`` files (tasks and
    trajectories in the order given; a list's tasks are named ``task0``, ``task1``, ... and
    trajectories ``0``, ``1``, ...).

    ``shift`` (the equilibrium ``x*``) is subtracted from every state; ``holdout`` tasks
    (a fifth by default) are kept whole for :func:`evaluate`; ``seed`` chooses them and
    shuffles the pairs; ``pairs_per_task`` cuts every task to that many pairs (by default as
    many as the task with the fewest has); ``allow_offset`` builds a pool whose data do not
    settle at the origin (with a warning)."""
    if isinstance(trajectories, Mapping):
        items = [(str(task), list(arrays)) for task, arrays in trajectories.items()]
    elif isinstance(trajectories, (str, bytes, np.ndarray)):
        raise TypeError(
            "trajectories: expected one list of [T, d] arrays a task (or a dict of task name "
            f"to that list), got a {type(trajectories).__name__}"
        )
    else:
        items = [(f"task{i}", list(arrays)) for i, arrays in enumerate(trajectories)]
    tasks = [
        (task, [(str(j), _array(array)) for j, array in enumerate(arrays)])
        for task, arrays in items
    ]
    inner, messages = _lilad.Pool.from_arrays(
        tasks,
        "<arrays>",
        name,
        _vector(shift),
        holdout,
        seed,
        pairs_per_task,
        dt,
        allow_offset,
    )
    _warn(messages)
    return Pool(inner)


def pool_from_dir(
    directory: PathLike,
    *,
    shift: ArrayLike | None = None,
    holdout: int | None = None,
    seed: int = 0,
    pairs_per_task: int | None = None,
    dt: float | None = None,
    name: str | None = None,
    allow_offset: bool = False,
) -> Pool:
    """``lilad pool --from DIR``: ``DIR/<task>/<trajectory>.csv`` or ``.npy`` files, one
    directory a task; the options as in :func:`pool_from_arrays` (the name defaults to the
    directory's)."""
    inner, messages = _lilad.Pool.from_dir(
        os.fspath(directory),
        name,
        _vector(shift),
        holdout,
        seed,
        pairs_per_task,
        dt,
        allow_offset,
    )
    _warn(messages)
    return Pool(inner)


def load_pool(path: PathLike) -> Pool:
    """A pool file written by :meth:`Pool.save`, ``lilad generate`` or ``lilad pool``."""
    return Pool(_lilad.Pool.load(os.fspath(path)))


def suggest_beta(pool: Pool) -> dict[str, Any]:
    """``lilad beta --json``: each task fitted near the origin, and the decrease rate
    ``beta`` its data allow (``None`` when some task does not contract)."""
    suggestion: dict[str, Any] = json.loads(_lilad.suggest_beta_json(pool._inner))
    return suggestion


def _vector(values: ArrayLike | None) -> list[float] | None:
    if values is None:
        return None
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1:
        raise ValueError(f"shift: expected one state [d], got an array of shape {array.shape}")
    return [float(v) for v in array]


# Models, adaptation, certified prediction.


@dataclass(frozen=True)
class Certificate:
    """What one certified rollout proves about itself (``lilad predict``'s certificate).

    ``holds`` is the verdict: every ``V(x_k)`` finite, ``V(x_{k+1}) <= max(beta V(x_k), band)``
    at every step and ``|x_k|^2 <= max(beta^k V(x_0), band) / eps`` at every state;
    ``violation`` names the first state where it fails."""

    steps: int
    attenuated_fraction: float
    fallback_steps: int
    min_gamma: float
    median_gamma: float
    max_ratio: float
    beta: float
    band: float
    decrease_holds: bool
    exponential_bound_holds: bool
    resolution: float
    band_steps: int
    attenuated_outside_band: int
    precision: str
    violation: dict[str, Any] | None
    f32_certificate: Certificate | None = None
    """With ``recheck="f64"``: the certificate on the ``f32`` values the model ran with."""

    @property
    def holds(self) -> bool:
        """Whether the rollout is certified: both checks hold."""
        return self.decrease_holds and self.exponential_bound_holds

    @staticmethod
    def _of(fields: Mapping[str, Any]) -> Certificate:
        known = {k: v for k, v in fields.items() if k in Certificate.__dataclass_fields__}
        return Certificate(**known)


@dataclass(frozen=True)
class CertificateSummary:
    """The certificates of a prediction's rollouts, as ``lilad predict --x0-file`` sums
    them up in its JSON (``certificates``)."""

    held: int
    failed: int
    failed_states: list[int]
    """The first rollouts (up to 100) whose certificate fails, by row of ``x0`` (0-based)."""
    mean_attenuated_fraction: float
    min_gamma: float
    max_ratio: float
    fallback_steps: int
    band_steps: int
    band: float
    precision: str
    recheck: dict[str, Any] | None = None
    """With ``recheck="f64"``: ``differ``, the rollouts whose two verdicts differ, and
    ``first``, the first of them."""

    @staticmethod
    def _of(fields: Mapping[str, Any]) -> CertificateSummary:
        known = {k: v for k, v in fields.items() if k in CertificateSummary.__dataclass_fields__}
        return CertificateSummary(**known)


@dataclass(frozen=True)
class DivergenceSummary:
    """The rollouts that diverged, as the evaluation counts them (a state not finite, or the
    last farther from the equilibrium than the first; for a model with a shift, measured from
    its ``x*``): ``lilad predict --x0-file``'s ``divergence``."""

    diverged: int
    rollouts: int
    diverged_states: list[dict[str, Any]]
    """The first (up to 100): ``row`` of ``x0`` (0-based) and ``first_non_finite_step``
    (``None`` where every state is finite)."""

    @staticmethod
    def _of(fields: Mapping[str, Any]) -> DivergenceSummary:
        return DivergenceSummary(
            diverged=int(fields["diverged"]),
            rollouts=int(fields["rollouts"]),
            diverged_states=list(fields["diverged_states"]),
        )


@dataclass(frozen=True)
class Prediction:
    """Rollouts of an adapted model, in recorded coordinates for a model with a shift.

    ``states`` is ``[S, steps + 1, d]``; for LILAD ``gamma`` is ``[S, steps]``, ``V``
    ``[S, steps + 1]`` (in the model's coordinates, ``x - x*`` and scaled; ``V_f64`` beside it
    with ``recheck="f64"``), ``certificates`` one a rollout and ``summary`` their sum; ICL has
    none of them. ``divergence`` counts the rollouts that diverged, for either model."""

    method: str
    context_pairs: int
    states: npt.NDArray[np.float64]
    gamma: npt.NDArray[np.float64] | None
    V: npt.NDArray[np.float64] | None
    V_f64: npt.NDArray[np.float64] | None
    divergence: DivergenceSummary
    summary: CertificateSummary | None = None
    """The certificates summed up (LILAD), ``None`` for ICL."""
    certificates: list[Certificate] = field(default_factory=list)


class Adapted:
    """A model adapted to one context: :meth:`predict` rolls it out from any states."""

    def __init__(self, model: Model, inner: _lilad.Adapted, notes: list[str]) -> None:
        self.model = model
        self._inner = inner
        self.notes = notes
        """What ``lilad predict`` notes on stderr: a context cut to the model's size, the
        coordinates of a model with a shift."""

    @property
    def context_pairs(self) -> int:
        """The pairs the model conditions on (the context's, cut to ``max_context``)."""
        return self._inner.context_pairs

    def predict(self, x0: ArrayLike, steps: int) -> Prediction:
        """Rollouts of ``steps`` steps from one state ``[d]`` or states ``[S, d]`` (``S = 1``
        for one state): certified for LILAD, plain for ICL. The same arrays, bit for bit, as
        ``lilad predict --x0`` or ``--x0-file`` on the same model, context and states."""
        states, gamma, v, v_f64, certificates, summaries, pairs = self._inner.predict(
            _array(x0), int(steps)
        )
        summed = json.loads(summaries)
        parsed: list[Certificate] = []
        if certificates is not None:
            for entry in json.loads(certificates):
                f32 = entry.get("f32_certificate")
                parsed.append(
                    Certificate._of(
                        dict(
                            entry["certificate"],
                            f32_certificate=None if f32 is None else Certificate._of(f32),
                        )
                    )
                )
        return Prediction(
            method=self.model.method,
            context_pairs=pairs,
            states=states,
            gamma=gamma,
            V=v,
            V_f64=v_f64,
            divergence=DivergenceSummary._of(summed["divergence"]),
            summary=None
            if summed["certificates"] is None
            else CertificateSummary._of(summed["certificates"]),
            certificates=parsed,
        )


class Model:
    """A trained ICL or LILAD model (a training run's ``model/`` directory)."""

    def __init__(self, inner: _lilad.Model) -> None:
        self._inner = inner

    @property
    def method(self) -> str:
        """``icl`` or ``lilad``."""
        return self._inner.method

    @property
    def dim(self) -> int:
        """State dimension ``d``."""
        return self._inner.dim

    @property
    def max_context(self) -> int:
        """The most context pairs the model conditions on."""
        return self._inner.max_context

    @property
    def path(self) -> Path | None:
        """Its directory."""
        path = self._inner.path
        return None if path is None else Path(path)

    @property
    def info(self) -> dict[str, Any]:
        """``trained.json``: method, system, beta, steps, state scale, shift, checksums."""
        info: dict[str, Any] = json.loads(self._inner.info_json())
        return info

    @property
    def shift(self) -> npt.NDArray[np.float64] | None:
        """The equilibrium ``x*`` its pool subtracted (``None`` without one)."""
        shift = self.info.get("shift")
        return None if shift is None else np.asarray(shift, dtype=np.float64)

    def adapt(
        self,
        context: ArrayLike,
        *,
        gamma_mode: str = "bisection",
        recheck: str = "f32",
        reevaluate: bool = False,
    ) -> Adapted:
        """The model adapted to ``context`` ``[N, 2 d]``, one pair ``x, f(x)`` a row in
        recorded coordinates (``lilad predict --context``). ``gamma_mode`` is ``bisection``
        or ``largest-root[:K]``; ``recheck="f64"`` re-evaluates ``V`` in double precision
        for the certificates; ``reevaluate=True`` checks the ``f32`` certificates on ``V``
        evaluated afresh at every state instead of the values the steps computed there (the
        same bits on the default flex backend; ``lilad predict --reevaluate``)."""
        inner, notes = self._inner.adapt(_array(context), gamma_mode, recheck, reevaluate)
        return Adapted(self, inner, notes)

    def __repr__(self) -> str:
        return self._inner.__repr__()


def load(directory: PathLike, *, backend: str | None = None) -> Model:
    """A trained model directory (a run's ``model/``), checked against its checksums."""
    inner, warning = _lilad.Model.load(os.fspath(directory), backend)
    if warning is not None:
        warnings.warn(warning, stacklevel=2)
    return Model(inner)


# Training, evaluation, the paper's table.


class Progress(NamedTuple):
    """One event of a long call: ``kind`` is ``start``, ``update`` or ``end`` of the counted
    work ``label`` (``position`` of ``total`` done, ``message`` what the last step
    measured), or ``line``, ``note``, ``warn``, ``stage`` with a ``message``."""

    kind: str
    label: str
    position: int
    total: int
    message: str


ProgressCallback = Callable[[Progress], object]
"""Receives every :class:`Progress` event of a call."""


class _Bars:
    """tqdm bars, one a counted piece of work, when tqdm is installed."""

    def __init__(self) -> None:
        try:
            from tqdm.auto import tqdm  # type: ignore[import-untyped,unused-ignore]
        except ImportError:
            self._tqdm: Any = None
        else:
            self._tqdm = tqdm
        self._bars: dict[str, Any] = {}

    def __call__(self, event: Progress) -> None:
        if self._tqdm is None:
            return
        bar = self._bars.get(event.label)
        if event.kind == "start" and event.label:
            if bar is not None:
                bar.close()
            self._bars[event.label] = self._tqdm(
                total=event.total, initial=event.position, desc=event.label, leave=True
            )
        elif event.kind == "update" and bar is not None:
            bar.total = max(bar.total or 0, event.total)
            bar.n = event.position
            if event.message:
                bar.set_postfix_str(event.message, refresh=False)
            bar.refresh()
        elif event.kind == "end" and bar is not None:
            bar.close()
            del self._bars[event.label]
        elif event.kind == "warn":
            warnings.warn(event.message, stacklevel=2)

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()
        self._bars.clear()


@contextmanager
def _progress_of(
    progress: ProgressCallback | None, show: bool
) -> Iterator[Callable[[str, str, int, int, str], None]]:
    """The callback a long call reports through: to ``progress``, or to tqdm bars (when
    ``show``), closed when the call ends however it ends."""
    bars = _Bars() if show and progress is None else None

    def send(kind: str, label: str, position: int, total: int, message: str) -> None:
        event = Progress(kind, label, position, total, message)
        if progress is not None:
            progress(event)
        if bars is not None:
            bars(event)

    try:
        yield send
    finally:
        if bars is not None:
            bars.close()


@dataclass(frozen=True)
class Baseline:
    """A trained MAML or CVaR model (its run directory): :func:`evaluate` scores it beside
    the in-context models, as ``lilad evaluate --model DIR`` does."""

    method: str
    path: Path


_BASELINES = ("maml", "cvar")


@overload
def train(
    pool_or_system: Pool | PathLike,
    method: Literal["icl", "lilad"] = "lilad",
    profile: str = "quick",
    *,
    out: PathLike,
    seed: int | None = None,
    beta: float | None = None,
    config: PathLike | None = None,
    resume: bool = False,
    progress: ProgressCallback | None = None,
    show_progress: bool = True,
    backend: str | None = None,
    pools: PathLike | None = None,
    dynamics_from: PathLike | None = None,
    from_scratch: bool = False,
) -> Model: ...


@overload
def train(
    pool_or_system: Pool | PathLike,
    method: Literal["maml", "cvar"],
    profile: str = "quick",
    *,
    out: PathLike,
    progress: ProgressCallback | None = None,
    show_progress: bool = True,
    backend: str | None = None,
    pools: PathLike | None = None,
) -> Baseline: ...


def train(
    pool_or_system: Pool | PathLike,
    method: str = "lilad",
    profile: str = "quick",
    *,
    out: PathLike,
    seed: int | None = None,
    beta: float | None = None,
    config: PathLike | None = None,
    resume: bool = False,
    progress: ProgressCallback | None = None,
    show_progress: bool = True,
    backend: str | None = None,
    pools: PathLike | None = None,
    dynamics_from: PathLike | None = None,
    from_scratch: bool = False,
) -> Model | Baseline:
    """``lilad train --method METHOD`` into the run directory ``out``: on a system (a
    built-in name or a TOML path; its pool generated and cached under ``pools``, by default
    ``results/pools``) or on a :class:`Pool`. Returns the trained model of ``out/model`` for
    ``icl`` and ``lilad``, a :class:`Baseline` for ``maml`` and ``cvar`` (trained on the pool
    and split of the profile's in-context runs with the profile's own settings, which take
    none of ``seed``, ``beta``, ``config``, ``resume``, ``dynamics_from``, ``from_scratch``).

    ``profile`` is ``smoke``, ``quick`` or ``paper``; ``config`` a training TOML replacing
    it; ``seed`` replaces its seed; ``beta`` the decrease rate (by default the system's, or
    the pool's suggestion). A warm-started LILAD trains its ICL first in ``out/icl``, as the
    command does. ``progress`` receives every :class:`Progress` event; without it a tqdm bar
    shows the steps when tqdm is installed (``show_progress=False``: none). Ctrl-C stops the
    run at its next step and raises ``KeyboardInterrupt``; ``resume=True`` continues it."""
    if isinstance(pool_or_system, Pool):
        system_arg, pool_arg = None, pool_or_system._inner
    else:
        system_arg, pool_arg = os.fspath(pool_or_system), None
    if method in _BASELINES:
        given = {
            "seed": seed is not None,
            "beta": beta is not None,
            "config": config is not None,
            "resume": resume,
            "dynamics_from": dynamics_from is not None,
            "from_scratch": from_scratch,
        }
        named = [name for name, set_ in given.items() if set_]
        if named:
            raise ValueError(
                f"{', '.join(named)}: apply to icl and lilad; {method.upper()} trains with the "
                "profile's settings and restarts (its runs take seconds)"
            )
        with _progress_of(progress, show_progress) as send:
            path = _lilad.train_baseline(
                system_arg,
                pool_arg,
                method=method,
                out=os.fspath(out),
                profile=profile,
                backend=backend,
                pools=None if pools is None else os.fspath(pools),
                progress=send,
            )
        return Baseline(method=method, path=Path(path))
    with _progress_of(progress, show_progress) as send:
        inner = _lilad.train(
            system_arg,
            pool_arg,
            method=method,
            out=os.fspath(out),
            profile=profile,
            seed=seed,
            beta=beta,
            config=None if config is None else os.fspath(config),
            resume=resume,
            backend=backend,
            pools=None if pools is None else os.fspath(pools),
            dynamics_from=None if dynamics_from is None else os.fspath(dynamics_from),
            from_scratch=from_scratch,
            progress=send,
        )
    return Model(inner)


def evaluate(
    pool: Pool | PathLike,
    models: Sequence[Model | Baseline | PathLike],
    *,
    stable_linear: bool = False,
    context_pairs: int | None = None,
    gamma_mode: str = "bisection",
    backend: str | None = None,
) -> dict[str, Any]:
    """``lilad evaluate``: the models scored on the pool's held-out trajectories (one step and
    open loop, MAE, RMSE, divergence, LILAD's certificates), as ``evaluation.json`` holds
    them: ``methods`` one summary a model and ``trajectories`` one row a model and
    trajectory, lists of flat dicts that ``pandas.DataFrame`` takes. A :class:`Pool` with a
    file (loaded, or saved with :meth:`Pool.save`) is named by its file in the report, one
    never saved as ``<system> (in memory)``."""
    pool_arg: Any
    if isinstance(pool, Pool):
        pool_arg = pool._inner if pool.path is None else os.fspath(pool.path)
    else:
        pool_arg = os.fspath(pool)
    dirs: list[str] = []
    for model in models:
        if isinstance(model, Model):
            if model.path is None:
                raise ValueError("models: a model without a directory cannot be evaluated")
            dirs.append(os.fspath(model.path))
        elif isinstance(model, Baseline):
            dirs.append(os.fspath(model.path))
        else:
            dirs.append(os.fspath(model))
    report: dict[str, Any] = json.loads(
        _lilad.evaluate_json(pool_arg, dirs, stable_linear, context_pairs, gamma_mode, backend)
    )
    return report


def reproduce_table1(
    profile: str = "quick",
    *,
    systems: Sequence[str] | None = None,
    methods: Sequence[str] | None = None,
    seed: int | None = None,
    seeds: int = 1,
    out: PathLike = "results",
    force: bool = False,
    skip_stress: bool = False,
    backend: str | None = None,
    jobs: int | None = None,
    progress: ProgressCallback | None = None,
    show_progress: bool = True,
) -> dict[str, Any]:
    """``lilad reproduce-table1``: every system and method at ``profile``, trained (or found
    in the cache under ``out``), evaluated, the tables, the stress sweep (unless
    ``skip_stress``) and the figures written to ``out/<profile>/``. Returns the table as
    ``table1.json`` holds it."""
    with _progress_of(progress, show_progress) as send:
        root = _lilad.reproduce_table1(
            profile=profile,
            systems=None if systems is None else list(systems),
            methods=None if methods is None else list(methods),
            seed=seed,
            seeds=seeds,
            out=os.fspath(out),
            force=force,
            skip_stress=skip_stress,
            backend=backend,
            jobs=jobs,
            progress=send,
        )
    table: dict[str, Any] = json.loads((Path(root) / "table1.json").read_text())
    return table
