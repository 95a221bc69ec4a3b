"""The VIO on fixture sequences written in the datasets' layouts and read through `vo-data convert`.

Ground truth is the rig's trajectory; figures measured at the commit: EuRoC 10 s (1.5 s at rest,
a 0.8 s textureless pass), ATE 1.0 cm; IMU alone drifts by decimetres over the same run.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import BLANK, EUROC_KEY, UZH_KEY

from vo_data.errors import UserError
from vo_rl.frontend import load_frontend_preset
from vo_rl.vio.estimator import VioConfig
from vo_rl.vio.run import load_sequence, run_once


@pytest.fixture(scope="module")
def euroc_run(euroc):
    seq = load_sequence(euroc, EUROC_KEY)
    _, params = load_frontend_preset("configs/frontend/euroc.yaml")
    return seq, run_once(seq, params, VioConfig(init="rest"))


def test_ate_small_from_rest(euroc_run):
    seq, r = euroc_run
    path_m = np.linalg.norm(np.diff(seq.gt_T[:, :3, 3], axis=0), axis=1).sum()
    assert path_m > 4.0
    assert r.ate.rmse_m < 0.03, r.ate.rmse_m
    assert len(r.ate.i_est) > 70  # keyframes scored (10 Hz over the ground truth's 9 s)
    assert "rest" in r.vio.notes[0]


def test_survives_textureless_pass(euroc_run):
    seq, r = euroc_run
    t = (r.vio.stamp_ns[r.ate.i_est] - seq.stamp_ns[0]) * 1e-9
    during = (t >= BLANK[0]) & (t < BLANK[1] + 0.5)
    after = t >= BLANK[1] + 0.5
    assert during.sum() >= 8 and after.sum() >= 15
    assert r.ate.errors_m[during].max() < 0.06
    assert r.ate.errors_m[after].max() < 0.08
    assert r.frac_below_8 > 0.05  # the blank frames had (almost) no features


def test_vision_matters(euroc, euroc_run):
    """Without smart factors (IMU only) the same run drifts far more."""
    seq = load_sequence(euroc, EUROC_KEY)
    _, params = load_frontend_preset("configs/frontend/euroc.yaml")
    imu_only = run_once(seq, params, VioConfig(init="rest", min_track_keyframes=10**6))
    assert imu_only.ate.rmse_m > 4 * euroc_run[1].ate.rmse_m
    assert imu_only.vio.n_smart.sum() == 0 and euroc_run[1].vio.n_smart.sum() > 1000


def test_moving_start_needs_gt_init_and_time_offset_applied(uzh):
    seq = load_sequence(uzh, UZH_KEY)
    assert seq.camera.time_offset_s == pytest.approx(-0.016684572091862235)
    _, params = load_frontend_preset("configs/frontend/uzhfpv_indoor.yaml")
    with pytest.raises(UserError, match="not static at the start"):
        run_once(seq, params, VioConfig(init="rest"))
    r = run_once(seq, params, VioConfig(init="gt"))
    assert "ground truth" in r.vio.notes[0]
    assert r.ate.rmse_m < 0.03, r.ate.rmse_m
    # the output is on the IMU clock: every estimate sits on a ground-truth stamp (500 Hz grid)
    assert np.isin(r.vio.stamp_ns, seq.gt_stamp_ns).all()


def test_cli_writes_trajectory_and_summary(euroc, tmp_path, capsys):
    from typer.testing import CliRunner

    from vo_rl.cli import app

    out = tmp_path / "vio"
    res = CliRunner().invoke(app, ["vio", euroc, "--trajectory", EUROC_KEY, "--out", str(out), "--quiet",
                                   "--frames", "60", "--policy", "static:dataset", "--policy", "f30=static:30,15,2.0"])
    assert res.exit_code == 0, res.output
    rep = json.loads((out / "vio.json").read_text())
    assert set(rep["methods"]) == {"euroc", "f30"}
    assert rep["methods"]["f30"]["params"]["fast_threshold"] == 30
    rows = (out / "euroc.tum").read_text().splitlines()
    assert rows[0].startswith("#") and len(rows[1].split()) == 8
    assert (out / "euroc.png").stat().st_size > 10_000


def test_cli_bad_inputs_one_line(euroc, fixture_store, tmp_path, monkeypatch, capsys):
    import sys

    from vo_rl.cli import main

    def run(*args):
        monkeypatch.setattr(sys, "argv", ["vo-rl", *args])
        with pytest.raises(SystemExit) as e:
            main()
        err = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
        return e.value.code, err

    code, err = run("vio", fixture_store, "--trajectory", "Fixture/Data_easy/P000", "--out", str(tmp_path))
    assert code == 2 and len(err) == 1 and "not a camera + IMU sequence" in err[0]
    code, err = run("vio", euroc, "--trajectory", EUROC_KEY, "--init", "sideways", "--out", str(tmp_path))
    assert code == 2 and len(err) == 1 and "--init 'sideways'" in err[0]


def test_evaluate_vio_table_weights_sequences_equally(euroc, uzh, tmp_path):
    """Two sequences (EuRoC and UZH-FPV fixtures converted into one store): the table's columns
    are the plain means of the per-sequence figures read back from each vio.json (equal weights)."""
    import csv
    from pathlib import Path

    from typer.testing import CliRunner

    from vo_data.stages.convert_real import convert_real
    from vo_rl.cli import app

    both = str(tmp_path / "both.zarr")
    for url in (euroc, uzh):
        assert not convert_real(Path(url).parent / "raw", both, show_progress=False).failures
    out = tmp_path / "t5"
    res = CliRunner().invoke(app, ["evaluate-vio", both, "--out", str(out), "--quiet", "--frames", "45",
                                   "--runs", "2", "--init", "gt", "--policy", "f25=static:25,15,2.0"])
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader((out / "table_vio.csv").open()))
    assert [r["method"] for r in rows] == ["f25"]
    per = []
    for key in (EUROC_KEY, UZH_KEY):
        runs = json.loads((out / key.replace("/", "_") / "vio.json").read_text())["methods"]["f25"]["runs"]
        assert len(runs) == 2 and runs[0]["ate_m"] == runs[1]["ate_m"]  # a static method is deterministic
        per.append(runs)
    assert float(rows[0]["ATE mean [m]"]) == pytest.approx(np.mean([r[0]["ate_m"] for r in per]))
    assert float(rows[0]["N_fts < 20 share"]) == pytest.approx(
        np.mean([np.mean([x["frac_nfts_below_20"] for x in r]) for r in per]))
    # counts pooled over every image of every run of every sequence, as the paper's Table V
    pooled = {8: 0, 20: 0}
    for key in (EUROC_KEY, UZH_KEY):
        report = json.loads((out / key.replace("/", "_") / "vio.json").read_text())
        for x in report["methods"]["f25"]["runs"]:  # share x images scored = that run's count
            assert x["images"] <= report["frames"]
            for n in pooled:
                pooled[n] += round(x[f"frac_nfts_below_{n}"] * x["images"])
    assert int(rows[0]["N_fts < 8"]) == pooled[8] and int(rows[0]["N_fts < 20"]) == pooled[20]
    assert "| f25 |" in (out / "table_vio.md").read_text()
