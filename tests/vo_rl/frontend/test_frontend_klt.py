"""The numba pyramidal LK against cv2.calcOpticalFlowPyrLK, and the pyramid against OpenCV's."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from skimage import data

from vo_rl.frontend.klt import track_klt
from vo_rl.frontend.pyramid import build_pyramid, levels_for_window


def _texture(size: int = 128, name: str = "camera") -> np.ndarray:
    img = getattr(data, name)()
    return cv2.resize(img[64:448, 64:448], (size, size), interpolation=cv2.INTER_AREA)


def _warp(img: np.ndarray, shift: tuple[float, float], angle_deg: float = 0.0,
          scale: float = 1.0) -> np.ndarray:
    h, w = img.shape
    m = cv2.getRotationMatrix2D((w / 2, h / 2), angle_deg, scale)
    m[:, 2] += shift
    return cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def _points(img: np.ndarray, n: int = 120) -> np.ndarray:
    pts = cv2.goodFeaturesToTrack(img, n, 0.01, 5, blockSize=5)
    return pts.reshape(-1, 2).astype(np.float32)


def _cv_lk(img0, img1, pts, win, max_level, max_iter=30, eps=0.01):
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, max_iter, eps)
    nxt, st, _ = cv2.calcOpticalFlowPyrLK(img0, img1, pts, pts.copy(), winSize=(win, win),
                                          maxLevel=max_level, criteria=crit,
                                          flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    return nxt.reshape(-1, 2), st.ravel().astype(bool)


def test_pyramid_matches_opencv_and_scharr():
    img = _texture(100, "brick")
    pyr = build_pyramid(img, 5)
    _, ref = cv2.buildOpticalFlowPyramid(img, (3, 3), 5, withDerivatives=False)
    assert pyr.n_levels == len(ref)
    for k, lvl in enumerate(ref):
        np.testing.assert_array_equal(pyr.level(k), lvl)
        gx, gy = pyr.grad(k)
        # OpenCV's calcSharrDeriv: vertical [3, 10, 3] smoothing then horizontal difference
        # (and transposed for y), reflect-101 borders.
        f = np.pad(lvl.astype(np.int32), 1, mode="reflect")
        ex = 3 * (f[:-2, 2:] - f[:-2, :-2]) + 10 * (f[1:-1, 2:] - f[1:-1, :-2]) + 3 * (f[2:, 2:] - f[2:, :-2])
        ey = 3 * (f[2:, :-2] - f[:-2, :-2]) + 10 * (f[2:, 1:-1] - f[:-2, 1:-1]) + 3 * (f[2:, 2:] - f[:-2, 2:])
        np.testing.assert_array_equal(gx, ex)
        np.testing.assert_array_equal(gy, ey)
    # the border around every level: reflect-101 image, zero gradients
    blk = pyr._block(pyr.img, 1)
    p = pyr.pad
    np.testing.assert_array_equal(blk[p:-p, p - 3:p], pyr.level(1)[:, 3:0:-1])
    assert not pyr._block(pyr.gx, 1)[:p].any()


@pytest.mark.parametrize("win", [5, 15, 21, 31])
@pytest.mark.parametrize("motion", [((2.3, -1.7), 0.0, 1.0), ((-4.6, 3.1), 3.0, 1.02),
                                    ((7.5, 5.0), -2.0, 0.98)])
def test_klt_agrees_with_opencv(win, motion):
    img0 = _texture(128, "camera")
    img1 = _warp(img0, *motion)
    pts = _points(img0)
    max_level = levels_for_window(128, 128, win, 5)
    _, ref_pyr = cv2.buildOpticalFlowPyramid(img0, (win, win), 5, withDerivatives=False)
    assert max_level == len(ref_pyr) - 1
    ref, ref_st = _cv_lk(img0, img1, pts, win, 5)
    p0, p1 = build_pyramid(img0, 5), build_pyramid(img1, 5)
    mine, st, iters = track_klt(p0, p1, pts, None, win, max_level)
    assert np.mean(st == ref_st) >= 0.97
    both = st & ref_st
    assert both.sum() >= 0.8 * len(pts)
    err = np.linalg.norm(mine[both] - ref[both], axis=1)
    assert np.mean(err < 0.05) >= 0.95
    assert np.all(iters >= 0) and np.all(iters <= (max_level + 1) * 30)


@pytest.mark.parametrize("max_iter", [1, 2, 4])
def test_iteration_unit_matches_opencv(max_iter):
    """Capping both at k updates per level gives the same positions: one iteration = one update."""
    img0 = _texture(128, "brick")
    img1 = _warp(img0, (3.4, -2.2), 1.0)
    pts = _points(img0)
    ref, ref_st = _cv_lk(img0, img1, pts, 15, 3, max_iter=max_iter)
    mine, st, iters = track_klt(build_pyramid(img0, 5), build_pyramid(img1, 5), pts, None, 15, 3,
                                max_iter=max_iter)
    both = st & ref_st
    err = np.linalg.norm(mine[both] - ref[both], axis=1)
    assert np.mean(err < 0.01) >= 0.95
    assert np.all(iters <= 4 * max_iter)
    assert iters.max() == 4 * max_iter  # some point used every allowed update on every level


def test_iterations_grow_with_motion():
    img0 = _texture(128, "camera")
    pts = _points(img0)
    p0 = build_pyramid(img0, 5)

    def mean_iters(mag, max_level):
        img1 = _warp(img0, (mag, -0.6 * mag))
        _, st, iters = track_klt(p0, build_pyramid(img1, 5), pts, None, 15, max_level)
        return iters[st].mean()

    # zero motion: one (zero) update per level
    assert mean_iters(0.0, 3) == pytest.approx(4.0, abs=0.2)
    assert mean_iters(0.0, 0) == pytest.approx(1.0, abs=0.1)
    # one level: strictly more iterations for every larger motion
    single = [mean_iters(m, 0) for m in (0.0, 0.5, 1.0, 2.0, 5.0)]
    assert all(a < b for a, b in zip(single, single[1:]))
    # pyramid: coarse levels absorb motion, so the growth is slower but still there
    pyr = [mean_iters(m, 3) for m in (0.0, 1.0, 3.0, 16.0)]
    assert all(a < b for a, b in zip(pyr, pyr[1:]))


def test_lost_points_follow_opencv_status():
    img0 = _texture(96, "gravel")
    img1 = _warp(img0, (30.0, 0.0))
    flat = img0.copy()
    flat[:, :40] = 128  # textureless: min-eigenvalue failure
    pts = np.array([[10, 50], [20, 20], [60, 50], [94.5, 40], [200, 50], [-40, 10]], np.float32)
    for a, b in ((flat, img1), (img0, img1)):
        ref, ref_st = _cv_lk(a, b, pts, 15, 2)
        mine, st, _ = track_klt(build_pyramid(a, 5), build_pyramid(b, 5), pts, None, 15, 2)
        np.testing.assert_array_equal(st, ref_st)
    assert not st[4] and not st[5]


def test_klt_agrees_with_opencv_on_fixture_frames():
    synth = pytest.importorskip("vo_data.synth")
    fx = synth.fixture(0, "room", 0, size=128)
    pts_all, ok_all = [], []
    for t0 in (0.5, 2.0):
        g0, g1 = (cv2.cvtColor(fx.render_at(t)[0], cv2.COLOR_RGB2GRAY) for t in (t0, t0 + 0.1))
        g0, g1 = cv2.equalizeHist(g0), cv2.equalizeHist(g1)
        pts = _points(g0, 150)
        ref, ref_st = _cv_lk(g0, g1, pts, 15, 5)
        mine, st, _ = track_klt(build_pyramid(g0, 5), build_pyramid(g1, 5), pts, None, 15,
                                levels_for_window(128, 128, 15, 5))
        both = st & ref_st
        pts_all.append(np.linalg.norm(mine[both] - ref[both], axis=1))
        ok_all.append(st == ref_st)
    err = np.concatenate(pts_all)
    assert len(err) > 100
    assert np.mean(err < 0.05) >= 0.95 and np.mean(np.concatenate(ok_all)) >= 0.97
