"""Evaluation: the env's observations, identical methods give identical rows, the table is the records'.

Fixture: two 10 Hz and two 20 Hz fixture trajectories (64 px), train split P000, test split P001,
short regime holds so the schedule switches inside a trajectory, and two tiny RL runs
(seeds 0 and 1) trained with ``vo_rl.rl.train``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import shutil

import numpy as np
import pytest
import yaml
from conftest import make_fixture_store

from vo_data.errors import UserError

FRAMES = 16
SIZE = 64
SCHEDULE = {"min_hold": 3, "max_hold": 6}


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    import torch

    from vo_rl.encoder.model import ImageEncoder, save_encoder
    from vo_rl.rl.train import load_train_config, train

    root = tmp_path_factory.mktemp("evaluate")
    s10 = make_fixture_store(root / "s10", trajectories=2, frames=FRAMES, size=SIZE, rate_hz=10.0)
    s20 = make_fixture_store(root / "s20", trajectories=2, frames=FRAMES, size=SIZE, rate_hz=20.0)
    torch.manual_seed(0)
    enc = root / "encoder"
    save_encoder(ImageEncoder(), enc)
    cfg = {"train": {"total_steps": 64, "n_envs": 1, "vec_env": "dummy", "device": "cpu",
                     "checkpoint_every": 64, "encoder": str(enc),
                     "splits": {"train": ["*/P000"], "test": ["*/P001"]},
                     "env": {"loader": {"schedule": SCHEDULE}},
                     "ppo": {"n_steps": 32, "batch_size": 16, "n_epochs": 1, "net_pi": [16],
                             "net_vf": [16]}}}
    config = root / "train.yaml"
    config.write_text(yaml.safe_dump(cfg))
    runs = []
    for seed in (0, 1):
        out = root / "runs" / f"rl_seed{seed}"
        train([s10, s20], load_train_config(config, overrides={"seed": seed}), out, progress=False)
        runs.append(str(out))
    return {"root": root, "s10": s10, "s20": s20, "config": str(config), "encoder": str(enc),
            "runs": runs}


class Replay:
    """A controller replaying fixed actions through vo_rl.scoring.params (as the env maps them)."""

    needs_obs = True

    def __init__(self, actions):
        self.actions = list(actions)
        self.i = 0

    def __call__(self, obs):
        from vo_rl.scoring.params import params_from_action

        a = self.actions[self.i]
        self.i += 1
        return params_from_action(a)


def test_play_builds_the_envs_observations_and_rewards(setup):
    from vo_rl.encoder.model import embed_gray, load_encoder
    from vo_rl.rl.env import EnvConfig, FrontendEnv
    from vo_rl.rl.rollout import play
    from vo_rl.streams.loader import LoaderConfig
    from vo_rl.streams.schedule import ScheduleConfig
    from vo_rl.streams.splits import SplitConfig, resolve_split

    refs = resolve_split([setup["s10"]], SplitConfig(test=("*",)), "test")
    assert len(refs) == 2  # crosses a trajectory boundary
    cfg = EnvConfig(loader=LoaderConfig(shuffle=False, schedule=ScheduleConfig(**SCHEDULE)))
    actions = np.random.default_rng(0).uniform(-1, 1, (2 * FRAMES, 3))
    env = FrontendEnv(refs, cfg, seed=7, encoder_dir=setup["encoder"])
    env_obs, env_rewards, env_regimes = [], [], []
    obs, _ = env.reset(seed=7)
    for a in actions:
        env_obs.append(obs)
        obs, r, term, trunc, info = env.step(a)
        env_rewards.append(r)
        env_regimes.append(info["regime"])
        if trunc:
            obs, _ = env.reset()
    env.close()

    encoder, _ = load_encoder(setup["encoder"])
    seen = []
    recs = play(refs, cfg, 7, Replay(actions), embed=lambda g: embed_gray(encoder, g)[0],
                on_obs=seen.append)
    assert len(seen) == len(env_obs) == len(recs) == 2 * FRAMES
    for mine, theirs in zip(seen, env_obs):
        np.testing.assert_array_equal(mine["obs"], theirs["obs"])
        np.testing.assert_array_equal(mine["priv"], theirs["priv"])
    np.testing.assert_allclose([r["reward"] for r in recs], env_rewards, rtol=0, atol=1e-12)
    assert [r["regime"] for r in recs] == env_regimes
    assert len(set(env_regimes)) > 1  # the schedule really switched


def test_step_params_applies_off_grid_presets_and_records_every_update(setup):
    from vo_rl.frontend.config import FrontendParams
    from vo_rl.rl.env import EnvConfig, FrontendEnv
    from vo_rl.scoring.params import action_from_params, params_from_action
    from vo_rl.scoring.reward import budget_terms
    from vo_rl.streams.splits import SplitConfig, resolve_split

    refs = resolve_split([setup["s10"]], SplitConfig(test=("*",)), "test")
    cfg = EnvConfig(updates_per_step=3)
    params = FrontendParams(20, 15, 2.0)
    assert params_from_action(action_from_params(params)).ransac_px != 2.0  # off the grid
    env = FrontendEnv(refs, cfg, seed=0, encoder_dir=setup["encoder"])
    env.reset(seed=0)
    env.step_params(params)
    _, r, _, _, info = env.step_params(params, records=True)
    env.close()
    recs = info["records"]
    assert [x["frame"] for x in recs] == [3, 4, 5] and info["n_updates"] == 3
    assert all(x["ransac_px"] == 2.0 and x["step"] == 1 for x in recs)
    # the step's reward: tracking and coverage terms averaged over the K updates, runtime summed
    _, r_comp, _ = budget_terms(sum(x["runtime_model_ms"] for x in recs), cfg.reward, cfg.runtime_model)
    expect = np.mean([x["r_track"] for x in recs]) + np.mean([x["r_cov"] for x in recs]) + r_comp
    assert r == pytest.approx(expect, abs=1e-12)


def test_same_seed_same_schedule_other_seed_other_schedule(setup):
    from vo_rl.frontend.config import FrontendParams
    from vo_rl.rl.rollout import StaticController, play
    from vo_rl.rl.train import load_train_config
    from vo_rl.streams.splits import resolve_split

    tc = load_train_config(setup["config"])
    refs = resolve_split([setup["s10"]], tc.splits, "test")
    a = play(refs, tc.env, 3, StaticController(FrontendParams()))
    b = play(refs, tc.env, 3, StaticController(FrontendParams(30, 21, 1.0)))
    c = play(refs, tc.env, 4, StaticController(FrontendParams()))
    assert [r["regime"] for r in a] == [r["regime"] for r in b]
    assert [r["regime"] for r in a] != [r["regime"] for r in c]
    assert [r["frame"] for r in a] == list(range(FRAMES))


@pytest.fixture(scope="module")
def evaluated(setup, tmp_path_factory):
    from vo_rl.baselines.pso import PSOConfig, optimise_static
    from vo_rl.evaluation.evaluate import EvalConfig, evaluate

    pso = setup["root"] / "pso.yaml"
    optimise_static([setup["s10"], setup["s20"]], setup["config"], "train", "train", 1.0,
                    PSOConfig(budget=12, particles=6, seed=0, workers=1), pso, progress=False)
    out = tmp_path_factory.mktemp("results")
    warnings = []
    cfg = EvalConfig(data=(setup["s10"], setup["s20"]),
                     policies=(*setup["runs"], str(pso), "static:openvins", "twin=static:20,15,2.0"),
                     out=str(out), rates_hz=(10.0, 20.0), s=(1.0, 3.0), seed=0,
                     config=setup["config"], workers=1)
    res = evaluate(cfg, progress=False, warn=warnings.append)
    return cfg, res, out, warnings


def _csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_identical_methods_give_identical_rows(evaluated):
    _, res, out, _ = evaluated
    rows = _csv(out / "table.csv")
    for s in ("1", "3"):
        for rate in ("10", "20"):
            block = {r["method"]: r for r in rows if r["s"] == s and r["rate_hz"] == rate}
            assert set(block) == {"rl", "PSO", "openvins", "twin"}
            a, b = dict(block["openvins"]), dict(block["twin"])
            a.pop("method"), b.pop("method")
            assert a == b
    # The records agree frame by frame, apart from the measured wall time.
    ra = [json.loads(x) for x in open(out / "records" / "openvins__s1__10hz.jsonl")]
    rb = [json.loads(x) for x in open(out / "records" / "twin__s1__10hz.jsonl")]
    drop = lambda r: {k: v for k, v in r.items()  # noqa: E731
                      if not (k.startswith("time_") or k in ("runtime_measured_ms", "method", "run"))}
    assert [drop(r) for r in ra] == [drop(r) for r in rb]


def numpy_stats(recs):
    """Table IV columns from raw records with plain numpy (independent of vo_rl.scoring.summary)."""
    def col(k):
        return np.array([r[k] for r in recs if r[k] is not None], dtype=float)
    out = {}
    for name, key in (("runtime_ms", "runtime_model_ms"), ("epe_px", "epe_px_mean"),
                      ("coverage", "coverage"), ("feature_age", "feature_age_mean")):
        v = col(key)
        out[f"{name}_mean"], out[f"{name}_median"] = v.mean(), np.median(v)
    nf = np.array([r["n_features"] for r in recs])
    out["n_fts_lt8"], out["n_fts_lt20"] = np.sum(nf < 8), np.sum(nf < 20)
    out["over_budget_frames"] = np.sum([r["over_budget"] for r in recs])
    out["reward_mean"] = col("reward").mean()
    return out


def test_table_is_recomputable_from_the_records(evaluated, setup):
    from vo_rl.evaluation.table import TABLE_COLUMNS

    _, _, out, _ = evaluated
    with open(out / "table.csv", newline="") as f:
        assert tuple(next(csv.reader(f))) == TABLE_COLUMNS
    rows = _csv(out / "table.csv")
    std = _csv(out / "table_std.csv")
    files = sorted((out / "records").glob("*.jsonl"))
    assert len(files) == 5 * 2 * 2  # runs x s x rates
    by_key: dict = {}
    for f in files:
        recs = [json.loads(x) for x in open(f)]
        r0 = recs[0]
        assert {r["rate_hz"] for r in recs} == {r0["rate_hz"]} and {r["s"] for r in recs} == {r0["s"]}
        assert all(r["trajectory"].endswith("P001") for r in recs)  # test split only
        assert len(recs) == FRAMES
        by_key.setdefault((r0["s"], r0["rate_hz"], r0["method"]), []).append(numpy_stats(recs))
    assert len(rows) == len(by_key) == 4 * 2 * 2
    for row, srow in zip(rows, std):
        stats = by_key[(float(row["s"]), float(row["rate_hz"]), row["method"])]
        for c in TABLE_COLUMNS[3:]:
            vals = np.array([s[c] for s in stats], dtype=float)
            assert float(row[c]) == pytest.approx(vals.mean(), rel=1e-9, abs=1e-12), (row["method"], c)
            if len(stats) > 1:
                assert float(srow[c]) == pytest.approx(vals.std(ddof=1), rel=1e-9, abs=1e-12)
            else:
                assert srow[c] == ""
    assert sum(len(v) == 2 for v in by_key.values()) == 4  # rl: two seeds in every block


def test_outputs_warnings_and_rerun_reuses_records(evaluated):
    from vo_rl.evaluation.evaluate import evaluate

    cfg, res, out, warnings = evaluated
    assert any("rl" in w and "s = 3" in w for w in warnings)  # trained at s = 1 only
    md = (out / "table.md").read_text()
    assert "**" in md and "| 3 | 20 Hz | rl | 2 |" in md
    for name in ("bars.png", "params_s1_10hz.png", "epe_s3_20hz.png"):
        assert (out / "plots" / name).stat().st_size > 10_000
    before = (out / "table.csv").read_bytes()
    res2 = evaluate(cfg, progress=False, warn=lambda m: None)
    meta = json.loads((out / "evaluation.json").read_text())
    assert meta["jobs_run"] == 0 and meta["jobs_reused"] == 20
    assert (out / "table.csv").read_bytes() == before
    # The RL policy's parameters vary with the frame (it sees the image); a static one's do not.
    rl = [json.loads(x) for x in open(out / "records" / "rl_seed0__s1__10hz.jsonl")]
    assert len({(r["fast_threshold"], r["patch_size"], r["ransac_px"]) for r in rl}) > 1
    ov = [json.loads(x) for x in open(out / "records" / "openvins__s1__10hz.jsonl")]
    assert {(r["fast_threshold"], r["patch_size"], r["ransac_px"]) for r in ov} == {(20, 15, 2.0)}


def test_rate_without_data_and_bad_policy_are_user_errors(setup, tmp_path):
    from vo_rl.evaluation.evaluate import EvalConfig, evaluate

    base = dict(data=(setup["s10"],), out=str(tmp_path), config=setup["config"], workers=1)
    with pytest.raises(UserError, match="no trajectories at 40 Hz"):
        evaluate(EvalConfig(policies=("static:openvins",), rates_hz=(10.0, 40.0), **base),
                 progress=False)
    with pytest.raises(UserError, match="not a run directory"):
        evaluate(EvalConfig(policies=(str(tmp_path / "nothing"),), rates_hz=(10.0,), **base),
                 progress=False)
    with pytest.raises(UserError, match="also used by"):
        evaluate(EvalConfig(policies=("static:openvins", "static:openvins"), rates_hz=(10.0,),
                            **base), progress=False)
    assert not (tmp_path / "table.csv").exists()


@pytest.mark.slow
def test_parallel_evaluation_equals_serial(setup, tmp_path):
    from vo_rl.evaluation.evaluate import EvalConfig, evaluate

    tables = []
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        evaluate(EvalConfig(data=(setup["s10"],), policies=(setup["runs"][0], "static:openvins"),
                            out=str(out), rates_hz=(10.0,), s=(1.0,), config=setup["config"],
                            workers=workers, plots=False), progress=False, warn=lambda m: None)
        tables.append((out / "table.csv").read_text())
    assert tables[0] == tables[1]


def test_rebuilt_streams_invalidate_the_records_and_colliding_names_are_refused(setup, tmp_path):
    from vo_data.stages.augment import AugmentConfig, augment
    from vo_rl.evaluation.evaluate import EvalConfig, evaluate

    store = tmp_path / "s10.zarr"
    shutil.copytree(setup["s10"], store)
    out = tmp_path / "eval"
    cfg = EvalConfig(data=(str(store),), policies=("static:openvins",), out=str(out), rates_hz=(10.0,),
                     s=(1.0,), config=setup["config"], workers=1, plots=False)

    def rewards():
        return [json.loads(x)["reward"] for x in open(out / "records" / "openvins__s1__10hz.jsonl")]

    evaluate(cfg, progress=False, warn=lambda m: None)
    before = rewards()
    evaluate(cfg, progress=False, warn=lambda m: None)
    assert json.loads((out / "evaluation.json").read_text())["jobs_reused"] == 1
    # the streams rebuilt at another exposure and noise: the old records are not reused
    augment(str(store), AugmentConfig(exposure_ms=100.0, noise_sigma=0.05), force=True, show_progress=False)
    evaluate(cfg, progress=False, warn=lambda m: None)
    assert json.loads((out / "evaluation.json").read_text())["jobs_run"] == 1
    assert rewards() != before
    # two labels that map to one file name, and one store given twice
    with pytest.raises(UserError, match="file name 'x-y'"):
        evaluate(dataclasses.replace(cfg, policies=("x y=static:openvins", "x-y=static:20,15,2.0")),
                 progress=False)
    with pytest.raises(UserError, match="the same store"):
        evaluate(dataclasses.replace(cfg, data=(str(store), str(tmp_path / "." / "s10.zarr"))),
                 progress=False)


def test_video_per_method_and_trajectory(setup, tmp_path):
    import cv2

    from vo_rl.evaluation.evaluate import EvalConfig, evaluate

    base = dict(data=(setup["s10"],), policies=(setup["runs"][0], "static:openvins"), rates_hz=(10.0,),
                s=(1.0,), config=setup["config"], workers=1, plots=False)
    evaluate(EvalConfig(out=str(tmp_path / "plain"), **base), progress=False, warn=lambda m: None)
    res = evaluate(EvalConfig(out=str(tmp_path / "v"), video=True, **base), progress=False, warn=lambda m: None)
    for run in ("rl_seed0", "openvins"):
        recs = [json.loads(line) for line in
                (tmp_path / "v" / "records" / f"{run}__s1__10hz.jsonl").read_text().splitlines()]
        plain = [json.loads(line) for line in
                 (tmp_path / "plain" / "records" / f"{run}__s1__10hz.jsonl").read_text().splitlines()]

        def untimed(rs):  # wall-clock fields differ between any two plays
            return [{k: v for k, v in r.items() if not (k.startswith("time_") or k == "runtime_measured_ms")}
                    for r in rs]

        assert untimed(recs) == untimed(plain)  # the video does not change the play
        folder = tmp_path / "v" / "videos" / f"{run}__s1__10hz"
        assert json.loads((folder / "videos.json").read_text())["videos"] == ["Fixture_Data_easy_P001.mp4"]
        cap = cv2.VideoCapture(str(folder / "Fixture_Data_easy_P001.mp4"))
        n = 0
        while cap.read()[0]:
            n += 1
        assert n == len([r for r in recs if r["trajectory"] == "Fixture/Data_easy/P001"]) == FRAMES
        assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(10.0)
    again = evaluate(EvalConfig(out=str(tmp_path / "v"), video=True, **base), progress=False,
                     warn=lambda m: None)
    assert json.loads(again.paths["evaluation.json"].read_text())["jobs_run"] == 0
    assert res.paths["table.csv"].is_file()


def test_a_second_writer_of_a_results_or_run_directory_is_refused(setup, tmp_path):
    import subprocess
    import sys

    from vo_data.lock import LockedError
    from vo_rl.evaluation.evaluate import EvalConfig, evaluate
    from vo_rl.rl.train import load_train_config, train

    held = {"results": tmp_path / "results", "run": tmp_path / "run"}
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom vo_data.lock import writer_lock\n"
         f"with writer_lock({str(held['results'])!r}), writer_lock({str(held['run'])!r}):\n"
         "    print('held', flush=True)\n    time.sleep(300)\n"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(LockedError, match=rf"pid {holder.pid}"):
            evaluate(EvalConfig(data=(setup["s10"],), policies=("static:openvins",), out=str(held["results"]),
                                rates_hz=(10.0,), s=(1.0,), config=setup["config"], workers=1, plots=False),
                     progress=False)
        with pytest.raises(LockedError, match="in use by another writer"):
            train([setup["s10"]], load_train_config(setup["config"]), held["run"], progress=False)
        assert sorted(p.name for p in held["results"].iterdir()) == [".vo-adapt.lock"]  # nothing written
    finally:
        holder.kill()
        holder.wait()
    # the holder died (SIGKILL): the OS released its locks, the folder is usable at once
    evaluate(EvalConfig(data=(setup["s10"],), policies=("static:openvins",), out=str(held["results"]),
                        rates_hz=(10.0,), s=(1.0,), config=setup["config"], workers=1, plots=False),
             progress=False, warn=lambda m: None)
    assert (held["results"] / "table.csv").is_file()
