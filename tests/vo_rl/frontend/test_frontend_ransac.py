"""Fundamental-matrix RANSAC: outliers rejected, the confidence rule for its iteration count,
and agreement with cv2.findFundamentalMat."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from vo_rl.frontend.ransac import ransac_fundamental

F_PX = 300.0  # focal length used to express pixel thresholds in normalised units


def _two_views(rng: np.random.Generator, n: int, outlier_frac: float, noise_px: float = 0.3):
    """Normalised correspondences of a random 3D cloud seen from two poses, some corrupted."""
    X = np.c_[rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(3, 10, n)]
    R = cv2.Rodrigues(rng.normal(0, 0.05, 3))[0]
    t = np.array([0.4, 0.1, 0.05]) + rng.normal(0, 0.05, 3)
    x1 = X[:, :2] / X[:, 2:]
    Y = X @ R.T + t
    x2 = Y[:, :2] / Y[:, 2:]
    x1 = x1 + rng.normal(0, noise_px / F_PX, x1.shape)
    x2 = x2 + rng.normal(0, noise_px / F_PX, x2.shape)
    E = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]]) @ R
    n_out = int(round(outlier_frac * n))
    out = rng.choice(n, n_out, replace=False)
    # gross outliers: moved 20-60 px across their true epipolar line in view 2
    line = np.c_[x1[out], np.ones(n_out)] @ E.T
    normal = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    sign = rng.choice([-1.0, 1.0], n_out)
    x2[out] += normal * (sign * rng.uniform(20, 60, n_out) / F_PX)[:, None]
    is_out = np.zeros(n, bool)
    is_out[out] = True
    return x1.astype(np.float32), x2.astype(np.float32), is_out, E


def _closed_form(conf: float, w: float, cap: int = 1000) -> int:
    """N = round(log(1 - conf) / log(1 - w^7)), computed here independently, capped."""
    denom = 1.0 - w ** 7
    if denom <= 0.0:
        return 0
    n = math.log(1.0 - conf) / math.log(denom)
    return cap if n >= cap else int(np.rint(n))


@pytest.mark.parametrize("outlier_frac", [0.0, 0.1, 0.3])
def test_outliers_rejected_inliers_kept(outlier_frac):
    rng = np.random.default_rng(7)
    x1, x2, is_out, _ = _two_views(rng, 150, outlier_frac)
    thr = 2.0 / F_PX
    res = ransac_fundamental(x1, x2, thr, 0.999)
    assert not np.any(res.inliers & is_out)  # every gross outlier rejected
    # (noisy) inliers kept; OpenCV, unrefined 7-point models, keeps the same 93 % here
    assert np.mean(res.inliers[~is_out]) >= 0.9
    # the mask is the model's inlier set: larger of the two point-to-epipolar-line distances
    h1 = np.c_[x1, np.ones(len(x1))].astype(np.float64)
    h2 = np.c_[x2, np.ones(len(x2))].astype(np.float64)
    l2, l1 = h1 @ res.F.T, h2 @ res.F
    d = np.maximum(np.abs((h2 * l2).sum(1)) / np.hypot(l2[:, 0], l2[:, 1]),
                   np.abs((h1 * l1).sum(1)) / np.hypot(l1[:, 0], l1[:, 1]))
    margin = np.abs(d - thr) > 1e-6 * thr
    np.testing.assert_array_equal(res.inliers[margin], (d <= thr)[margin])


@pytest.mark.parametrize("conf", [0.9, 0.99, 0.999])
@pytest.mark.parametrize("outlier_frac", [0.05, 0.25, 0.4])
def test_iteration_count_follows_confidence_rule(conf, outlier_frac):
    rng = np.random.default_rng(int(conf * 1000) + int(outlier_frac * 100))
    x1, x2, _, _ = _two_views(rng, 120, outlier_frac)
    res = ransac_fundamental(x1, x2, 2.0 / F_PX, conf)
    w = res.inliers.mean()
    assert res.n_inliers == res.inliers.sum()
    # the loop runs until the budget set by the best model's inlier ratio is used up, and at
    # least until the pass that found that model
    assert res.n_iter == max(res.best_iter + 1, _closed_form(conf, w))


def test_more_confidence_more_iterations_same_seed():
    rng = np.random.default_rng(3)
    x1, x2, _, _ = _two_views(rng, 100, 0.35)
    n = [ransac_fundamental(x1, x2, 2.0 / F_PX, c).n_iter for c in (0.5, 0.9, 0.99, 0.999, 0.9999)]
    assert all(a <= b for a, b in zip(n, n[1:])) and n[0] < n[-1]


def test_deterministic_given_seed():
    rng = np.random.default_rng(11)
    x1, x2, is_out, _ = _two_views(rng, 80, 0.3)
    a = ransac_fundamental(x1, x2, 2.0 / F_PX, 0.999, seed=5)
    b = ransac_fundamental(x1, x2, 2.0 / F_PX, 0.999, seed=5)
    assert a.n_iter == b.n_iter and np.array_equal(a.inliers, b.inliers)
    np.testing.assert_array_equal(a.F, b.F)
    c = ransac_fundamental(x1, x2, 2.0 / F_PX, 0.999, seed=6)
    assert not np.any(c.inliers & is_out)


def test_masks_match_opencv():
    """Same generator, sampler, solver and stopping rule as OpenCV's FM_RANSAC: same inliers."""
    rng = np.random.default_rng(0)
    same = 0
    trials = 40
    for _ in range(trials):
        n = int(rng.integers(15, 200))
        x1, x2, _, _ = _two_views(rng, n, float(rng.uniform(0, 0.45)))
        res = ransac_fundamental(x1, x2, 1.5 / F_PX, 0.999)
        _, m = cv2.findFundamentalMat(x1, x2, cv2.FM_RANSAC, 1.5 / F_PX, 0.999)
        same += np.array_equal(m.ravel().astype(bool), res.inliers)
    assert same >= 0.95 * trials


def test_zero_threshold_is_opencv_fallback():
    rng = np.random.default_rng(2)
    x1, x2, is_out, _ = _two_views(rng, 60, 0.3)
    res = ransac_fundamental(x1, x2, 0.0, 0.999)
    assert res.inliers.all()  # threshold 3 in normalised units accepts everything here
    with pytest.raises(ValueError):
        ransac_fundamental(x1[:7], x2[:7], 0.01)


def test_early_stopped_inlier_count_changes_nothing(monkeypatch):
    """The kernel stops scoring a model once it cannot beat the best one. The same kernel compiled
    around a count that scores every point (written here, OpenCV's computeError + findInliers)
    must give the same iterations, best model, inlier mask and count, also where successive best
    models differ by a single inlier (tight thresholds, many cases)."""
    from numba import njit

    from vo_rl.frontend import ransac

    @njit
    def count_all(m1, m2, f, t_sq, mask, need):
        good = 0
        for i in range(m1.shape[0]):
            x1, y1 = np.float64(m1[i, 0]), np.float64(m1[i, 1])
            x2, y2 = np.float64(m2[i, 0]), np.float64(m2[i, 1])
            a, b, c = f[0] * x1 + f[1] * y1 + f[2], f[3] * x1 + f[4] * y1 + f[5], f[6] * x1 + f[7] * y1 + f[8]
            e2 = (x2 * a + y2 * b + c) ** 2 * (1.0 / (a * a + b * b))
            a, b, c = f[0] * x2 + f[3] * y2 + f[6], f[1] * x2 + f[4] * y2 + f[7], f[2] * x2 + f[5] * y2 + f[8]
            e1 = (x1 * a + y1 * b + c) ** 2 * (1.0 / (a * a + b * b))
            mask[i] = np.float32(e2 if e1 < e2 else e1) <= t_sq
            good += mask[i]
        return good

    monkeypatch.setattr(ransac, "_count_inliers", count_all)
    reference = njit(ransac._ransac_kernel.py_func)  # compiled now, around count_all
    reference(np.zeros((8, 2), np.float32), np.ones((8, 2), np.float32), 0.01, 0.99, 1, np.uint64(1),
              np.zeros(8, np.uint8), np.zeros(9))
    monkeypatch.undo()
    rng = np.random.default_rng(5)
    for _ in range(120):
        n = int(rng.integers(20, 220))
        x1, x2, _, _ = _two_views(rng, n, float(rng.uniform(0, 0.5)), float(rng.uniform(0.3, 1.5)))
        t = float(rng.uniform(0.3, 2.0)) / F_PX
        outs = []
        for kernel in (ransac._ransac_kernel, reference):
            mask, f = np.zeros(n, np.uint8), np.zeros(9)
            outs.append((tuple(map(int, kernel(x1, x2, t, 0.999, 1000, np.uint64(2**64 - 1), mask, f))), mask, f))
        (r_got, m_got, f_got), (r_ref, m_ref, f_ref) = outs
        assert r_got == r_ref
        np.testing.assert_array_equal(m_got, m_ref)
        np.testing.assert_array_equal(f_got, f_ref)
