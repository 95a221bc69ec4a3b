"""Fundamental-matrix RANSAC that counts its iterations (numba).

Written by hand because ``cv2.findFundamentalMat`` does not report how many iterations it ran
(n_ransac in the paper's runtime model). It follows OpenCV's ``FM_RANSAC`` path step by step:

* OpenCV's random generator (multiply-with-carry, state re-seeded at every call, by default
  to OpenCV's fixed ``(uint64)-1``), 7 distinct indices per sample drawn with
  ``rng.uniform(0, n)``, a sample rejected and redrawn (up to 10000 times) when its 7th point is
  collinear with two others in either image;
* the normalised 7-point solver (1 or 3 real roots of the cubic det constraint, each
  F scaled to F[2, 2] = 1);
* the error of a correspondence is the larger of its two squared point-to-epipolar-line
  distances, inlier when <= threshold**2 (float32 comparison, as OpenCV);
* a model replaces the best one only with strictly more inliers (and at least 7), and then the
  iteration budget becomes ``N = round(log(1 - conf) / log(1 - w**7))`` for the new inlier
  ratio w, capped by the current budget (OpenCV's ``RANSACUpdateNumIters``).

An iteration is one pass of the sampling loop, degenerate samples included; ``n_iter`` is the
number of passes executed. Given the same inputs and seed the result is bit-identical; the
inlier masks agree with OpenCV's except for the rare sample whose 7-point solution differs in
the last bits (the null space comes from Gauss-Jordan elimination instead of OpenCV's SVD).
OpenCV switches to LMedS below 15 points; this kernel always runs RANSAC.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

MODEL_POINTS = 7
_FLT_EPSILON = 1.1920928955078125e-07
_DBL_EPSILON = 2.220446049250313e-16


@njit(cache=True, nogil=True)
def _rng_uniform(state, n):
    """OpenCV RNG::uniform(0, n): one MWC step, then (unsigned)state % n."""
    s = state[0]
    s = (s & np.uint64(0xFFFFFFFF)) * np.uint64(4164903690) + (s >> np.uint64(32))
    state[0] = s
    return np.int64((s & np.uint64(0xFFFFFFFF)) % np.uint64(n))


@njit(cache=True, nogil=True)
def _collinear_last(p, idx, count):
    """OpenCV haveCollinearPoints: is point idx[count-1] on a line through two earlier ones?"""
    i = count - 1
    xi = np.float64(p[idx[i], 0])
    yi = np.float64(p[idx[i], 1])
    for j in range(i):
        dx1 = np.float64(p[idx[j], 0]) - xi
        dy1 = np.float64(p[idx[j], 1]) - yi
        for k in range(j):
            dx2 = np.float64(p[idx[k], 0]) - xi
            dy2 = np.float64(p[idx[k], 1]) - yi
            if abs(dx2 * dy1 - dy2 * dx1) <= _FLT_EPSILON * (abs(dx1) + abs(dy1) + abs(dx2) + abs(dy2)):
                return True
    return False


@njit(cache=True, nogil=True)
def _solve_cubic(c0, c1, c2, c3, roots):
    """Real roots of c0 x^3 + c1 x^2 + c2 x + c3 (OpenCV solveCubic); returns their count."""
    if c0 == 0.0:
        if c1 == 0.0:
            if c2 == 0.0:
                return 0
            roots[0] = -c3 / c2
            return 1
        d = c2 * c2 - 4.0 * c1 * c3
        if d < 0.0:
            return 0
        d = math.sqrt(d)
        q1 = (-c2 + d) * 0.5
        q2 = (c2 + d) * -0.5
        if abs(q1) > abs(q2):
            roots[0] = q1 / c1
            roots[1] = c3 / q1
        else:
            roots[0] = q2 / c1
            roots[1] = c3 / q2
        return 2 if d > 0.0 else 1
    a1 = c1 / c0
    a2 = c2 / c0
    a3 = c3 / c0
    q = (a1 * a1 - 3.0 * a2) * (1.0 / 9.0)
    r = (a1 * (2.0 * a1 * a1 - 9.0 * a2) + 27.0 * a3) * (1.0 / 54.0)
    qcubed = q * q * q
    d = (a1 * a1 * (a2 * a2 - 4.0 * a1 * a3) + 2.0 * a2 * (9.0 * a1 * a3 - 2.0 * a2 * a2)
         - 27.0 * a3 * a3) * (1.0 / 108.0)
    if d > 0.0:
        theta = math.acos(max(-1.0, min(1.0, r / math.sqrt(qcubed))))
        sq = math.sqrt(q)
        t0 = -2.0 * sq
        t1 = theta * (1.0 / 3.0)
        t2 = a1 * (1.0 / 3.0)
        roots[0] = t0 * math.cos(t1) - t2
        roots[1] = t0 * math.cos(t1 + 2.0 * math.pi / 3.0) - t2
        roots[2] = t0 * math.cos(t1 + 4.0 * math.pi / 3.0) - t2
        return 3
    if d == 0.0:
        if r >= 0.0:
            x0 = -2.0 * r ** (1.0 / 3.0) - a1 / 3.0
            x1 = r ** (1.0 / 3.0) - a1 / 3.0
        else:
            x0 = 2.0 * (-r) ** (1.0 / 3.0) - a1 / 3.0
            x1 = -((-r) ** (1.0 / 3.0)) - a1 / 3.0
        roots[0] = x0
        if x0 == x1:
            return 1
        roots[1] = x1
        return 2
    d = math.sqrt(-d)
    e = (d + abs(r)) ** (1.0 / 3.0)
    if r > 0.0:
        e = -e
    roots[0] = (e + q / e) - a1 * (1.0 / 3.0)
    return 1


@njit(cache=True, nogil=True)
def _null_space_7x9(a, f1, f2):
    """Basis (f1, f2) of the null space of a (7, 9) matrix by Gauss-Jordan with full pivoting.

    Cheaper than OpenCV's SVD; any basis of the same 2-D space spans the same pencil of
    fundamental matrices, so the 7-point solutions are the same. False if rank < 7.
    """
    cols = np.arange(9)
    for r in range(7):
        best = 0.0
        pr = r
        pc = r
        for i in range(r, 7):
            for j in range(r, 9):
                v = abs(a[i, j])
                if v > best:
                    best = v
                    pr = i
                    pc = j
        if best < 1e-12:
            return False
        if pr != r:
            for j in range(9):
                t = a[r, j]
                a[r, j] = a[pr, j]
                a[pr, j] = t
        if pc != r:
            for i in range(7):
                t = a[i, r]
                a[i, r] = a[i, pc]
                a[i, pc] = t
            t = cols[r]
            cols[r] = cols[pc]
            cols[pc] = t
        inv = 1.0 / a[r, r]
        for j in range(r, 9):
            a[r, j] *= inv
        for i in range(7):
            if i != r and a[i, r] != 0.0:
                m = a[i, r]
                for j in range(r, 9):
                    a[i, j] -= m * a[r, j]
    # a = [I | B] in permuted columns; null vectors: x_free = e_k, x_pivot = -B[:, k]
    n1 = 0.0
    n2 = 0.0
    for i in range(7):
        f1[cols[i]] = -a[i, 7]
        f2[cols[i]] = -a[i, 8]
    f1[cols[7]] = 1.0
    f1[cols[8]] = 0.0
    f2[cols[7]] = 0.0
    f2[cols[8]] = 1.0
    for i in range(9):
        n1 += f1[i] * f1[i]
        n2 += f2[i] * f2[i]
    n1 = 1.0 / np.sqrt(n1)
    n2 = 1.0 / np.sqrt(n2)
    for i in range(9):
        f1[i] *= n1
        f2[i] *= n2
    return True


@njit(cache=True, nogil=True)
def _seven_point(m1, m2, idx, out):
    """Normalised 7-point algorithm on m1[idx], m2[idx]; writes up to 3 F (row-major) to out."""
    c1x = 0.0
    c1y = 0.0
    c2x = 0.0
    c2y = 0.0
    for i in range(7):
        c1x += np.float64(m1[idx[i], 0])
        c1y += np.float64(m1[idx[i], 1])
        c2x += np.float64(m2[idx[i], 0])
        c2y += np.float64(m2[idx[i], 1])
    c1x /= 7.0
    c1y /= 7.0
    c2x /= 7.0
    c2y /= 7.0
    s1 = 0.0
    s2 = 0.0
    for i in range(7):
        s1 += math.hypot(np.float64(m1[idx[i], 0]) - c1x, np.float64(m1[idx[i], 1]) - c1y)
        s2 += math.hypot(np.float64(m2[idx[i], 0]) - c2x, np.float64(m2[idx[i], 1]) - c2y)
    s1 /= 7.0
    s2 /= 7.0
    if s1 < _FLT_EPSILON or s2 < _FLT_EPSILON:
        return 0
    s1 = math.sqrt(2.0) / s1
    s2 = math.sqrt(2.0) / s2
    a = np.empty((7, 9))
    for i in range(7):
        x0 = (np.float64(m1[idx[i], 0]) - c1x) * s1
        y0 = (np.float64(m1[idx[i], 1]) - c1y) * s1
        x1 = (np.float64(m2[idx[i], 0]) - c2x) * s2
        y1 = (np.float64(m2[idx[i], 1]) - c2y) * s2
        a[i, 0] = x1 * x0
        a[i, 1] = x1 * y0
        a[i, 2] = x1
        a[i, 3] = y1 * x0
        a[i, 4] = y1 * y0
        a[i, 5] = y1
        a[i, 6] = x0
        a[i, 7] = y0
        a[i, 8] = 1.0
    f1 = np.empty(9)
    f2 = np.empty(9)
    if not _null_space_7x9(a, f1, f2):
        return 0
    for i in range(9):
        f1[i] -= f2[i]
    t0 = f2[4] * f2[8] - f2[5] * f2[7]
    t1 = f2[3] * f2[8] - f2[5] * f2[6]
    t2 = f2[3] * f2[7] - f2[4] * f2[6]
    c3 = f2[0] * t0 - f2[1] * t1 + f2[2] * t2
    c2 = (f1[0] * t0 - f1[1] * t1 + f1[2] * t2
          - f1[3] * (f2[1] * f2[8] - f2[2] * f2[7]) + f1[4] * (f2[0] * f2[8] - f2[2] * f2[6])
          - f1[5] * (f2[0] * f2[7] - f2[1] * f2[6]) + f1[6] * (f2[1] * f2[5] - f2[2] * f2[4])
          - f1[7] * (f2[0] * f2[5] - f2[2] * f2[3]) + f1[8] * (f2[0] * f2[4] - f2[1] * f2[3]))
    t0 = f1[4] * f1[8] - f1[5] * f1[7]
    t1 = f1[3] * f1[8] - f1[5] * f1[6]
    t2 = f1[3] * f1[7] - f1[4] * f1[6]
    c1 = (f2[0] * t0 - f2[1] * t1 + f2[2] * t2
          - f2[3] * (f1[1] * f1[8] - f1[2] * f1[7]) + f2[4] * (f1[0] * f1[8] - f1[2] * f1[6])
          - f2[5] * (f1[0] * f1[7] - f1[1] * f1[6]) + f2[6] * (f1[1] * f1[5] - f1[2] * f1[4])
          - f2[7] * (f1[0] * f1[5] - f1[2] * f1[3]) + f2[8] * (f1[0] * f1[4] - f1[1] * f1[3]))
    c0 = f1[0] * t0 - f1[1] * t1 + f1[2] * t2
    roots = np.zeros(3)
    n = _solve_cubic(c0, c1, c2, c3, roots)
    fm = np.empty(9)
    tmp = np.empty((3, 3))
    t1 = np.zeros((3, 3))
    t2 = np.zeros((3, 3))
    t1[0, 0] = s1
    t1[1, 1] = s1
    t1[0, 2] = -s1 * c1x
    t1[1, 2] = -s1 * c1y
    t1[2, 2] = 1.0
    t2[0, 0] = s2
    t2[1, 1] = s2
    t2[0, 2] = -s2 * c2x
    t2[1, 2] = -s2 * c2y
    t2[2, 2] = 1.0
    for kk in range(n):
        lam = roots[kk]
        mu = 1.0
        s = f1[8] * lam + f2[8]
        if abs(s) > _DBL_EPSILON:
            mu = 1.0 / s
            lam *= mu
            fm[8] = 1.0
        else:
            fm[8] = 0.0
        for i in range(8):
            fm[i] = f1[i] * lam + f2[i] * mu
        # de-normalise: F = T2^T fm T1, Tk = [[s, 0, -s cx], [0, s, -s cy], [0, 0, 1]]
        for r in range(3):
            for c in range(3):
                tmp[r, c] = fm[r * 3 + c] * t1[c, c] if c < 2 else (
                    fm[r * 3] * t1[0, 2] + fm[r * 3 + 1] * t1[1, 2] + fm[r * 3 + 2])
        o = out[kk]
        for r in range(3):
            for c in range(3):
                o[r * 3 + c] = t2[0, r] * tmp[0, c] + t2[1, r] * tmp[1, c] + t2[2, r] * tmp[2, c]
        if abs(o[8]) > _FLT_EPSILON:
            inv = 1.0 / o[8]
            for i in range(9):
                o[i] *= inv
    return n


@njit(cache=True, nogil=True)
def _count_inliers(m1, m2, f, t_sq, mask, need):
    """OpenCV FM computeError + findInliers: writes mask, returns the inlier count.

    Stops as soon as the count can no longer exceed ``need`` (the count a model must beat to
    replace the best one): the model is then rejected, as OpenCV rejects it after counting every
    point, and the partial ``mask`` is never used. Same result, fewer points scored.
    """
    n = m1.shape[0]
    good = 0
    for i in range(n):
        if good + (n - i) <= need:
            return good
        x1 = np.float64(m1[i, 0])
        y1 = np.float64(m1[i, 1])
        x2 = np.float64(m2[i, 0])
        y2 = np.float64(m2[i, 1])
        a = f[0] * x1 + f[1] * y1 + f[2]
        b = f[3] * x1 + f[4] * y1 + f[5]
        c = f[6] * x1 + f[7] * y1 + f[8]
        s2 = 1.0 / (a * a + b * b)
        d2 = x2 * a + y2 * b + c
        a = f[0] * x2 + f[3] * y2 + f[6]
        b = f[1] * x2 + f[4] * y2 + f[7]
        c = f[2] * x2 + f[5] * y2 + f[8]
        s1 = 1.0 / (a * a + b * b)
        d1 = x1 * a + y1 * b + c
        e1 = d1 * d1 * s1
        e2 = d2 * d2 * s2
        err = np.float32(e2 if e1 < e2 else e1)
        ok = err <= t_sq
        mask[i] = 1 if ok else 0
        good += 1 if ok else 0
    return good


@njit(cache=True, nogil=True)
def _update_num_iters(p, ep, model_points, max_iters):
    """OpenCV RANSACUpdateNumIters."""
    p = min(max(p, 0.0), 1.0)
    ep = min(max(ep, 0.0), 1.0)
    num = max(1.0 - p, 2.2250738585072014e-308)
    denom = 1.0 - (1.0 - ep) ** model_points
    if denom < 2.2250738585072014e-308:
        return 0
    num = math.log(num)
    denom = math.log(denom)
    if denom >= 0.0 or -num >= max_iters * (-denom):
        return max_iters
    return np.int64(np.rint(num / denom))


@njit(cache=True, nogil=True)
def _ransac_kernel(m1, m2, threshold, confidence, max_iters, seed, best_mask, best_f):
    """Returns (n_iter, best_count, best_iter); best_mask/best_f written in place."""
    n = m1.shape[0]
    state = np.empty(1, np.uint64)
    state[0] = seed if seed != np.uint64(0) else np.uint64(0xFFFFFFFF)
    t_sq = np.float32(threshold * threshold)
    niters = max(max_iters, 1)
    max_good = 0
    best_iter = -1
    idx = np.empty(7, np.int64)
    models = np.empty((3, 9))
    mask = np.empty(n, np.uint8)
    passes = 0
    it = 0
    while it < niters:
        found = False
        for _attempt in range(10000):
            for i in range(7):
                while True:
                    v = _rng_uniform(state, n)
                    dup = False
                    for q in range(i):
                        if idx[q] == v:
                            dup = True
                            break
                    if not dup:
                        break
                idx[i] = v
            if not _collinear_last(m1, idx, 7) and not _collinear_last(m2, idx, 7):
                found = True
                break
        if not found:
            break
        passes += 1
        nm = _seven_point(m1, m2, idx, models)
        for k in range(nm):
            need = max(max_good, MODEL_POINTS - 1)
            good = _count_inliers(m1, m2, models[k], t_sq, mask, need)
            if good > need:
                best_mask[:] = mask
                best_f[:] = models[k]
                max_good = good
                best_iter = it
                niters = _update_num_iters(confidence, (n - good) / n, MODEL_POINTS, niters)
        it += 1
    return passes, max_good, best_iter


@dataclass(frozen=True)
class RansacResult:
    """Outcome of one fundamental-matrix RANSAC.

    Attributes:
        inliers: (N,) bool, inliers of the best model (all False when no model was found).
        F: (3, 3) float64 best fundamental matrix with x2^T F x1 = 0 (NaN when none).
        n_iter: sampling-loop passes executed (the paper's n_ransac).
        n_inliers: inliers of the best model.
        best_iter: pass index (0-based) at which the best model was found, -1 if none.
    """

    inliers: np.ndarray
    F: np.ndarray
    n_iter: int
    n_inliers: int
    best_iter: int


def ransac_fundamental(pts1: np.ndarray, pts2: np.ndarray, threshold: float,
                       confidence: float = 0.999, max_iters: int = 1000,
                       seed: int = -1) -> RansacResult:
    """RANSAC fundamental matrix between (N, 2) point sets, counting its iterations.

    Args:
        pts1, pts2: (N, 2) corresponding points (any float dtype; used as float32 like OpenCV),
            N >= 8.
        threshold: max point-to-epipolar-line distance of an inlier, in the units of the points
            (<= 0: OpenCV's fallback 3).
        confidence: in (0, 1) (outside: OpenCV's fallback 0.99).
        max_iters: iteration cap.
        seed: generator state (taken modulo 2**64; -1 is OpenCV's fixed state).
    """
    m1 = np.ascontiguousarray(pts1, dtype=np.float32).reshape(-1, 2)
    m2 = np.ascontiguousarray(pts2, dtype=np.float32).reshape(-1, 2)
    if m1.shape != m2.shape:
        raise ValueError(f"point sets differ in shape: {m1.shape} vs {m2.shape}")
    n = m1.shape[0]
    if n <= MODEL_POINTS:
        raise ValueError(f"need at least {MODEL_POINTS + 1} correspondences, got {n}")
    if threshold <= 0:
        threshold = 3.0
    if not (_DBL_EPSILON <= confidence <= 1 - _DBL_EPSILON):
        confidence = 0.99
    mask = np.zeros(n, np.uint8)
    f = np.full(9, np.nan)
    passes, good, best_iter = _ransac_kernel(m1, m2, float(threshold), float(confidence),
                                             int(max_iters), np.uint64(int(seed) % 2**64), mask, f)
    return RansacResult(mask.astype(bool), f.reshape(3, 3), int(passes), int(good), int(best_iter))
