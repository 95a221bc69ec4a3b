"""Compiled per-pixel kernels of the augment stage (numba); :mod:`vo_data.blur` and
:mod:`vo_data.noise` wrap them.

Why hand-written: the steps around OpenCV's ``remap`` calls cost more than the calls. Gamma
encoding by ``pow`` and rounding is a transcendental per pixel: :func:`encode` gets the exact
nearest 8-bit code from a table and one or two comparisons. The flow inversion's validity test
(residual, source inside, bilinear support) and the combination of the two halves of the
exposure motion were a dozen full-image OpenCV/numpy passes; here they are one pass, which also
reads the forward flow and its mask directly. The nearest-valid fill's gather (numpy fancy
indexing, 1.8 ms at 640 px) is one pass too (0.5 ms), and the noise pass draws its own standard
normals from raw random bits through a table (numpy's ``standard_normal`` alone took 5 ms).
The bilinear look-ups themselves stay with OpenCV: written here (exact positions, float64) the
fixed-point step and residual look-up took 9 ms per 640 px frame against 3.8 ms for
``cv2.remap``'s vectorised code, and a cubic tap loop 56 ms against 18 ms.

Single-threaded and ``nogil`` on purpose: the stages run in parallel over trajectories (one
process per worker), and a writer thread compresses the previous block while these run.
Nothing here uses fast-math: results do not depend on the vector width.
"""

from __future__ import annotations


import numpy as np
from numba import njit

#: bins of the encode table over [0, 1] (see :func:`encode`); 65536 (a 128 KiB table) rather than
#: 4096: every code from 2 up spans more than a bin, so the step past a threshold is at most
#: one compare almost everywhere (encode 1.0 -> 0.7 ms per 640 px frame, the same codes)
ENCODE_BINS = 65536


@njit(cache=True, nogil=True, error_model="numpy")
def encode(lin, thresholds, table):
    """Round ``255 * lin**(1/gamma)`` to the nearest 8-bit code, exactly, without a ``pow``.

    ``thresholds[k]`` (k = 1..255) is the linear value where code k starts, ``((k - 0.5) /
    255)**gamma``; ``table[i]`` the code of ``i / ENCODE_BINS``. The code of ``lin`` is the table's
    code for its bin, stepped up past the thresholds inside the bin (a few near black, at most
    one elsewhere).
    """
    lin = min(max(lin, 0.0), 1.0)
    k = table[int(lin * ENCODE_BINS)]
    while k < 255 and lin >= thresholds[k + 1]:
        k += 1
    return k


@njit(cache=True, nogil=True, error_model="numpy")
def encode_image(linear, thresholds, table, out_u8):
    """:func:`encode` for every pixel of (H,W) float32 ``linear`` into (H,W) uint8 ``out_u8``."""
    h, w = out_u8.shape
    for v in range(h):
        for u in range(w):
            out_u8[v, u] = encode(np.float64(linear[v, u]), thresholds, table)


@njit(cache=True, nogil=True, error_model="numpy")
def masked_flow(flow, mask, has_mask, sign, out, ok):
    """out = sign * flow where valid (finite, mask 0) else 0; ok = validity (H,W) uint8."""
    h, w = ok.shape
    for v in range(h):
        for u in range(w):
            fx = flow[v, u, 0]
            fy = flow[v, u, 1]
            s = fx + fy
            good = (s == s) & (abs(s) < np.inf)
            if has_mask:
                good = good & (mask[v, u] == 0)
            ok[v, u] = 1 if good else 0
            out[v, u, 0] = sign * fx if good else 0.0
            out[v, u, 1] = sign * fy if good else 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def valid_cells(ok_pad, cells_out):
    """cells_out[y, x] (H+1,W+1) = 1 where the 2x2 block of ``ok_pad`` at (y, x) is all valid."""
    hh, ww = cells_out.shape
    for y in range(hh):
        for x in range(ww):
            cells_out[y, x] = ok_pad[y, x] & ok_pad[y, x + 1] & ok_pad[y + 1, x] & ok_pad[y + 1, x + 1]


@njit(cache=True, nogil=True, error_model="numpy")
def combine_halves(flow_next, mask_next, has_mask, has_fwd, neg_g, neg_f_src, ok_pad, cells, has_bwd, tol,
                   scale, motion_out, invalid_out):
    """Motion over the exposure from the two halves: the mean of the valid ones times ``scale``.

    Forward half ``flow_next`` (flow i -> i+1; valid where finite and, with ``has_mask``,
    ``mask_next`` 0). Backward half the inverted flow i-1 -> i, given as ``neg_g`` = -g and
    ``neg_f_src`` = -f sampled at q - g (both (H,W,2)); valid where the residual ``f(q - g) - g``
    is within ``tol``, the source ``q - g`` lies inside the image, and every bilinear neighbour of
    it with non-zero weight is valid: ``ok_pad`` (H+2,W+2) uint8 is the flow's validity with a
    border of zeros (outside the image counts as invalid), ``cells`` (:func:`valid_cells`) says
    which bilinear cells are valid throughout, so the weights are only needed at the others.
    Pixels with neither half valid get motion 0 and ``invalid_out`` 1 (the caller fills them);
    returns their count.

    The check is written out here rather than in a helper: numba compiles the loop about 4x
    slower with it behind a call (measured: 11.7 vs 3.1 ms at 640 px).
    """
    h, w = invalid_out.shape
    bad = 0
    for v in range(h):
        for u in range(w):
            tx = 0.0
            ty = 0.0
            n = 0
            if has_fwd:
                fx = np.float64(flow_next[v, u, 0])
                fy = np.float64(flow_next[v, u, 1])
                s = fx + fy
                if (s - s == 0.0) & ((not has_mask) or mask_next[v, u] == 0):  # finite, unmasked
                    tx += fx
                    ty += fy
                    n += 1
            if has_bwd:
                ngx = np.float64(neg_g[v, u, 0])
                ngy = np.float64(neg_g[v, u, 1])
                rx = ngx - neg_f_src[v, u, 0]
                ry = ngy - neg_f_src[v, u, 1]
                sx = u + ngx
                sy = v + ngy
                ok = ((sx >= -0.5) & (sx <= w - 0.5) & (sy >= -0.5) & (sy <= h - 0.5)
                      & (rx * rx + ry * ry <= tol * tol))
                if ok:
                    # padded coordinates of the bilinear cell, clamped so that any source
                    # indexes in range
                    px = min(max(sx + 1.0, 0.0), np.float64(w))
                    py = min(max(sy + 1.0, 0.0), np.float64(h))
                    x0 = int(px)
                    y0 = int(py)
                    if cells[y0, x0] == 0:
                        a = px - x0
                        b = py - y0
                        support = ((1.0 - a) * (1.0 - b) * ok_pad[y0, x0] + a * (1.0 - b) * ok_pad[y0, x0 + 1]
                                   + (1.0 - a) * b * ok_pad[y0 + 1, x0] + a * b * ok_pad[y0 + 1, x0 + 1])
                        ok = support >= 1.0 - 1e-4
                if ok:
                    tx -= ngx
                    ty -= ngy
                    n += 1
            k = scale if n == 1 else 0.5 * scale
            motion_out[v, u, 0] = tx * k
            motion_out[v, u, 1] = ty * k
            invalid_out[v, u] = 1 if n == 0 else 0
            bad += 1 if n == 0 else 0
    return bad


@njit(cache=True, nogil=True, error_model="numpy")
def fill_from_labels(motion, invalid, labels):
    """Give each invalid pixel (``invalid`` 1) the motion of the valid pixel its label names, in
    place: ``labels`` from ``cv2.distanceTransformWithLabels(invalid, ..., DIST_LABEL_PIXEL)``,
    which numbers the valid (zero) pixels 1, 2, ... in raster order."""
    h, w = invalid.shape
    sources = np.empty(h * w, np.int64)
    n = 0
    for p in range(h * w):
        if invalid.flat[p] == 0:
            sources[n] = p
            n += 1
    for v in range(h):
        for u in range(w):
            if invalid[v, u] != 0:
                p = sources[labels[v, u] - 1]
                motion[v, u, 0] = motion[p // w, p % w, 0]
                motion[v, u, 1] = motion[p // w, p % w, 1]


@njit(cache=True, nogil=True, error_model="numpy")
def gamma_noise(image_u8, bits, z_table, sigma, decode_lut, thresholds, table, out_u8):
    """``encode(clip(decode(I) + sigma z, 0, 1))`` per pixel: 8-bit in, 8-bit out (both flat).

    ``z`` of pixel p is ``z_table[(bits[p // 4] >> 16 (p % 4)) & 0xFFFF]``: four 16-bit indices
    per 64-bit word of ``bits`` (uint64, at least ``ceil(n / 4)``), lowest bits first; ``z_table``
    (65536,) float32 the standard normal's quantiles (:func:`vo_data.noise.normal_table`).
    """
    n = image_u8.size
    mask16 = np.uint64(0xFFFF)
    shift16 = np.uint64(16)
    for j in range((n + 3) // 4):
        word = bits[j]
        for p in range(4 * j, min(4 * j + 4, n)):
            x = np.float64(decode_lut[image_u8[p]]) + sigma * np.float64(z_table[word & mask16])
            out_u8[p] = encode(x, thresholds, table)
            word = word >> shift16
