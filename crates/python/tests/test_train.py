"""Training and evaluation from Python against the command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import lilad
import conftest
from conftest import run_cli


def losses(run: Path) -> list[tuple[int, float, float]]:
    """Each step's loss and data loss, as metrics.jsonl records them."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [(r["step"], r["loss"], r["data_loss"]) for r in rows]


def same_weights(a: Path, b: Path) -> bool:
    """Whether two model directories hold the same weights: their rollouts agree bit for bit.
    (The weight files themselves differ in the parameters' random identifiers, so their
    checksums do too.)"""
    truth = lilad.simulate("sp", np.array([0.9, -0.3]), 24)
    context = np.hstack([truth[:-1], truth[1:]])
    x0 = np.random.default_rng(1).uniform(-1.0, 1.0, (16, 2))
    pa = lilad.load(a).adapt(context).predict(x0, 20)
    pb = lilad.load(b).adapt(context).predict(x0, 20)
    arrays = [(pa.states, pb.states), (pa.gamma, pb.gamma), (pa.V, pb.V)]
    return all(
        (x is None and y is None)
        or (x is not None and y is not None and np.array_equal(x.view(np.uint64), y.view(np.uint64)))
        for x, y in arrays
    )


def info(model_dir: Path) -> dict[str, object]:
    """trained.json without the checksums."""
    data: dict[str, object] = json.loads((model_dir / "trained.json").read_text())
    data.pop("checksums")
    return data


def test_train_equals_lilad_train(sp_lilad: Path, work: Path, tmp_path: Path) -> None:
    events: list[lilad.Progress] = []
    model = lilad.train("sp", "lilad", "smoke", out=tmp_path / "run", pools=work / "pools",
                        progress=events.append)
    assert model.method == "lilad" and model.path == tmp_path / "run" / "model"
    for sub in ["", "icl"]:
        ours, theirs = tmp_path / "run" / sub, sp_lilad / sub
        assert losses(ours) == losses(theirs), sub
        assert info(ours / "model") == info(theirs / "model"), sub
        assert same_weights(ours / "model", theirs / "model"), sub
    updates = [e for e in events if e.kind == "update" and e.label == "sp-lilad"]
    assert updates and updates[-1].position == updates[-1].total
    # A finished run is found, not trained again.
    again = lilad.train("sp", "lilad", "smoke", out=tmp_path / "run", pools=work / "pools",
                        show_progress=False)
    assert again.path == model.path


def test_a_stopped_run_resumes(work: Path, tmp_path: Path) -> None:
    class Stop(Exception):
        pass

    def stop_at_third_step(event: lilad.Progress) -> None:
        if event.kind == "update" and event.position >= 3:
            raise Stop()

    out = tmp_path / "icl"
    try:
        lilad.train("sp", "icl", "smoke", out=out, pools=work / "pools", progress=stop_at_third_step)
    except Stop:
        pass
    else:
        raise AssertionError("the callback's exception was not raised")
    assert not (out / "model").exists()
    model = lilad.train("sp", "icl", "smoke", out=out, pools=work / "pools", resume=True,
                        show_progress=False)
    reference = lilad.train("sp", "icl", "smoke", out=tmp_path / "whole", pools=work / "pools",
                            show_progress=False)
    assert losses(out) == losses(tmp_path / "whole")
    assert same_weights(out / "model", tmp_path / "whole" / "model")


def test_evaluate_equals_lilad_evaluate(shifted_pool: Path, shifted_lilad: Path, tmp_path: Path) -> None:
    models = [shifted_lilad / "model", shifted_lilad / "icl" / "model"]
    run_cli("evaluate", "--pool", shifted_pool, *[a for m in models for a in ("--model", m)],
            "--out", tmp_path)
    cli = json.loads((tmp_path / "evaluation.json").read_text())
    report = lilad.evaluate(lilad.load_pool(shifted_pool), [lilad.load(m) for m in models])
    assert report == cli
    assert [m["method"] for m in report["methods"]] == ["lilad", "icl"]


def test_a_pool_never_saved_evaluates_as_its_file_does(shifted_pool: Path, shifted_lilad: Path,
                                                      recorded_dir: Path) -> None:
    """The same trajectories as a pool in memory: the same scores, the pool named as in memory."""
    models = [lilad.load(shifted_lilad / "model")]
    saved = lilad.evaluate(lilad.load_pool(shifted_pool), models)
    built = lilad.pool_from_dir(recorded_dir, shift=conftest.SHIFT, holdout=1)
    assert built.path is None
    report = lilad.evaluate(built, models)
    assert report["pool"] == f"{built.system} (in memory)"
    assert {k: v for k, v in report.items() if k != "pool"} == {
        k: v for k, v in saved.items() if k != "pool"
    }


def test_baselines_equal_lilad_train(shifted_pool: Path, work: Path, tmp_path: Path) -> None:
    """MAML and CVaR from Python on a recorded pool: the evaluation of each equals that of the
    model `lilad train --method` trains with the same pool and profile."""
    pool = lilad.load_pool(shifted_pool)
    for method in ("maml", "cvar"):
        cli_dir = tmp_path / f"cli-{method}"
        run_cli("train", "--pool", shifted_pool, "--method", method, "--profile", "smoke",
                "--out", cli_dir, "--quiet")
        baseline = lilad.train(pool, method, "smoke", out=tmp_path / f"py-{method}",
                               show_progress=False)
        assert baseline == lilad.Baseline(method=method, path=tmp_path / f"py-{method}")
        ours, theirs = (lilad.evaluate(pool, [m]) for m in (baseline, cli_dir))
        for report in (ours, theirs):
            for row in report["methods"] + report["trajectories"]:
                row.pop("model", None)
        assert ours["methods"] == theirs["methods"], method
        assert ours["trajectories"] == theirs["trajectories"], method
