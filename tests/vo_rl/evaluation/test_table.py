"""Table aggregation against plain-numpy recomputation from synthetic per-frame records."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from vo_rl.evaluation.table import (
    METRIC_COLUMNS,
    TABLE_COLUMNS,
    aggregate,
    best_cells,
    markdown_text,
    summarize_run,
    write_tables,
)


def fake_records(rng: np.random.Generator, n: int, scale: float = 1.0) -> list[dict]:
    recs = []
    for i in range(n):
        epe = None if i == 0 or rng.random() < 0.1 else float(rng.gamma(2.0, scale))
        recs.append({
            "frame": i, "n_features": int(rng.integers(0, 60)), "n_tracked": 0,
            "epe_px_mean": epe, "epe_px_median": epe, "coverage": float(rng.random()),
            "feature_age_mean": None if epe is None else float(rng.uniform(1, 20)),
            "n_klt": 0, "n_ransac": 0, "N_ransac": 0,
            "runtime_model_ms": float(rng.uniform(1, 15) * scale), "runtime_measured_ms": 1.0,
            "over_budget": bool(rng.random() < 0.3), "reward": float(rng.normal()),
            "fast_threshold": 20, "patch_size": 15, "ransac_px": 2.0,
        })
    return recs


def numpy_row(recs: list[dict]) -> dict[str, float]:
    """Table IV statistics from records, written independently of vo_rl.scoring.summary."""
    def col(k):
        return np.array([r[k] for r in recs if r[k] is not None], dtype=float)
    out = {}
    for name, key in (("runtime_ms", "runtime_model_ms"), ("epe_px", "epe_px_mean"),
                      ("coverage", "coverage"), ("feature_age", "feature_age_mean")):
        out[f"{name}_mean"] = col(key).mean()
        out[f"{name}_median"] = np.median(col(key))
    nf = np.array([r["n_features"] for r in recs])
    out["n_fts_lt8"] = float(np.count_nonzero(nf < 8))
    out["n_fts_lt20"] = float(np.count_nonzero(nf < 20))
    out["over_budget_frames"] = float(sum(r["over_budget"] for r in recs))
    out["reward_mean"] = col("reward").mean()
    return out


def test_aggregate_groups_seeds_and_matches_numpy(tmp_path):
    rng = np.random.default_rng(0)
    runs_recs = {("RL", "rl_seed0"): fake_records(rng, 50), ("RL", "rl_seed1"): fake_records(rng, 50),
                 ("RL", "rl_seed2"): fake_records(rng, 50), ("PSO", "pso"): fake_records(rng, 50, 2.0)}
    runs = [summarize_run(r, s=1, rate_hz=20, method=m, run=run) for (m, run), r in runs_recs.items()]
    rows = aggregate(runs, ["PSO", "RL"])
    assert [r.method for r in rows] == ["PSO", "RL"]
    rl = rows[1]
    assert rl.runs == ("rl_seed0", "rl_seed1", "rl_seed2")
    per_seed = [numpy_row(runs_recs[("RL", f"rl_seed{i}")]) for i in range(3)]
    for c in METRIC_COLUMNS:
        vals = np.array([p[c] for p in per_seed])
        assert rl.mean[c] == pytest.approx(vals.mean(), rel=1e-12)
        assert rl.std[c] == pytest.approx(vals.std(ddof=1), rel=1e-12)
        assert rows[0].mean[c] == pytest.approx(numpy_row(runs_recs[("PSO", "pso")])[c], rel=1e-12)
        assert rows[0].std[c] is None

    paths = write_tables(tmp_path, runs, rows)
    with open(paths["table.csv"], newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        body = list(reader)
    assert tuple(header) == TABLE_COLUMNS
    assert [b[:3] for b in body] == [["1", "20", "PSO"], ["1", "20", "RL"]]
    for b, r in zip(body, rows):
        for c, v in zip(TABLE_COLUMNS[3:], b[3:]):
            assert float(v) == pytest.approx(r.mean[c], rel=1e-12)
    md = paths["table.md"].read_text()
    assert "± " in md and md.count("\n| 1 | 20 Hz |") == 2


def test_best_cells_directions_ties_and_among():
    from vo_rl.evaluation.table import RunSummary

    def run(method, **vals):
        v = {c: 1.0 for c in METRIC_COLUMNS}
        v.update(vals)
        return RunSummary(s=1, rate_hz=10, method=method, run=method, n_frames=10, values=v)

    rows = aggregate([run("A", runtime_ms_mean=2.0, coverage_mean=0.5),
                      run("B", runtime_ms_mean=3.0, coverage_mean=0.9),
                      run("C", runtime_ms_mean=1.0, coverage_mean=0.1, epe_px_mean=None)])
    best = best_cells(rows)
    assert (2, "runtime_ms_mean") in best and (1, "coverage_mean") in best
    assert (0, "runtime_ms_mean") not in best and (0, "coverage_mean") not in best
    # Ties are all marked; a None never wins.
    assert {(0, "epe_px_mean"), (1, "epe_px_mean")} <= best and (2, "epe_px_mean") not in best
    among = best_cells(rows, among=["A", "B"])
    assert (0, "runtime_ms_mean") in among and all(i != 2 for i, _ in among)
    md = markdown_text(rows, best)
    assert "**1.000**" in md and "–" in md


def test_blocks_sorted_by_s_then_rate():
    from vo_rl.evaluation.table import RunSummary

    v = {c: 0.0 for c in METRIC_COLUMNS}
    runs = [RunSummary(s=s, rate_hz=r, method="M", run="m", n_frames=1, values=v)
            for s in (3, 1) for r in (40, 10, 20)]
    rows = aggregate(runs)
    assert [(r.s, r.rate_hz) for r in rows] == [(1, 10), (1, 20), (1, 40), (3, 10), (3, 20), (3, 40)]
    assert not any(math.isnan(x) for r in rows for x in r.mean.values())


# ----------------------------------------------------------------------------- RL vs PSO change rows
#: The paper's Table IV, s = 3, 20 Hz (PSO, RL), and the changes its text quotes.
PAPER_S3_20HZ = {"PSO": {"runtime_ms_mean": 2.707, "epe_px_mean": 1.022, "n_fts_lt20": 65.0,
                         "over_budget_frames": 1399.0},
                 "RL": {"runtime_ms_mean": 2.265, "epe_px_mean": 1.027, "n_fts_lt20": 17.0,
                        "over_budget_frames": 947.0}}
PAPER_QUOTED = {"runtime_ms_mean": -16.3, "epe_px_mean": +0.5, "n_fts_lt20": -73.8,
                "over_budget_frames": -32.3}


def _runs(values_by_run):
    from vo_rl.evaluation.table import RunSummary

    out = []
    for (s, rate, method, run), vals in values_by_run.items():
        v = {c: 1.0 for c in METRIC_COLUMNS}
        v.update(vals)
        out.append(RunSummary(s=s, rate_hz=rate, method=method, run=run, n_frames=10, values=v))
    return out


def test_change_rows_reproduce_the_papers_quoted_changes():
    from vo_rl.evaluation.table import change_rows

    rows = aggregate(_runs({(3, 20, m, m): v for m, v in PAPER_S3_20HZ.items()}))
    (ch,) = change_rows(rows, "RL", "PSO")
    for col, quoted in PAPER_QUOTED.items():
        assert round(ch.pct[col], 1) == quoted, col


def test_change_rows_against_numpy_over_seeds_blocks_and_zero_baselines(tmp_path):
    from vo_rl.evaluation.table import change_rows, csv_text, pct_change

    rng = np.random.default_rng(3)
    vals = {}
    for s in (1, 3):
        for rate in (10, 20):
            for seed in range(3):
                vals[(s, rate, "RL", f"rl_seed{seed}")] = {c: float(rng.uniform(-2, 5)) for c in METRIC_COLUMNS}
            vals[(s, rate, "PSO", "pso")] = {c: float(rng.uniform(0.5, 5)) for c in METRIC_COLUMNS}
            vals[(s, rate, "openvins", "openvins")] = {c: 9.0 for c in METRIC_COLUMNS}
    vals[(1, 10, "PSO", "pso")].update(n_fts_lt8=0.0, over_budget_frames=0.0)
    for seed in range(3):
        vals[(1, 10, "RL", f"rl_seed{seed}")].update(n_fts_lt8=0.0, over_budget_frames=float(seed))
    vals[(1, 10, "PSO", "pso")]["reward_mean"] = -2.0   # a negative baseline: sign = direction of RL - PSO
    rows = aggregate(_runs(vals))
    changes = change_rows(rows, "RL", "PSO")
    assert [(c.s, c.rate_hz) for c in changes] == [(1, 10), (1, 20), (3, 10), (3, 20)]
    for ch in changes:
        for col in METRIC_COLUMNS:
            rl = np.mean([vals[(ch.s, ch.rate_hz, "RL", f"rl_seed{k}")][col] for k in range(3)])
            pso = vals[(ch.s, ch.rate_hz, "PSO", "pso")][col]
            if pso == 0:
                expect = 0.0 if rl == 0 else None
                assert ch.pct[col] == expect, col
            else:
                assert ch.pct[col] == pytest.approx((rl - pso) / abs(pso) * 100, rel=1e-12)
    first = changes[0].pct
    assert first["n_fts_lt8"] == 0.0 and first["over_budget_frames"] is None
    assert pct_change(-1.0, -2.0) == pytest.approx(50.0)   # RL's reward is higher: positive
    # CSV: one change row per block right after the block's methods, empty where undefined.
    lines = list(csv.reader(csv_text(rows, "mean", changes).splitlines()))
    assert lines[0] == list(TABLE_COLUMNS)
    methods = [r[2] for r in lines[1:]]
    assert methods == ["RL", "PSO", "openvins", "RL vs PSO [%]"] * 4
    row = dict(zip(TABLE_COLUMNS, lines[4]))
    assert row["over_budget_frames"] == "" and float(row["n_fts_lt8"]) == 0.0
    assert float(row["runtime_ms_mean"]) == pytest.approx(first["runtime_ms_mean"], rel=1e-15)
    md = markdown_text(rows, changes=changes)
    assert md.count("*RL vs PSO [%]*") == 4 and f"{first['runtime_ms_mean']:+.1f} %" in md


def test_no_change_row_without_both_methods():
    from vo_rl.evaluation.table import change_rows

    rows = aggregate(_runs({(1, 10, "RL", "a"): {}, (1, 20, "PSO", "b"): {}}))
    assert change_rows(rows, "RL", "PSO") == []


def test_runs_csv_round_trips_exactly(tmp_path):
    from vo_data.errors import UserError
    from vo_rl.evaluation.table import read_runs_csv

    rng = np.random.default_rng(1)
    runs = [summarize_run(fake_records(rng, 30), s=s, rate_hz=20, method="RL", run=f"r{s}") for s in (1, 3)]
    paths = write_tables(tmp_path, runs, aggregate(runs))
    back = read_runs_csv(paths["table_runs.csv"])
    assert back == runs
    (tmp_path / "bad.csv").write_text("s,rate_hz\n1,2\n")
    with pytest.raises(UserError, match="bad.csv: columns"):
        read_runs_csv(tmp_path / "bad.csv")
