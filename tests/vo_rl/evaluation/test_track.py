"""`vo-rl track`: per-frame records, the Table IV summary, chunked reading, and end to end on fixtures."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from vo_rl.evaluation import track as T
from vo_rl.scoring import record as R
from vo_rl.scoring.reward import RewardConfig
from vo_rl.scoring.runtime_model import RuntimeModelConfig
from vo_rl.scoring.summary import RECORD_KEYS, SUMMARY_KEYS, summarize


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
    rec = R.frame_record(7, upd, p, flow, mask, (h, w), RewardConfig(), RuntimeModelConfig())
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
    rec = R.frame_record(0, upd, p, None, None, (32, 32), RewardConfig(), RuntimeModelConfig())
    assert rec["epe_px_mean"] is None and rec["feature_age_mean"] is None
    assert rec["r_track"] == pytest.approx(-8.0) and rec["coverage"] == 0.0


def test_jsonl_round_trip(tmp_path):
    recs = [_rec(0, 10), _rec(1, 12, 0.5, 0.2, 1.0)]
    path = R.write_jsonl(tmp_path / "sub" / "r.jsonl", recs)
    assert R.read_jsonl(path) == recs
    assert not list((tmp_path / "sub").glob("*.tmp"))


# ----------------------------------------------------------------------------- on fixture stores
TRAJ = "Fixture/Data_easy/P000"


def _build_store(root, *, size, frames, rate_hz, exposure_ms=None):
    """synth -> convert (-> augment when exposure_ms is given) with the project's own stages."""
    from vo_data.stages.convert import ConvertConfig, convert
    from vo_data.synth.writer import SynthConfig, write_synth

    write_synth(root / "raw", SynthConfig(trajectories=1, frames=frames, size=size, rate_hz=rate_hz,
                                          seed=0), progress=False)
    store = root / "store.zarr"
    convert(root / "raw", store, ConvertConfig(rate_hz=rate_hz), show_progress=False)
    if exposure_ms is not None:
        from vo_data.stages.augment import AugmentConfig, augment

        augment(store, AugmentConfig(exposure_ms=exposure_ms), show_progress=False)
    return str(store)


def _run(store, regime, **kw):
    from vo_data.regimes import Regime
    from vo_rl.frontend.config import FrontendConfig, FrontendParams

    return T.run_track(store, TRAJ, Regime(regime), FrontendParams(20, 15, 2.0), FrontendConfig(),
                       progress=False, **kw)


def test_iter_frames_reads_aligned_chunks(fixture_store):
    import cv2

    from vo_data import store as vstore

    g = vstore.trajectory_group(vstore.open_store(fixture_store), TRAJ)
    frames = list(T.iter_frames(g, "images/nominal", 0, 12))
    assert [f.index for f in frames] == list(range(12))
    assert frames[0].flow_px is None and frames[0].flow_mask is None
    nominal, flow, mask = (np.asarray(g[k][:12]) for k in ("images/nominal", "flow_px", "flow_mask"))
    for f in frames[1:]:
        np.testing.assert_array_equal(f.gray, nominal[f.index])
        np.testing.assert_array_equal(f.flow_px, flow[f.index - 1])
        np.testing.assert_array_equal(f.flow_mask, mask[f.index - 1])
    # the rgb fallback is OpenCV's grey of rgb, which is what the nominal stream holds
    rgb = np.asarray(g["rgb"][5:8])
    for f in T.iter_frames(g, "rgb", 5, 8, prefetch=False):
        np.testing.assert_array_equal(f.gray, cv2.cvtColor(rgb[f.index - 5], cv2.COLOR_RGB2GRAY))


def test_track_cli_end_to_end(fixture_store, tmp_path):
    from typer.testing import CliRunner

    from vo_rl.cli import app

    out, png = tmp_path / "r.jsonl", tmp_path / "r.png"
    res = CliRunner().invoke(app, ["track", fixture_store, "--trajectory", TRAJ, "--regime", "blur",
                                   "--fast-threshold", "20", "--patch-size", "15", "--ransac-px", "2.0",
                                   "--s", "3", "--frames", "15", "--json", str(out), "--plot", str(png)])
    assert res.exit_code == 0, res.output
    assert "Endpoint error" in res.output and "Over-budget frames" in res.output
    recs = R.read_jsonl(out)
    assert [r["frame"] for r in recs] == list(range(15))
    for r in recs:
        assert set(RECORD_KEYS) <= set(r)
        assert (r["fast_threshold"], r["patch_size"], r["ransac_px"]) == (20, 15, 2.0)
        assert r["regime"] == "blur" and r["image_source"] == "images/blur" and r["s"] == 3.0
    assert recs[0]["epe_px_mean"] is None and recs[0]["n_tracked"] == 0
    assert all(r["epe_px_mean"] is not None for r in recs[1:])
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the summary printed is the summary of the records written
    s = summarize(recs)
    assert f"{s['epe_px_mean']:.3f}" in res.output


@pytest.mark.parametrize("args, needle", [
    (["--trajectory", "Fixture/Data_easy/P999"], "no trajectory"),
    (["--trajectory", TRAJ, "--regime", "fog"], "--regime"),
    (["--trajectory", TRAJ, "--patch-size", "16"], "patch_size"),
    (["--trajectory", TRAJ, "--fast-threshold", "300"], "fast_threshold"),
])
def test_track_cli_user_errors(fixture_store, args, needle):
    from typer.testing import CliRunner

    from vo_data.errors import UserError
    from vo_rl.cli import app

    res = CliRunner().invoke(app, ["track", fixture_store, *args])
    assert isinstance(res.exception, UserError) and needle in str(res.exception)


def test_track_user_error_is_one_line_exit_2(fixture_store):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "vo_rl.cli", "track", fixture_store, "--trajectory",
                        "Nope/Data_easy/P000"], capture_output=True, text=True)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "no trajectory" in p.stderr


def test_track_falls_back_to_rgb_with_notice(tmp_path):
    store = _build_store(tmp_path, size=64, frames=6, rate_hz=10.0)
    notices = []
    res = _run(store, "blur", notice=notices.append)
    assert res.source == "rgb" and len(res.records) == 6
    assert len(notices) == 1 and "images/blur" in notices[0] and "rgb" in notices[0]


@pytest.mark.slow
def test_epe_small_on_nominal_and_grows_with_blur_and_noise(tmp_path):
    """EPE of the frontend against the fixture's ray-cast flow, per regime.

    At fixture sizes the paper's 12.5 ms exposure blurs by well under a pixel and changes EPE by
    a few percent, so this store uses a 360-degree shutter at 5 Hz (exposure = frame interval,
    blur ~ the inter-frame motion) to make the blur regime measurably harder.
    """
    store = _build_store(tmp_path, size=128, frames=24, rate_hz=5.0, exposure_ms=200.0)
    epe = {r: _run(store, r).summary["epe_px_mean"] for r in ("nominal", "blur", "blur_noise")}
    assert epe["nominal"] < 0.5
    assert epe["blur"] > 1.05 * epe["nominal"]
    assert epe["blur_noise"] > 1.3 * epe["nominal"] and epe["blur_noise"] > epe["blur"]
