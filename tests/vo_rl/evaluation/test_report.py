"""`vo-rl report`: the committed folder of an experiment, on a tiny real run (train, PSO, evaluate)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from conftest import make_fixture_store
from factories.tiny_run import train_run, write_config

from vo_data.errors import UserError


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    import torch

    from vo_rl.baselines.pso import PSOConfig, optimise_static
    from vo_rl.encoder.model import ImageEncoder, save_encoder
    from vo_rl.evaluation.evaluate import EvalConfig, evaluate

    root = tmp_path_factory.mktemp("report")
    store = make_fixture_store(root / "s10", trajectories=2, frames=12, size=64)
    torch.manual_seed(0)
    save_encoder(ImageEncoder(), root / "encoder")
    config = write_config(root / "train.yaml", root / "encoder", s1={"env": {"reward": {"s": 1.0}}},
                          s3={"env": {"reward": {"s": 3.0}}})
    runs = [train_run([store], config, root / "runs" / f"rl_s{s}_seed0", f"s{s}") for s in (1, 3)]
    results = root / "results"
    pso = results / "pso_s1.yaml"
    optimise_static([store], str(config), "s1", "train", 1.0, PSOConfig(budget=4, particles=2, workers=1),
                    pso, progress=False)
    evaluate(EvalConfig(data=(store,), policies=(*[f"RL={r}" for r in runs], str(pso), "static:openvins"),
                        out=str(results / "evaluation"), rates_hz=(10.0,), s=(1.0, 3.0), config=str(config),
                        workers=1, plots=False), progress=False, warn=lambda m: None)
    steps = [{"step": 1, "title": "Train", "argv": ["vo-rl", "train"], "rc": 1, "wall_s": 5.0, "load_1min": 2.0},
             {"step": 1, "title": "Train", "argv": ["vo-rl", "train"], "rc": 0, "wall_s": 40.0, "load_1min": 3.5},
             {"step": 2, "title": "Collect", "argv": ["vo-rl", "report"], "rc": 0, "wall_s": 9.0, "load_1min": 1.0}]
    (results / "steps.jsonl").write_text("".join(json.dumps(e) + "\n" for e in steps))
    return {"root": root, "store": store, "config": config, "runs": runs, "results": results, "pso": pso}


def _report(done, **kw):
    from vo_rl.evaluation.report import ReportConfig, report

    cfg = dict(out=str(done["results"]), evaluation=str(done["results"] / "evaluation"),
               runs=tuple(map(str, done["runs"])), pso=(str(done["pso"]),), command="python run.py --tiny")
    cfg.update(kw)
    return report(ReportConfig(**cfg))


def _csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_report_files_and_change_rows_from_the_runs_table(done):
    paths = _report(done)
    out = done["results"]
    for name in ("table.md", "table.csv", "learning_curves.csv", "learning_curves_s1.png", "learning_curves_s3.png",
                 "params_by_regime.csv", "params_by_regime_s1.png", "README.md"):
        assert (out / name).is_file(), name
    assert not list(out.rglob("ckpt_*")) and not list(out.rglob("events.out.tfevents*"))
    runs = _csv(out / "evaluation" / "table_runs.csv")
    table = _csv(paths["table.csv"])
    change = [r for r in table if r["method"] == "RL vs PSO [%]"]
    assert [(r["s"], r["rate_hz"]) for r in change] == [("1", "10"), ("3", "10")]
    for ch in change:
        block = [r for r in runs if r["s"] == ch["s"] and r["rate_hz"] == ch["rate_hz"]]
        (rl,) = [r for r in block if r["method"] == "RL"]
        (pso,) = [r for r in block if r["method"] == "PSO"]
        for col in ("runtime_ms_mean", "epe_px_mean", "n_fts_lt20", "over_budget_frames", "reward_mean"):
            a, b = float(rl[col]), float(pso[col])
            if b == 0:
                assert ch[col] == ("0.0" if a == 0 else ""), col
            else:
                assert float(ch[col]) == pytest.approx(100 * (a - b) / abs(b), rel=1e-12), col


def test_parameters_per_regime_match_the_records(done):
    _report(done)
    out = done["results"]
    rows = _csv(out / "params_by_regime.csv")
    recs = [json.loads(x) for x in open(out / "evaluation" / "records" / "rl_s3_seed0__s3__10hz.jsonl")]
    mine = [r for r in rows if r["run"] == "rl_s3_seed0" and r["s"] == "3"]
    assert {r["regime"] for r in mine} == {r["regime"] for r in recs}
    for row in mine:
        v = np.array([r["fast_threshold"] for r in recs if r["regime"] == row["regime"]], float)
        assert int(row["n"]) == v.size
        assert float(row["fast_threshold_mean"]) == pytest.approx(v.mean())
        assert float(row["fast_threshold_std"]) == pytest.approx(v.std())


def test_readme_says_command_commit_costs_and_how_to_reevaluate(done):
    _report(done)
    text = (done["results"] / "README.md").read_text()
    assert "`python run.py --tiny`" in text and "commit `" in text
    # steps.jsonl: step 1 ran twice (a failure, then 40 s at load 3.5); the report's own entry is left out
    assert "| 1 | Train | `vo-rl train` | 2 | 40 | 45 | 3.5 |" in text and "Collect" not in text
    assert "--policy RL=" in text and "policies/rl_s3_seed0" in text and "--policy static:openvins" in text
    assert "12 frontend updates at 10 Hz" in text and "64 x 64 px" in text


def test_readme_quotes_the_first_table_of_the_probe(done):
    (done["results"] / "probe.md").write_text("# Probe\n\ntext\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n"
                                              "more\n\n| x | y |\n|---|---|\n| 9 | 9 |\n")
    try:
        _report(done)
        text = (done["results"] / "README.md").read_text()
    finally:
        (done["results"] / "probe.md").unlink()
    assert "| a | b |\n|---|---|\n| 1 | 2 |\n\n" in text and "| 9 | 9 |" not in text


def test_packed_policy_evaluates_like_the_run(done, tmp_path):
    """`vo-rl evaluate --policy results/policies/<run>` plays the parameters the run played."""
    from vo_rl.evaluation.evaluate import EvalConfig, evaluate

    _report(done)
    packed = done["results"] / "policies" / "rl_s1_seed0"
    evaluate(EvalConfig(data=(done["store"],), policies=(f"RL={packed}",), out=str(tmp_path / "ev"),
                        rates_hz=(10.0,), s=(1.0,), config=str(done["config"]), workers=1, plots=False),
             progress=False, warn=lambda m: None)
    key = lambda r: (r["frame"], r["regime"], r["fast_threshold"], r["patch_size"], r["ransac_px"])  # noqa: E731
    a = [key(json.loads(x)) for x in open(tmp_path / "ev" / "records" / "rl_s1_seed0__s1__10hz.jsonl")]
    b = [key(json.loads(x)) for x in open(done["results"] / "evaluation" / "records" / "rl_s1_seed0__s1__10hz.jsonl")]
    assert a == b and len(a) == 12


def test_rerun_writes_the_same_bytes(done):
    _report(done)
    snap = lambda: {p: p.read_bytes() for p in done["results"].rglob("*")  # noqa: E731
                    if p.is_file() and p.name != ".vo-adapt.lock"}
    first = snap()
    _report(done)
    assert snap() == first


def test_bad_inputs_are_one_clear_error_and_write_nothing(done, tmp_path):
    import shutil

    with pytest.raises(UserError, match="table_runs.csv: no such file"):
        _report(done, evaluation=str(tmp_path))
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    with pytest.raises(UserError, match="encoder: .* missing; expected a finished"):
        _report(done, out=str(fresh), runs=(str(done["runs"][0]), str(done["root"] / "encoder")))
    shutil.copytree(done["runs"][0], tmp_path / "no_tb")
    shutil.rmtree(tmp_path / "no_tb" / "tb")
    with pytest.raises(UserError, match="no tensorboard event files"):
        _report(done, out=str(fresh), runs=(str(tmp_path / "no_tb"),))
    with pytest.raises(UserError, match="no such PSO result"):
        _report(done, out=str(fresh), pso=(str(tmp_path / "pso.yaml"),))
    assert [p.name for p in fresh.iterdir() if p.name != ".vo-adapt.lock"] == []
    with pytest.raises(UserError, match="no \\(s, rate\\) block holds both 'RL' and 'PPO'"):
        _report(done, baseline="PPO")
    with pytest.raises(UserError, match="no --run"):
        _report(done, runs=())
