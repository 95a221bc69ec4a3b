"""Pyramidal Lucas-Kanade tracking that counts its iterations (numba).

Written by hand because ``cv2.calcOpticalFlowPyrLK`` does not report iteration counts, which
the paper's runtime model needs (n_klt). The kernel follows OpenCV's ``LKTrackerInvoker``
arithmetic so that both agree to a small fraction of a pixel:

* per point and level, a window template of the previous level and its Scharr gradients,
  sampled bilinearly with 14-bit integer weights and OpenCV's descaling (intensities kept x32);
* the 2x2 structure tensor; a point whose minimum eigenvalue / (win*win) (after OpenCV's 2**-20
  scaling) is below ``min_eig``, or whose determinant is < FLT_EPSILON, or whose window leaves
  the padded level, is skipped at that level and *lost only if that happens at level 0*;
* Gauss-Newton updates on the next level, stopping after ``max_iter`` updates, when the step
  is <= ``eps`` px (COUNT|EPS), or on a +/- oscillation (then half the last step is undone);
* coarse-to-fine from ``max_level`` with the initial guess scaled down (USE_INITIAL_FLOW), the
  estimate doubled from level to level.

One iteration is one computed update; ``iters[i]`` sums them over all levels for point i.

Speed: the window loops run in float32 on integer values (exact for the intensities; sums are
float like OpenCV's) with ``fastmath`` so LLVM vectorises them, in fixed chunks of 16 pixels
(a window row of ``win`` px is padded to a multiple of 16 with zero-gradient lanes), into
buffers allocated once per call; the previous frame's pyramid and gradients come prebuilt.
The window loops index the flat buffers with unsigned integers (a window's first pixel is never
left of its level's padded block, since the pad exceeds the window): numba then emits no
negative-index wraparound, and no array view per 16-pixel chunk, which cost more than the
chunk's arithmetic (KLT calls -5 % at a 15 px window, -14 to -25 % at 21-41 px, where a row
takes two or three chunks; the same results to the bit; docs/frontend.md).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from vo_rl.frontend.pyramid import Pyramid

LANES = 16  # window rows are processed in chunks of 16 pixels (one AVX-512 / two AVX2 vectors)


@njit(cache=True, nogil=True, inline="always")
def _bilerp_fixed(p00, p01, p10, p11, w00, w01, w10, w11, rnd, scale):
    """OpenCV's fixed-point bilinear sample: weighted sum of the 4 neighbours, rounded and scaled down."""
    return np.floor((np.float32(p00) * w00 + np.float32(p01) * w01
                     + np.float32(p10) * w10 + np.float32(p11) * w11 + rnd) * scale)


@njit(cache=True, nogil=True, fastmath=True)
def _template(img, gx, gy, r00, s, win, wp, w00, w01, w10, w11, lane_mask, tmpl, tgx, tgy):
    """Bilinear window of the previous level (x32) and its gradients; structure-tensor sums.

    Rows are stored with stride ``wp`` (win rounded up to LANES); lanes past ``win`` get zero
    gradients so they add nothing to any sum. Integer-valued float32 arithmetic reproduces
    OpenCV's fixed point: 14-bit integer weights, intensity sums below 2**24 (exact), floor
    descaling.
    """
    r9 = np.float32(256.0)
    s9 = np.float32(1.0 / 512.0)
    r14 = np.float32(8192.0)
    s14 = np.float32(1.0 / 16384.0)
    a11 = np.float32(0.0)
    a12 = np.float32(0.0)
    a22 = np.float32(0.0)
    for y in range(win):
        for c in range(0, wp, LANES):
            r0 = np.uint64(r00 + y * s + c)
            r1 = r0 + np.uint64(s)
            o = np.uint64(y * wp + c)
            cu = np.uint64(c)
            for xi in range(LANES):
                x = np.uint64(xi)
                x1 = x + np.uint64(1)
                iv = _bilerp_fixed(img[r0 + x], img[r0 + x1], img[r1 + x], img[r1 + x1],
                                   w00, w01, w10, w11, r9, s9)
                gxv = _bilerp_fixed(gx[r0 + x], gx[r0 + x1], gx[r1 + x], gx[r1 + x1],
                                    w00, w01, w10, w11, r14, s14) * lane_mask[cu + x]
                gyv = _bilerp_fixed(gy[r0 + x], gy[r0 + x1], gy[r1 + x], gy[r1 + x1],
                                    w00, w01, w10, w11, r14, s14) * lane_mask[cu + x]
                tmpl[o + x] = iv
                tgx[o + x] = gxv
                tgy[o + x] = gyv
                a11 += gxv * gxv
                a12 += gxv * gyv
                a22 += gyv * gyv
    return a11, a12, a22


@njit(cache=True, nogil=True, fastmath=True)
def _residual(img, r00, s, win, wp, w00, w01, w10, w11, tmpl, tgx, tgy):
    """Mismatch-gradient sums b = sum (J(x + d) - I(x)) * grad I(x) over the window (x32 units)."""
    r9 = np.float32(256.0)
    s9 = np.float32(1.0 / 512.0)
    b1 = np.float32(0.0)
    b2 = np.float32(0.0)
    for y in range(win):
        for c in range(0, wp, LANES):
            r0 = np.uint64(r00 + y * s + c)
            r1 = r0 + np.uint64(s)
            o = np.uint64(y * wp + c)
            for xi in range(LANES):
                x = np.uint64(xi)
                x1 = x + np.uint64(1)
                jv = _bilerp_fixed(img[r0 + x], img[r0 + x1], img[r1 + x], img[r1 + x1],
                                   w00, w01, w10, w11, r9, s9)
                diff = jv - tmpl[o + x]
                b1 += diff * tgx[o + x]
                b2 += diff * tgy[o + x]
    return b1, b2


@njit(cache=True, nogil=True, inline="always")
def _fixed_weights(a, b, one, wscale):
    """OpenCV's 14-bit fixed-point bilinear weights of the fractional offset (a, b); they sum to 2^14."""
    w00 = np.int32(np.rint((one - a) * (one - b) * wscale))
    w01 = np.int32(np.rint(a * (one - b) * wscale))
    w10 = np.int32(np.rint((one - a) * b * wscale))
    return w00, w01, w10, np.int32(16384) - w00 - w01 - w10


@njit(cache=True, nogil=True)
def _lk_kernel(prev_img, prev_gx, prev_gy, next_img, offset, height, width, stride, pad,
               max_level, prev_pts, next_pts, win, max_iter, eps_sq, min_eig, status, iters):
    n = prev_pts.shape[0]
    area = win * win
    wp = ((win + LANES - 1) // LANES) * LANES
    tmpl = np.zeros(win * wp, np.float32)
    tgx = np.zeros(win * wp, np.float32)
    tgy = np.zeros(win * wp, np.float32)
    lane_mask = np.zeros(wp, np.float32)
    lane_mask[:win] = 1.0
    one = np.float32(1.0)
    two = np.float32(2.0)
    wscale = np.float32(1 << 14)
    flt_scale = np.float32(1.0 / (1 << 20))
    flt_eps = np.float32(1.1920928955078125e-07)
    half = np.float32((win - 1) * 0.5)
    min_eig_f = np.float32(min_eig)
    area_f2 = np.float32(2 * area)
    for i in range(n):
        status[i] = 1
        count = 0
        ox = next_pts[i, 0]
        oy = next_pts[i, 1]
        for level in range(max_level, -1, -1):
            lscale = np.float32(1.0 / (1 << level))
            if level == max_level:
                ox = ox * lscale
                oy = oy * lscale
            else:
                ox = ox * two
                oy = oy * two
            h = height[level]
            w = width[level]
            s = stride[level]
            base = offset[level] + pad * s + pad
            px = prev_pts[i, 0] * lscale - half
            py = prev_pts[i, 1] * lscale - half
            ipx = np.int64(np.floor(px))
            ipy = np.int64(np.floor(py))
            if ipx < -win or ipx >= w or ipy < -win or ipy >= h:
                if level == 0:
                    status[i] = 0
                continue
            a = px - np.float32(ipx)
            b = py - np.float32(ipy)
            w00, w01, w10, w11 = _fixed_weights(a, b, one, wscale)
            r00 = base + ipy * s + ipx
            sa11, sa12, sa22 = _template(prev_img, prev_gx, prev_gy, r00, s, win, wp,
                                         np.float32(w00), np.float32(w01), np.float32(w10),
                                         np.float32(w11), lane_mask, tmpl, tgx, tgy)
            a11 = sa11 * flt_scale
            a12 = sa12 * flt_scale
            a22 = sa22 * flt_scale
            det = a11 * a22 - a12 * a12
            mineig = (a22 + a11 - np.sqrt((a11 - a22) * (a11 - a22) + np.float32(4.0) * a12 * a12)) / area_f2
            if mineig < min_eig_f or det < flt_eps:
                if level == 0:
                    status[i] = 0
                continue
            inv_det = one / det
            nx = ox - half
            ny = oy - half
            pdx = np.float32(0.0)
            pdy = np.float32(0.0)
            for j in range(max_iter):
                inx = np.int64(np.floor(nx))
                iny = np.int64(np.floor(ny))
                if inx < -win or inx >= w or iny < -win or iny >= h:
                    if level == 0:
                        status[i] = 0
                    break
                a = nx - np.float32(inx)
                b = ny - np.float32(iny)
                v00, v01, v10, v11 = _fixed_weights(a, b, one, wscale)
                sb1, sb2 = _residual(next_img, base + iny * s + inx, s, win, wp, np.float32(v00),
                                     np.float32(v01), np.float32(v10), np.float32(v11), tmpl, tgx, tgy)
                b1 = sb1 * flt_scale
                b2 = sb2 * flt_scale
                dx = (a12 * b2 - a22 * b1) * inv_det
                dy = (a12 * b1 - a11 * b2) * inv_det
                nx = nx + dx
                ny = ny + dy
                ox = nx + half
                oy = ny + half
                count += 1
                if np.float64(dx) * np.float64(dx) + np.float64(dy) * np.float64(dy) <= eps_sq:
                    break
                if j > 0 and abs(dx + pdx) < 0.01 and abs(dy + pdy) < 0.01:
                    ox = ox - dx * np.float32(0.5)
                    oy = oy - dy * np.float32(0.5)
                    break
                pdx = dx
                pdy = dy
        next_pts[i, 0] = ox
        next_pts[i, 1] = oy
        iters[i] = count


def track_klt(prev: Pyramid, nxt: Pyramid, prev_pts: np.ndarray, init_pts: np.ndarray | None,
              win: int, max_level: int, max_iter: int = 30, eps: float = 0.01,
              min_eig: float = 1e-4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Track points from ``prev`` to ``nxt`` (two pyramids of the same layout).

    Args:
        prev_pts: (N, 2) float32 positions in the previous level-0 image (px, x right, y down).
        init_pts: (N, 2) initial guesses in the next image (None: ``prev_pts``).
        win: window side in px (odd, 3..pad-1).
        max_level: coarsest level used (<= levels present; see ``levels_for_window``).
        max_iter, eps: COUNT|EPS termination per level (eps in px on the update step).
        min_eig: OpenCV's minEigThreshold.

    Returns:
        next_pts (N, 2) float32, status (N,) bool (False: lost at level 0), iters (N,) int32
        (updates summed over levels).
    """
    if prev.offset.shape != nxt.offset.shape or not np.array_equal(prev.offset, nxt.offset) \
            or prev.pad != nxt.pad:
        raise ValueError("pyramids differ in layout")
    wp = -(-win // LANES) * LANES
    if not 3 <= win or wp > prev.pad:
        raise ValueError(f"window {win} too large for the pyramid border {prev.pad}")
    if not 0 <= max_level < prev.n_levels:
        raise ValueError(f"max_level {max_level} outside the {prev.n_levels} levels present")
    p0 = np.ascontiguousarray(prev_pts, dtype=np.float32).reshape(-1, 2)
    p1 = np.array(p0 if init_pts is None else init_pts, dtype=np.float32, copy=True).reshape(-1, 2)
    if p1.shape != p0.shape:
        raise ValueError(f"init_pts {p1.shape} does not match prev_pts {p0.shape}")
    status = np.empty(p0.shape[0], np.uint8)
    iters = np.empty(p0.shape[0], np.int32)
    eps_c = min(max(float(eps), 0.0), 10.0)
    _lk_kernel(prev.img, prev.gx, prev.gy, nxt.img, prev.offset, prev.height, prev.width,
               prev.stride, prev.pad, int(max_level), p0, p1, int(win), int(max_iter),
               eps_c * eps_c, float(min_eig), status, iters)
    return p1, status.astype(bool), iters
