"""numba kernels behind :func:`vo_rl.scoring.metrics.endpoint_errors` and
:func:`~vo_rl.scoring.metrics.coverage` (imported on their first call, so that importing the
metrics stays light).

Why by hand: the numpy formulation of one update's metrics is about forty array operations on
~150 points, and their call overhead (~0.25 ms) was a quarter of what the training env adds to a
frontend update. Each kernel performs the same IEEE operations in the same order as that
formulation, one point at a time (no fast-math, so LLVM neither reorders nor fuses them), so the
results are the same to the bit; ``tests/vo_rl/scoring/test_metrics.py`` checks that against the
numpy formulation on random and edge-case inputs.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _bilinear(flow, y0, x0, c, ax, ay):
    """Channel ``c`` of ``flow`` at (x0 + ax, y0 + ay) in float64: the same products and sums,
    in the same order, as ``metrics.sample_flow_bilinear``."""
    f00 = np.float64(flow[y0, x0, c])
    f01 = np.float64(flow[y0, x0 + 1, c])
    f10 = np.float64(flow[y0 + 1, x0, c])
    f11 = np.float64(flow[y0 + 1, x0 + 1, c])
    return (1 - ay) * ((1 - ax) * f00 + ax * f01) + ay * ((1 - ax) * f10 + ax * f11)


@njit(cache=True, nogil=True)
def _neighbours_valid(flow, mask, y0, x0):
    """The four bilinear neighbours have mask 0 and finite flow in both channels."""
    for dy in range(2):
        for dx in range(2):
            if mask[y0 + dy, x0 + dx] != 0:
                return False
            for c in range(2):
                if not math.isfinite(flow[y0 + dy, x0 + dx, c]):
                    return False
    return True


@njit(cache=True, nogil=True)
def endpoint_errors_kernel(pts, prev, flow, mask, out):
    """EPE of each track (``metrics.endpoint_errors``'s rules) into ``out`` (N,) float64.

    ``pts``, ``prev``: (N, 2) float64; ``flow``: (H, W, 2) float; ``mask``: (H, W) integer.
    """
    h, w = mask.shape
    for i in range(pts.shape[0]):
        out[i] = np.nan
        x, y = prev[i, 0], prev[i, 1]
        px, py = pts[i, 0], pts[i, 1]
        if w < 2 or h < 2 or not (math.isfinite(px) and math.isfinite(py)):
            continue
        if not (math.isfinite(x) and math.isfinite(y) and x >= 0 and x <= w - 1
                and y >= 0 and y <= h - 1):
            continue
        # the base is clamped so that a point on the last row/column keeps 4 neighbours
        x0 = min(int(math.floor(x)), w - 2)
        y0 = min(int(math.floor(y)), h - 2)
        if _neighbours_valid(flow, mask, y0, x0):
            dx = px - (x + _bilinear(flow, y0, x0, 0, x - x0, y - y0))
            dy = py - (y + _bilinear(flow, y0, x0, 1, x - x0, y - y0))
            out[i] = math.sqrt(dx * dx + dy * dy)


@njit(cache=True, nogil=True)
def covered_cells_kernel(pts, epe, width, height, grid, epe_max):
    """Number of ``grid`` x ``grid`` cells holding a point with finite ``epe`` < ``epe_max``
    (``metrics.coverage``'s rules; cells are taken at the point, in px)."""
    seen = np.zeros(grid * grid, np.bool_)
    n = 0
    for i in range(pts.shape[0]):
        e, x, y = epe[i], pts[i, 0], pts[i, 1]
        if not (math.isfinite(e) and e < epe_max and math.isfinite(x) and math.isfinite(y)):
            continue
        fx = math.floor((x + 0.5) * grid / width)
        fy = math.floor((y + 0.5) * grid / height)
        if not (0 <= fx < grid and 0 <= fy < grid):  # tested as floats: no int overflow
            continue
        cell = int(fy) * grid + int(fx)
        if not seen[cell]:
            seen[cell] = True
            n += 1
    return n
