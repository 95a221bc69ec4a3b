"""Learning curves: the tensorboard reader against event files written with known values."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest
import yaml

from vo_data.errors import UserError


def write_events(log_dir, points, wall0):
    """Write ``{tag: [(step, value)]}`` with torch's SummaryWriter (what SB3 uses), wall times from wall0."""
    from torch.utils.tensorboard import SummaryWriter

    w = SummaryWriter(log_dir=str(log_dir))
    for tag, series in points.items():
        for i, (step, value) in enumerate(series):
            w.add_scalar(tag, value, global_step=step, walltime=wall0 + i)
    w.close()


def make_run(root, name, s, seed, points_per_file):
    run = root / name
    (run / "tb" / "PPO_0").mkdir(parents=True)
    (run / "config.yaml").write_text(yaml.safe_dump({"seed": seed, "env": {"reward": {"s": s}}}))
    for wall0, points in points_per_file:
        write_events(run / "tb" / "PPO_0", points, wall0)
    return run


def f(step, k=0.0):
    return float(np.sin(step / 100.0) + k)


def test_reader_returns_the_written_values_and_resume_replaces_the_redone_part(tmp_path):
    from vo_rl.evaluation.curves import read_scalars

    steps = list(range(64, 641, 64))
    original = {"reward/reward": [(t, f(t)) for t in steps],
                "reward/reward_blur": [(t, f(t, 1.0)) for t in steps]}
    # The resumed session restarts at 384 (its checkpoint) with other values. Written FIRST (so its
    # file name sorts first) but with later wall times: the merge must follow wall time.
    resumed = {"reward/reward": [(t, f(t, 10.0)) for t in range(384, 769, 64)]}
    run = make_run(tmp_path, "rl_seed0", 1.0, 0, [(2000.0, resumed), (1000.0, original)])
    got = read_scalars(run / "tb", ["reward/reward", "reward/reward_blur", "reward/nope"])
    assert set(got) == {"reward/reward", "reward/reward_blur"}
    t, v = got["reward/reward"]
    expect = [(s, f(s)) for s in steps if s < 384] + [(s, f(s, 10.0)) for s in range(384, 769, 64)]
    assert t.tolist() == [s for s, _ in expect]
    np.testing.assert_allclose(v, [x for _, x in expect], rtol=1e-6)   # event files hold float32
    t, v = got["reward/reward_blur"]
    assert t.tolist() == steps
    np.testing.assert_allclose(v, [f(s, 1.0) for s in steps], rtol=1e-6)


def test_curves_csv_mean_over_seeds_and_plot(tmp_path):
    from vo_rl.evaluation.curves import write_curves

    steps = [128, 256, 384]
    runs = []
    for seed in range(3):
        pts = {"reward/reward": [(t, f(t, seed)) for t in steps],
               "reward/reward_nominal": [(t, 0.5 * seed + t / 1000) for t in steps],
               "reward/reward_blur_noise": [(t, -seed) for t in steps[: 2 + (seed > 0)]]}
        runs.append(make_run(tmp_path, f"rl_s3_seed{seed}", 3.0, seed, [(1000.0, pts)]))
    paths = write_curves(runs, tmp_path / "out")
    assert paths["learning_curves_s3.png"].stat().st_size > 1000
    rows = list(csv.DictReader(io.StringIO(paths["learning_curves.csv"].read_text())))
    mean = {(r["regime"], int(r["transitions"])): float(r["reward"]) for r in rows if r["run"] == "mean"}
    for t in steps:
        assert mean[("all", t)] == pytest.approx(np.mean([f(t, k) for k in range(3)]), rel=1e-6)
        assert mean[("nominal", t)] == pytest.approx(np.mean([0.5 * k + t / 1000 for k in range(3)]), rel=1e-6)
    # seed 0 logged blur_noise at two steps only: the mean is over the steps every seed has
    assert sorted(t for reg, t in mean if reg == "blur_noise") == [128, 256]
    assert not any(r["regime"] == "blur" for r in rows)
    per_run = [r for r in rows if r["run"] == "rl_s3_seed1" and r["regime"] == "all"]
    assert [int(r["transitions"]) for r in per_run] == steps and all(r["s"] == "3" and r["seed"] == "1"
                                                                     for r in per_run)


def test_missing_logs_are_one_clear_error(tmp_path):
    from vo_rl.evaluation.curves import read_scalars, run_curves

    (tmp_path / "run").mkdir()
    with pytest.raises(UserError, match="no tensorboard event files"):
        read_scalars(tmp_path / "run" / "tb", ["reward/reward"])
    with pytest.raises(UserError, match="no config.yaml"):
        run_curves(tmp_path / "run")
