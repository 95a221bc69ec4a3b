"""Compiled per-pixel kernels of the augment stage (numba); :mod:`vo_data.blur` and
:mod:`vo_data.noise` wrap them.

Why hand-written: the steps around OpenCV's ``remap`` calls cost more than the calls. Gamma
encoding by ``pow`` and rounding is a transcendental per pixel: :func:`encode` gets the exact
nearest 8-bit code from a table and one or two comparisons. The flow inversion's validity test
(residual, source inside, bilinear support) and the combination of the two halves of the
exposure motion were a dozen full-image OpenCV/numpy passes; here they are one pass.

Single-threaded and ``nogil`` on purpose: the stages run in parallel over trajectories (one
process per worker), and a writer thread compresses the previous block while these run.
Nothing here uses fast-math: results do not depend on the vector width.
"""

from __future__ import annotations


import numpy as np
from numba import njit

#: bins of the encode table over [0, 1] (see :func:`encode`)
ENCODE_BINS = 4096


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
def _inversion_ok(neg_g, neg_f_src, ok_pad, v, u, tol, h, w):
    """Whether the inverted flow at (u, v) holds: the residual ``f(q - g) - g`` within ``tol``, the
    source ``q - g`` inside the image, every bilinear neighbour of it with non-zero weight valid.

    ``neg_g`` is -g, ``neg_f_src`` -f sampled at q - g (both (H,W,2)); ``ok_pad`` (H+2,W+2) uint8
    the flow's validity with a border of zeros (outside the image counts as invalid).
    """
    ngx = np.float64(neg_g[v, u, 0])
    ngy = np.float64(neg_g[v, u, 1])
    rx = ngx - neg_f_src[v, u, 0]
    ry = ngy - neg_f_src[v, u, 1]
    sx = u + ngx
    sy = v + ngy
    inside = (sx >= -0.5) & (sx <= w - 0.5) & (sy >= -0.5) & (sy <= h - 0.5)
    # padded coordinates of the bilinear cell, clamped so that any source indexes in range
    # (branch-free; an outside source is invalid whatever the support)
    px = min(max(sx + 1.0, 0.0), np.float64(w))
    py = min(max(sy + 1.0, 0.0), np.float64(h))
    x0 = int(px)
    y0 = int(py)
    a = px - x0
    b = py - y0
    support = ((1.0 - a) * (1.0 - b) * ok_pad[y0, x0] + a * (1.0 - b) * ok_pad[y0, x0 + 1]
               + (1.0 - a) * b * ok_pad[y0 + 1, x0] + a * b * ok_pad[y0 + 1, x0 + 1])
    return inside & (support >= 1.0 - 1e-4) & (rx * rx + ry * ry <= tol * tol)


@njit(cache=True, nogil=True, error_model="numpy")
def inversion_valid(neg_g, neg_f_src, ok_pad, tol, valid_out):
    """:func:`_inversion_ok` for every pixel: valid_out (H,W) bool."""
    h, w = valid_out.shape
    for v in range(h):
        for u in range(w):
            valid_out[v, u] = _inversion_ok(neg_g, neg_f_src, ok_pad, v, u, tol, h, w)


@njit(cache=True, nogil=True, error_model="numpy")
def combine_halves(fwd, ok_fwd, has_fwd, neg_g, neg_f_src, ok_pad, has_bwd, tol, scale,
                   motion_out, valid_out):
    """Motion over the exposure from the two halves: the mean of the valid ones times ``scale``.

    Forward half ``fwd`` (flow i -> i+1, 0 where invalid, validity ``ok_fwd``); backward half the
    inverted flow i-1 -> i, given as ``neg_g`` = -g with ``neg_f_src`` (see
    :func:`_inversion_ok`, which decides its validity). Pixels with neither valid get motion 0
    and ``valid_out`` False (the caller fills them).
    """
    h, w = valid_out.shape
    for v in range(h):
        for u in range(w):
            f_ok = has_fwd and ok_fwd[v, u] != 0
            b_ok = has_bwd and _inversion_ok(neg_g, neg_f_src, ok_pad, v, u, tol, h, w)
            n = (1 if f_ok else 0) + (1 if b_ok else 0)
            tx = (np.float64(fwd[v, u, 0]) if f_ok else 0.0) - (np.float64(neg_g[v, u, 0]) if b_ok else 0.0)
            ty = (np.float64(fwd[v, u, 1]) if f_ok else 0.0) - (np.float64(neg_g[v, u, 1]) if b_ok else 0.0)
            k = scale / n if n > 0 else 0.0
            motion_out[v, u, 0] = tx * k
            motion_out[v, u, 1] = ty * k
            valid_out[v, u] = n > 0


@njit(cache=True, nogil=True, error_model="numpy")
def gamma_noise(image_u8, z, sigma, decode_lut, thresholds, table, out_u8):
    """``encode(clip(decode(I) + sigma z, 0, 1))`` per pixel: 8-bit in, standard normals ``z``
    (float32, same shape) in, 8-bit out."""
    h, w = image_u8.shape
    for v in range(h):
        for u in range(w):
            x = np.float64(decode_lut[image_u8[v, u]]) + sigma * np.float64(z[v, u])
            out_u8[v, u] = encode(x, thresholds, table)
