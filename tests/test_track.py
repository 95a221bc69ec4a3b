"""`vo-rl track`: per-frame records, the Table IV summary, chunked reading, and end to end on fixtures."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from vo_rl.reward import RewardConfig
from vo_rl.runtime_model import RuntimeModelConfig
from vo_rl.summary import RECORD_KEYS, SUMMARY_KEYS, summarize
from vo_rl import track as T


def _rec(frame, n_features, epe=None, cov=0.0, age=None, rt=1.0, meas=2.0, over=False, reward=0.0):
    return {"frame": frame, "n_features": n_features, "n_tracked": n_features, "epe_px_mean": epe,
            "epe_px_median": epe, "coverage": cov, "feature_age_mean": age, "n_klt": 0, "n_ransac": 0,
            "N_ransac": 0, "runtime_model_ms": rt, "runtime_measured_ms": meas, "over_budget": over,
            "reward": reward, "fast_threshold": 20, "patch_size": 15, "ransac_px": 2.0}


def test_summary_hand_computed():
    recs = [_rec(0, 150, None, 0.0, None, 1.0, 3.0, False, -8.0),       # initialisation frame
            _rec(1, 5, 1.0, 0.5, 2.0, 2.0, 4.0, True, 0.0),
            _rec(2, 19, 3.0, 0.25, 4.0, 6.0, 5.0, True, 1.0),
            _rec(3, 20, 8.0, 0.75, 9.0, 3.0, 6.0, False, 3.0)]
    s = summarize(recs)
    assert set(s) == set(SUMMARY_KEYS)
    assert s["n_frames"] == 4
    assert s["runtime_ms_mean"] == pytest.approx(3.0) and s["runtime_ms_median"] == pytest.approx(2.5)
    assert s["runtime_measured_ms_mean"] == pytest.approx(4.5)
    # EPE and feature age skip the frame without correspondences
    assert s["epe_px_mean"] == pytest.approx(4.0) and s["epe_px_median"] == pytest.approx(3.0)
    assert s["feature_age_mean"] == pytest.approx(5.0) and s["feature_age_median"] == pytest.approx(4.0)
    assert s["coverage_mean"] == pytest.approx(0.375) and s["coverage_median"] == pytest.approx(0.375)
    assert (s["n_fts_lt8"], s["n_fts_lt20"], s["over_budget_frames"]) == (1, 2, 2)
    assert s["reward_mean"] == pytest.approx(-1.0)


def test_summary_without_correspondences_is_null():
    s = summarize([_rec(0, 0), _rec(1, 3)])
    assert s["epe_px_mean"] is None and s["feature_age_median"] is None
    assert s["n_fts_lt8"] == 2


def _update(pts, prev, ages, n_features=None, **kw):
    pts = np.asarray(pts, float).reshape(-1, 2)
    return SimpleNamespace(pts=pts, prev_pts=np.asarray(prev, float).reshape(-1, 2),
                           ages=np.asarray(ages), ids=np.arange(len(pts)),
                           n_features=len(pts) if n_features is None else n_features,
                           n_tracked=int(np.isfinite(np.asarray(prev, float).reshape(-1, 2)).all(1).sum()),
                           n_klt=kw.get("n_klt", 1000), n_ransac=kw.get("n_ransac", 50),
                           N_ransac=kw.get("N_ransac", 100),
                           timings_s={"klt": 0.001, "ransac": 0.0005, "total": 0.003})


def test_frame_record_keys_and_values():
    h = w = 64
    flow = np.zeros((h, w, 2), np.float32)
    flow[..., 0] = 1.0
    mask = np.zeros((h, w), np.uint8)
    prev = np.array([[10.0, 10.0], [20.0, 30.0], [np.nan, np.nan]])
    pts = np.array([[11.0, 10.0], [21.0, 34.0], [40.0, 40.0]])   # EPE 0 and 4; third is new
    upd = _update(pts, prev, ages=[3, 5, 0])
    p = SimpleNamespace(fast_threshold=20, patch_size=15, ransac_px=2.0)
    rec = T.frame_record(7, upd, p, flow, mask, (h, w), RewardConfig(), RuntimeModelConfig())
    assert set(RECORD_KEYS) <= set(rec)
    assert rec["frame"] == 7 and rec["n_features"] == 3 and rec["n_tracked"] == 2
    assert rec["epe_px_mean"] == pytest.approx(2.0) and rec["epe_px_median"] == pytest.approx(2.0)
    assert rec["feature_age_mean"] == pytest.approx(4.0)          # tracked features only
    assert rec["coverage"] == pytest.approx(2 / 64)
    assert rec["runtime_model_ms"] == pytest.approx(0.6474551)    # Table II by hand
    assert rec["runtime_measured_ms"] == pytest.approx(3.0)
    assert rec["time_klt_ms"] == pytest.approx(1.0)
    assert rec["over_budget"] is False and rec["n_valid"] == 2
    json.dumps(rec, allow_nan=False)


def test_frame_record_first_frame_has_no_correspondences():
    upd = _update([[5.0, 5.0]], [[np.nan, np.nan]], ages=[0], n_klt=0, n_ransac=0, N_ransac=0)
    p = SimpleNamespace(fast_threshold=20, patch_size=15, ransac_px=2.0)
    rec = T.frame_record(0, upd, p, None, None, (32, 32), RewardConfig(), RuntimeModelConfig())
    assert rec["epe_px_mean"] is None and rec["feature_age_mean"] is None
    assert rec["r_track"] == pytest.approx(-8.0) and rec["coverage"] == 0.0


def test_jsonl_round_trip(tmp_path):
    recs = [_rec(0, 10), _rec(1, 12, 0.5, 0.2, 1.0)]
    path = T.write_jsonl(tmp_path / "sub" / "r.jsonl", recs)
    assert T.read_jsonl(path) == recs
    assert not list((tmp_path / "sub").glob("*.tmp"))
