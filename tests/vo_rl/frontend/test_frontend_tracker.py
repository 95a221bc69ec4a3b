"""KLTFrontend: track bookkeeping, parameters per update, reset, configs, flow accuracy."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from skimage import data

from vo_data.errors import UserError
from vo_rl.frontend import FrontendConfig, FrontendParams, HistogramMethod, KLTFrontend, load_frontend_preset

SIZE = 128
K = np.array([[64.0, 0, 63.5], [0, 64.0, 63.5], [0, 0, 1]])
SHIFT = np.array([1.3, -0.7])  # px per frame
CONFIGS = Path(__file__).resolve().parents[3] / "configs" / "frontend"


def _base() -> np.ndarray:
    return cv2.resize(data.camera()[32:480, 32:480], (2 * SIZE, 2 * SIZE), interpolation=cv2.INTER_AREA)


def _frame(base: np.ndarray, t: int) -> np.ndarray:
    """Crop of a large texture translated by t * SHIFT (exact sub-pixel warp)."""
    m = np.float32([[1, 0, -(SIZE / 2) + t * SHIFT[0]], [0, 1, -(SIZE / 2) + t * SHIFT[1]]])
    return cv2.warpAffine(base, m, (SIZE, SIZE), flags=cv2.INTER_LINEAR)


CFG = FrontendConfig(num_pts=60, grid_x=4, grid_y=4, min_px_dist=8)
P = FrontendParams(fast_threshold=15, patch_size=15, ransac_px=1.0)


def test_ids_ages_and_flow_over_a_sequence():
    base = _base()
    fe = KLTFrontend(CFG, K)
    prev = None
    for t in range(8):
        r = fe.update(_frame(base, t), P)
        assert r.frame_index == t and r.params == P
        assert r.ids.dtype == np.int64 and r.pts.dtype == np.float32
        assert r.ages.dtype == np.int32 and r.prev_pts.dtype == np.float32
        assert np.all(np.diff(r.ids) > 0)  # unique, ascending (= order of birth)
        if t == 0:
            assert r.detected_on_current and r.n_tracked == 0 and r.n_klt == 0
            assert np.array_equal(r.ids, np.arange(len(r.ids))) and np.all(r.ages == 0)
            assert np.isnan(r.prev_pts).all() and r.n_features == r.n_detected == len(r.ids) > 20
        else:
            assert not r.detected_on_current and r.n_tracked == len(r.ids) > 20
            old = {i: a for i, a in zip(prev.ids, prev.ages)}
            old_pts = {i: p for i, p in zip(prev.ids, prev.pts)}
            new_ids = [i for i in r.ids if i not in old]
            # new ids come from the counter: larger than every id seen before, increasing
            assert all(i > prev.ids.max() for i in new_ids) and new_ids == sorted(new_ids)
            for i, a, pp in zip(r.ids, r.ages, r.prev_pts):
                if i in old:
                    assert a == old[i] + 1
                    np.testing.assert_array_equal(pp, old_pts[i])
                else:
                    assert a == 1  # detected on the previous frame, tracked to this one
            flow = r.pts - r.prev_pts
            assert np.median(np.linalg.norm(flow - SHIFT, axis=1)) < 0.1
            assert r.n_klt >= r.n_features  # at least one update per tracked point
            assert r.N_ransac == r.n_features and r.n_ransac >= 1
            assert r.n_features == r.n_tracked + r.n_lost_klt + r.n_lost_ransac + r.n_lost_border
        assert set(r.timings_s) == {"equalise", "pyramid", "detect", "klt", "ransac", "total"}
        assert r.timings_s["total"] >= sum(v for k, v in r.timings_s.items() if k != "total")
        prev = r


def test_patch_size_change_takes_effect():
    """The window applied at an update is the one passed: positions equal OpenCV's LK run with it."""
    base = _base()
    img0, img1, img2 = (_frame(base, t) for t in (0, 1, 2))
    fe = KLTFrontend(CFG, K)
    fe.update(img0, P)
    results = {}
    for win, img_a, img_b in ((5, img0, img1), (31, img1, img2)):
        r = fe.update(img_b, FrontendParams(15, win, 3.0))
        ea, eb = cv2.equalizeHist(img_a), cv2.equalizeHist(img_b)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
        ref, st, _ = cv2.calcOpticalFlowPyrLK(ea, eb, r.prev_pts, r.prev_pts.copy(), winSize=(win, win),
                                              maxLevel=5, criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        ok = st.ravel() > 0
        err = np.linalg.norm(ref[ok] - r.pts[ok], axis=1)
        assert ok.mean() > 0.95 and np.mean(err < 0.05) >= 0.95
        results[win] = r
    assert results[5].n_klt != results[31].n_klt


def test_fast_threshold_and_ransac_change_take_effect():
    base = _base()
    counts = [KLTFrontend(CFG, K).update(_frame(base, 0), FrontendParams(thr, 15, 2.0)).n_detected
              for thr in (5, 40, 120, 209)]
    assert counts[0] > counts[1] > counts[2] >= counts[3]
    # a tiny RANSAC threshold rejects more of the (slightly noisy) correspondences
    rng = np.random.default_rng(0)
    noisy = [np.clip(_frame(base, t) + rng.normal(0, 6, (SIZE, SIZE)), 0, 255).astype(np.uint8)
             for t in range(2)]
    lost = []
    for rho in (0.02, 3.0):
        fe = KLTFrontend(CFG, K)
        fe.update(noisy[0], P)
        lost.append(fe.update(noisy[1], FrontendParams(15, 15, rho)).n_lost_ransac)
    assert lost[0] > lost[1]


def test_reset_restores_a_fresh_frontend():
    base = _base()
    fe = KLTFrontend(CFG, K)
    for t in range(3):
        fe.update(_frame(base, t), P)
    fe.reset()
    a = fe.update(_frame(base, 5), P)
    b = KLTFrontend(CFG, K).update(_frame(base, 5), P)
    assert a.detected_on_current and a.frame_index == 0
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.pts, b.pts)
    a2 = fe.update(_frame(base, 6), P)
    assert a2.n_tracked > 0 and a2.frame_index == 1


def test_lost_everything_then_redetect_on_current():
    base = _base()
    fe = KLTFrontend(CFG, K)
    fe.update(_frame(base, 0), P)
    flat = np.full((SIZE, SIZE), 127, np.uint8)
    r = fe.update(flat, P)  # a flat frame: (almost) nothing tracked
    assert r.n_tracked < 0.2 * r.n_features and r.n_lost_klt > 0
    r = fe.update(flat, P)  # flat template: every point fails the min-eigenvalue test
    assert r.n_tracked == 0 and len(r.ids) == 0 and r.n_lost_klt == r.n_features
    r2 = fe.update(_frame(base, 2), P)
    assert r2.detected_on_current and len(r2.ids) > 0 and r2.ids.min() > 0


def test_bad_inputs():
    fe = KLTFrontend(CFG, K)
    with pytest.raises(ValueError):
        fe.update(np.zeros((SIZE, SIZE), np.float32), P)
    fe.update(_frame(_base(), 0), P)
    with pytest.raises(ValueError):
        fe.update(np.zeros((64, 64), np.uint8), P)
    with pytest.raises(ValueError):
        KLTFrontend(CFG, np.eye(2))


@pytest.mark.parametrize("kwargs", [dict(fast_threshold=210), dict(fast_threshold=-1),
                                    dict(patch_size=4), dict(patch_size=43), dict(patch_size=1),
                                    dict(ransac_px=-0.1), dict(fast_threshold=2.5),
                                    dict(ransac_px=float("nan"))])
def test_params_validated(kwargs):
    with pytest.raises(UserError):
        FrontendParams(**kwargs)


def test_params_accept_numpy_scalars():
    p = FrontendParams(np.int64(209), np.int32(41), np.float32(0.0))
    assert (p.fast_threshold, p.patch_size, p.ransac_px) == (209, 41, 0.0)
    assert type(p.fast_threshold) is int and type(p.ransac_px) is float


def test_config_defaults_and_presets(tmp_path):
    c = FrontendConfig()
    assert (c.num_pts, c.grid_x, c.grid_y, c.min_px_dist) == (200, 5, 5, 10)
    assert (c.pyr_levels, c.klt_max_iter) == (5, 30)
    assert (c.klt_eps, c.ransac_confidence, c.ransac_min_points) == (0.01, 0.999, 10)
    assert c.histogram is HistogramMethod.HISTOGRAM
    names = sorted(p.stem for p in CONFIGS.glob("*.yaml"))
    assert names == ["euroc", "openvins_default", "tum_vi", "uzhfpv_indoor", "uzhfpv_indoor_45",
                     "uzhfpv_outdoor", "uzhfpv_outdoor_45"]
    cfg, params = load_frontend_preset(CONFIGS / "euroc.yaml")
    assert cfg == FrontendConfig() and params == FrontendParams(20, 15, 2.0)
    cfg, params = load_frontend_preset(CONFIGS / "uzhfpv_outdoor.yaml")
    assert (cfg.min_px_dist, params.fast_threshold) == (15, 25)
    bad = tmp_path / "bad.yaml"
    bad.write_text("frontend:\n  histogram: sharpen\n")
    with pytest.raises(UserError, match="histogram"):
        load_frontend_preset(bad)
    bad.write_text("frontend:\n  num_pts: 20\n")
    with pytest.raises(UserError, match="num_pts"):
        load_frontend_preset(bad)
    bad.write_text("params:\n  patch_size: 16\n")
    with pytest.raises(UserError, match="patch_size"):
        load_frontend_preset(bad)


@pytest.mark.parametrize("method", list(HistogramMethod))
def test_histogram_methods_track(method):
    base = _base()
    fe = KLTFrontend(FrontendConfig(num_pts=60, grid_x=4, grid_y=4, min_px_dist=8, histogram=method), K)
    fe.update(_frame(base, 0), P)
    r = fe.update(_frame(base, 1), P)
    assert r.n_tracked > 20
    assert np.median(np.linalg.norm(r.pts - r.prev_pts - SHIFT, axis=1)) < 0.1


def test_epe_small_on_fixture_frames():
    """Tracked flow against the fixture's analytic flow, bilinearly sampled at prev_pts."""
    synth = pytest.importorskip("vo_data.synth")
    fx = synth.fixture(0, "room", 0, size=128)
    fe = KLTFrontend(FrontendConfig(num_pts=100, grid_x=4, grid_y=4, min_px_dist=8), fx.K)
    params = FrontendParams(10, 15, 2.0)
    errs = []
    for k in range(4):
        t0, t1 = 1.0 + 0.05 * k, 1.05 + 0.05 * k
        T0, T1 = fx.pose_at(t0), fx.pose_at(t1)
        (rgb0, d0), (rgb1, d1) = fx.render(T0), fx.render(T1)
        if k == 0:
            fe.update(cv2.cvtColor(rgb0, cv2.COLOR_RGB2GRAY), params)
        r = fe.update(cv2.cvtColor(rgb1, cv2.COLOR_RGB2GRAY), params)
        flow, mask = fx.flow(T0, T1, d0, d1)
        u = r.prev_pts
        ok = np.ones(len(u), bool)
        for dy in (0, 1):  # drop samples next to invalid flow
            for dx in (0, 1):
                iy = np.clip(np.floor(u[:, 1]).astype(int) + dy, 0, 127)
                ix = np.clip(np.floor(u[:, 0]).astype(int) + dx, 0, 127)
                ok &= mask[iy, ix] == 0
        fu = cv2.remap(flow, u[:, 0].reshape(-1, 1), u[:, 1].reshape(-1, 1), cv2.INTER_LINEAR).reshape(-1, 2)
        errs.append(np.linalg.norm(r.pts - (u + fu), axis=1)[ok])
    e = np.concatenate(errs)
    assert len(e) > 80
    assert np.median(e) < 0.2 and np.mean(e < 1.0) > 0.9
