"""`vo-rl headroom` against independent computations.

Fixture: two 10 Hz fixture trajectories (64 px, 16 frames), short regime holds so the schedule
switches inside a trajectory. The brute force runs :class:`vo_rl.frontend.KLTFrontend` itself over
the store's arrays (not the env, the loader or ``play``), scores each update with
:func:`vo_rl.scoring.record.frame_record` at the requested s, and takes maxima in plain Python.
"""

from __future__ import annotations

import csv
import json
import math
import sys

import numpy as np
import pytest
import yaml
from conftest import make_fixture_store

from vo_data.errors import UserError

FRAMES = 16
SIZE = 64
SCHEDULE = {"min_hold": 3, "max_hold": 6}
GRID = "10,60:7,15:0.5,2.0"       # 8 points
SEED = 3


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("headroom")
    store = make_fixture_store(root / "s10", trajectories=2, frames=FRAMES, size=SIZE, rate_hz=10.0)
    config = root / "train.yaml"
    config.write_text(yaml.safe_dump({"train": {"splits": {"train": [], "test": ["*"]},
                                                "env": {"loader": {"schedule": SCHEDULE}}}}))
    return {"root": root, "store": store, "config": str(config)}


def _cfg(setup, out, **kw):
    from vo_rl.evaluation.headroom import HeadroomConfig

    args = dict(data=(setup["store"],), out=str(out), rates_hz=(10.0,), s=(1.0, 3.0), grid=GRID,
                seed=SEED, config=setup["config"], workers=1, plots=False)
    args.update(kw)
    return HeadroomConfig(**args)


@pytest.fixture(scope="module")
def serial(setup):
    from vo_rl.evaluation.headroom import headroom

    out = setup["root"] / "serial"
    res = headroom(_cfg(setup, out, plots=True), progress=False)
    return out, res


def brute_force(setup, s: float):
    """{(params, trajectory, frame): (regime, record)} by running the frontend directly on the store."""
    import zarr

    from vo_rl.frontend import KLTFrontend
    from vo_rl.frontend.config import FrontendConfig
    from vo_rl.rl.rollout import StaticController, play
    from vo_rl.rl.train import load_train_config
    from vo_rl.scoring.record import frame_record
    from vo_rl.scoring.reward import RewardConfig
    from vo_rl.scoring.runtime_model import RuntimeModelConfig
    from vo_rl.evaluation.headroom import parse_grid
    from vo_rl.streams.splits import resolve_split

    tc = load_train_config(setup["config"], "train")
    refs = resolve_split([setup["store"]], tc.splits, "test")
    # The schedule (which regime each frame shows) is the one thing taken from the env: one play.
    sched = play(refs, tc.env, SEED, StaticController(parse_grid(GRID)[0]))
    regime_of = {(r["trajectory"], r["frame"]): r["regime"] for r in sched}
    assert len(set(regime_of.values())) > 1
    root = zarr.open_group(setup["store"], mode="r")
    out = {}
    for p in parse_grid(GRID):
        for ref in refs:
            g = root[ref.key]
            fe = KLTFrontend(FrontendConfig(), np.asarray(g.attrs["K"], np.float64).reshape(3, 3))
            fe.reset()
            for t in range(ref.n_frames):
                reg = regime_of[(ref.key, t)]
                gray = np.asarray(g[f"images/{reg}"][t])
                flow = None if t == 0 else np.asarray(g["flow_px"][t - 1])
                mask = None if t == 0 else np.asarray(g["flow_mask"][t - 1])
                rec = frame_record(t, fe.update(gray, p), p, flow, mask, gray.shape,
                                   RewardConfig(s=s), RuntimeModelConfig())
                out[(p, ref.key, t)] = (reg, rec)
    return out


def _block(report, s, rate=10.0):
    (b,) = [b for b in report["blocks"] if b["s"] == s and b["rate_hz"] == rate]
    return b


@pytest.mark.parametrize("s", [1.0, 3.0])
def test_levels_equal_a_brute_force_max_over_the_frontends_records(setup, serial, s):
    from vo_rl.evaluation.headroom import parse_grid

    _, res = serial
    b = _block(res.report, s)
    bf = brute_force(setup, s)
    points = parse_grid(GRID)
    frames = sorted({(k, t) for (_, k, t) in bf})
    rew = {(p, k, t): rec["reward"] for (p, k, t), (_, rec) in bf.items()}
    reg = {(k, t): bf[(points[0], k, t)][0] for k, t in frames}
    n = len(frames)
    assert b["n_frames"] == n

    def mean(p, sel):
        return sum(rew[(p, k, t)] for k, t in sel) / len(sel)

    static = max(mean(p, frames) for p in points)
    best_p = max(points, key=lambda p: (mean(p, frames), -points.index(p)))
    assert b["levels"]["static"]["reward_mean"] == pytest.approx(static, abs=1e-12)
    assert b["best_static"]["fast_threshold"] == best_p.fast_threshold
    regime_total = 0.0
    for r in set(reg.values()):
        sel = [f for f in frames if reg[f] == r]
        best_r = max(mean(p, sel) for p in points)
        assert b["levels"]["regime_oracle"]["per_regime"][r]["reward_mean"] == pytest.approx(best_r, abs=1e-12)
        assert b["levels"]["static"]["per_regime"][r]["reward_mean"] == pytest.approx(mean(best_p, sel), abs=1e-12)
        regime_total += best_r * len(sel)
    assert b["levels"]["regime_oracle"]["reward_mean"] == pytest.approx(regime_total / n, abs=1e-12)
    tr_total = 0.0
    for key in {(k, reg[(k, t)]) for k, t in frames}:
        sel = [f for f in frames if f[0] == key[0] and reg[f] == key[1]]
        tr_total += max(mean(p, sel) for p in points) * len(sel)
    assert b["levels"]["trajectory_regime_oracle"]["reward_mean"] == pytest.approx(tr_total / n, abs=1e-12)
    frame_best = sum(max(rew[(p, k, t)] for p in points) for k, t in frames) / n
    assert b["levels"]["frame_oracle"]["reward_mean"] == pytest.approx(frame_best, abs=1e-12)
    assert b["levels"]["regime_oracle"]["headroom"] == pytest.approx(regime_total / n - static, abs=1e-12)
    assert b["levels"]["regime_oracle"]["headroom_pct"] == pytest.approx(
        100 * (regime_total / n - static) / abs(static), abs=1e-9)  # % of abs(best static)
    ranked = sorted((mean(p, frames) for p in points), reverse=True)
    assert b["spread_top3"] == pytest.approx(ranked[0] - ranked[2], abs=1e-12)
    # Table IV columns of the best static: summarize over the brute-force records of that setting.
    over = sum(bool(bf[(best_p, k, t)][1]["over_budget"]) for k, t in frames)
    assert b["levels"]["static"]["table"]["over_budget_frames"] == over
    lt20 = sum(bf[(best_p, k, t)][1]["n_features"] < 20 for k, t in frames)
    assert b["levels"]["static"]["table"]["n_fts_lt20"] == lt20


def test_rescoring_from_one_play_equals_a_play_at_that_s(setup):
    import dataclasses

    from vo_rl.evaluation.headroom import records_to_columns, rescore
    from vo_rl.frontend.config import FrontendParams
    from vo_rl.rl.rollout import StaticController, play
    from vo_rl.rl.train import load_train_config
    from vo_rl.streams.splits import resolve_split

    tc = load_train_config(setup["config"], "train")
    refs = resolve_split([setup["store"]], tc.splits, "test")
    p = FrontendParams(5, 31, 0.3)   # many KLT iterations: the budget binds at s = 40
    env1 = dataclasses.replace(tc.env, reward=dataclasses.replace(tc.env.reward, s=1.0))
    cols = records_to_columns(play(refs, env1, SEED, StaticController(p)))
    for s in (3.0, 40.0):
        env_s = dataclasses.replace(tc.env, reward=dataclasses.replace(tc.env.reward, s=s))
        direct = play(refs, env_s, SEED, StaticController(p))
        reward, over = rescore(cols, s, tc.env.reward, tc.env.runtime_model)
        np.testing.assert_array_equal(reward, [r["reward"] for r in direct])
        np.testing.assert_array_equal(over, [r["over_budget"] for r in direct])
    assert over.any()  # the compute term really entered


def test_oracles_never_below_static_and_one_setting_gives_zero_headroom(setup, serial, tmp_path):
    from vo_rl.evaluation.headroom import LEVELS, headroom

    _, res = serial
    for b in res.report["blocks"]:
        vals = [b["levels"][lv]["reward_mean"] for lv in LEVELS]
        assert all(a <= c + 1e-12 for a, c in zip(vals, vals[1:]))  # each level nests the one before
        for lv in LEVELS:
            for pr in b["levels"][lv]["per_regime"].values():
                if lv != "static":
                    assert pr["headroom"] >= -1e-12
    one = headroom(_cfg(setup, tmp_path / "one", grid="20:15:2.0", references=()), progress=False)
    for b in one.report["blocks"]:
        assert b["spread_top3"] == 0.0
        for lv in LEVELS:
            assert b["levels"][lv]["headroom"] == 0.0
            assert b["levels"][lv]["headroom_pct"] == 0.0
            assert all(pr["headroom"] == 0.0 for pr in b["levels"][lv]["per_regime"].values())


def test_rerun_reuses_and_a_new_s_needs_no_play(setup, serial, tmp_path):
    import shutil

    from vo_rl.evaluation.headroom import headroom

    out, res = serial
    assert res.jobs_run == 9 and res.jobs_reused == 0   # 8 grid points + OpenVINS
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    before = {p.name: p.stat().st_mtime_ns for p in (copy / "jobs").iterdir()}
    again = headroom(_cfg(setup, copy, plots=True), progress=False)
    assert (again.jobs_run, again.jobs_reused) == (0, 9)
    assert {p.name: p.stat().st_mtime_ns for p in (copy / "jobs").iterdir()} == before
    for name in ("headroom.csv", "grid.csv", "table.csv"):
        assert (copy / name).read_text() == (out / name).read_text()
    cut = lambda p: p.read_text().split("## Cost")[0]  # noqa: E731 (the cost says how many jobs ran now)
    assert cut(copy / "headroom.md") == cut(out / "headroom.md")
    more = headroom(_cfg(setup, copy, s=(2.0,)), progress=False)
    assert more.jobs_run == 0
    other_seed = headroom(_cfg(setup, copy, s=(1.0,), seed=SEED + 1, grid="10:7:0.5", references=()),
                          progress=False)
    assert other_seed.jobs_run == 1   # another schedule is other data


def test_parallel_equals_serial(setup, serial, tmp_path):
    from vo_rl.evaluation.headroom import headroom

    out, _ = serial
    par = headroom(_cfg(setup, tmp_path / "par", workers=2), progress=False)
    assert par.jobs_run == 9
    for name in ("headroom.csv", "grid.csv", "table.csv"):
        assert (tmp_path / "par" / name).read_text() == (out / name).read_text()


def test_reference_on_the_grid_shares_its_job_and_scores_like_it(setup, tmp_path):
    from vo_rl.evaluation.headroom import headroom

    res = headroom(_cfg(setup, tmp_path / "ref", grid="10,60:7:0.5", references=("60,7,0.5",), s=(3.0,)),
                   progress=False)
    assert res.jobs_run == 2
    b = res.report["blocks"][0]
    (ref,) = b["references"].values()
    (row,) = [g for g in b["grid"] if g["params"]["fast_threshold"] == 60]
    assert ref["reward_mean"] == row["reward_mean"]


def test_outputs_and_csv_agree_with_the_json(serial):
    out, res = serial
    rows = list(csv.DictReader((out / "headroom.csv").open()))
    report = json.loads((out / "headroom.json").read_text())
    for r in rows:
        if r["level"].startswith("reference") or r["regime"] != "all":
            continue
        b = _block(report, float(r["s"]), float(r["rate_hz"]))
        assert float(r["reward_mean"]) == b["levels"][r["level"]]["reward_mean"]
    grid_rows = list(csv.DictReader((out / "grid.csv").open()))
    assert len(grid_rows) == 8 * 2
    md = (out / "headroom.md").read_text()
    assert "optimistic" in md and "regime oracle" in md
    for tag in ("s1_10hz", "s3_10hz"):
        for kind in ("heatmap", "optima"):
            assert (out / "plots" / f"{kind}_{tag}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_parse_grid_default_and_forms(tmp_path):
    from vo_rl.evaluation.headroom import default_grid, parse_grid
    from vo_rl.scoring.params import on_grid

    g = default_grid()
    assert len(g) == 6 * 5 * 5 and all(on_grid(p) for p in g)
    assert min(p.ransac_px for p in g) == 0.0  # the no-rejection bound of the action space
    assert len(parse_grid("10,20:15:1.0,2.0")) == 4
    y = tmp_path / "g.yaml"
    y.write_text(yaml.safe_dump({"grid": {"fast_threshold": [10], "patch_size": [7, 9], "ransac_px": [1.0],
                                          "points": [[20, 15, 2.0], [10, 7, 1.0]]}}))
    pts = parse_grid(str(y))
    assert [(p.fast_threshold, p.patch_size) for p in pts] == [(10, 7), (10, 9), (20, 15)]
    for bad in ("10,20:15", "a:15:1.0", "10:16:1.0", "300:15:1.0"):
        with pytest.raises(UserError, match="--grid"):
            parse_grid(bad)


def _cli(monkeypatch, capsys, *args):
    from vo_rl.cli import main

    monkeypatch.setattr(sys, "argv", ["vo-rl", *map(str, args)])
    with pytest.raises(SystemExit) as e:
        main()
    out, err = capsys.readouterr()
    return e.value.code or 0, out, err


def test_cli_bad_input_is_one_line_before_any_compute(setup, tmp_path, monkeypatch, capsys):
    a_file = tmp_path / "f"
    a_file.write_text("x")
    base = ["headroom", "--data", setup["store"], "--config", setup["config"], "--rates", "10", "--quiet"]
    for extra, needle in ((["--out", a_file], "is a file"), (["--out", tmp_path / "o", "--grid", "1:2"], "--grid"),
                          (["--out", tmp_path / "o", "--rates", "20"], "20 Hz"),
                          (["--out", tmp_path / "o", "--split", "val"], "split")):
        code, out, err = _cli(monkeypatch, capsys, *base, *extra)
        assert code == 2, (extra, err)
        assert needle in err and "Traceback" not in err
        assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o" / "jobs").exists() or not any((tmp_path / "o" / "jobs").iterdir())


def test_cli_runs_and_prints_the_summary(setup, tmp_path, monkeypatch, capsys):
    code, out, err = _cli(monkeypatch, capsys, "headroom", "--data", setup["store"], "--config",
                          setup["config"], "--rates", "10", "--s", "1", "3", "--grid", "10,60:7:0.5",
                          "--reference", "openvins", "--out", tmp_path / "cli", "--quiet", "--no-plots")
    assert code == 0, err
    assert "Regime oracle" in out and "3 jobs run" in out
    rows = list(csv.DictReader((tmp_path / "cli" / "headroom.csv").open()))
    assert {r["s"] for r in rows} == {"1", "3"}
    assert not math.isnan(float(rows[0]["reward_mean"]))


def test_pooled_block_scores_a_pso_result_as_pso_did(setup, tmp_path):
    """--pooled over every rate of the split is PSO's play: a PSO result as a reference gets
    exactly the mean reward PSO's own objective recorded for it."""
    from vo_rl.baselines.pso import PSOConfig, optimise_static
    from vo_rl.evaluation.headroom import headroom

    s20 = make_fixture_store(setup["root"] / "s20", trajectories=1, frames=FRAMES, size=SIZE, rate_hz=20.0)
    stores = (setup["store"], s20)
    pso = tmp_path / "pso.yaml"
    res = optimise_static(list(stores), setup["config"], "train", "test", 3.0,
                          PSOConfig(budget=2, particles=2, seed=SEED, workers=1), pso, progress=False)
    out = headroom(_cfg(setup, tmp_path / "pooled", data=stores, rates_hz=(10.0, 20.0), s=(3.0,), pooled=True,
                        grid="10:7:0.5", references=(str(pso),)), progress=False)
    (b,) = out.report["blocks"]
    assert b["rate_hz"] == 0.0 and b["n_frames"] == 3 * FRAMES
    (ref,) = b["references"].values()
    assert ref["reward_mean"] == pytest.approx(res["reward"], abs=1e-12)
    assert "all rates" in (tmp_path / "pooled" / "headroom.md").read_text()


def test_a_second_writer_of_the_output_folder_is_refused(setup, tmp_path):
    import subprocess

    from vo_data.lock import LockedError
    from vo_rl.evaluation.headroom import headroom

    out = tmp_path / "held"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import time\nfrom vo_data.lock import writer_lock\n"
         f"with writer_lock({str(out)!r}):\n    print('held', flush=True)\n    time.sleep(300)\n"],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(LockedError, match=rf"pid {holder.pid}"):
            headroom(_cfg(setup, out, grid="20:15:2.0", references=()), progress=False)
        assert sorted(p.name for p in out.iterdir()) == [".vo-adapt.lock"]  # nothing written
    finally:
        holder.kill()
        holder.wait()
