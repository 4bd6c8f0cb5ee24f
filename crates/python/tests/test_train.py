"""Training and evaluation from Python against the command."""

from __future__ import annotations

import json
from pathlib import Path

import lilad
from conftest import run_cli


def checksums(model_dir: Path) -> dict[str, str]:
    info = json.loads((model_dir / "trained.json").read_text())
    sums: dict[str, str] = info["checksums"]
    return sums


def test_train_equals_lilad_train(sp_lilad: Path, work: Path, tmp_path: Path) -> None:
    events: list[lilad.Progress] = []
    model = lilad.train("sp", "lilad", "smoke", out=tmp_path / "run", pools=work / "pools",
                        progress=events.append)
    assert model.method == "lilad" and model.path == tmp_path / "run" / "model"
    assert checksums(tmp_path / "run" / "model") == checksums(sp_lilad / "model")
    assert checksums(tmp_path / "run" / "icl" / "model") == checksums(sp_lilad / "icl" / "model")
    updates = [e for e in events if e.kind == "update" and e.label == "sp-lilad"]
    assert updates and updates[-1].position == updates[-1].total
    # A finished run is found, not trained again.
    again = lilad.train("sp", "lilad", "smoke", out=tmp_path / "run", pools=work / "pools",
                        show_progress=False)
    assert again.path == model.path
    assert checksums(tmp_path / "run" / "model") == checksums(sp_lilad / "model")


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
    assert checksums(out / "model") == checksums(tmp_path / "whole" / "model")


def test_evaluate_equals_lilad_evaluate(shifted_pool: Path, shifted_lilad: Path, tmp_path: Path) -> None:
    models = [shifted_lilad / "model", shifted_lilad / "icl" / "model"]
    run_cli("evaluate", "--pool", shifted_pool, *[a for m in models for a in ("--model", m)],
            "--out", tmp_path)
    cli = json.loads((tmp_path / "evaluation.json").read_text())
    report = lilad.evaluate(lilad.load_pool(shifted_pool), [lilad.load(m) for m in models])
    assert report == cli
    assert [m["method"] for m in report["methods"]] == ["lilad", "icl"]
