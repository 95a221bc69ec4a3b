"""The action space: an action in [-1, 1]^3 <-> the frontend's three per-frame parameters.

The seed paper's Table I gives each parameter a finite grid of values:

=================  ===============================  =====
parameter          values                           unit
=================  ===============================  =====
FAST threshold     {0, 1, ..., 209}                 --
KLT patch size     {3, 5, ..., 41}                  px
RANSAC threshold   {3 (i / 99)^2, i = 0..99}        px
=================  ===============================  =====

Each action component is mapped to an index on its grid with uniform bins: [-1, 1] is cut into
``n`` bins of equal width, ``a = -1`` falls in the first bin (first value) and ``a = +1`` in the
last (last value). Values outside [-1, 1] are clipped first. The inverse maps an index to the
centre of its bin, so ``params_from_action(action_from_params(p)) == p`` for every grid point.
This module is the only place that knows the grids; everything else (env, PSO, export) calls it.
"""

from __future__ import annotations

import numpy as np

from vo_data.errors import UserError
from vo_rl.frontend.config import FrontendParams

#: FAST score thresholds, (210,) int64.
FAST_THRESHOLDS = np.arange(0, 210, dtype=np.int64)
#: KLT patch (window) sizes in px, (20,) int64, odd.
PATCH_SIZES_PX = np.arange(3, 42, 2, dtype=np.int64)
#: Pixel-domain RANSAC thresholds rho in px, (100,) float64.
RANSAC_PX = 3.0 * (np.arange(100, dtype=np.float64) / 99.0) ** 2

#: Grid sizes in action order (fast threshold, patch size, RANSAC threshold).
GRID_SIZES = (FAST_THRESHOLDS.size, PATCH_SIZES_PX.size, RANSAC_PX.size)


def index_from_action(action: np.ndarray) -> tuple[int, int, int]:
    """Grid indices of an action.

    Args:
        action: (3,) float, (fast threshold, patch size, RANSAC threshold) components; values
            outside [-1, 1] (infinities included) are clipped, NaN is rejected.

    Returns:
        (i_fast, i_patch, i_ransac), each in [0, n - 1] of its grid.
    """
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise UserError(f"action: expected 3 components, got shape {np.shape(action)}")
    if np.isnan(a).any():
        raise UserError(f"action = {a.tolist()}: expected numbers in [-1, 1], not NaN")
    a = np.clip(a, -1.0, 1.0)
    out = []
    for ai, n in zip(a, GRID_SIZES):
        # Uniform bins of width 2/n; +1 lands on the upper edge and belongs to the last bin.
        out.append(int(min(np.floor((ai + 1.0) * 0.5 * n), n - 1)))
    return out[0], out[1], out[2]


def action_from_index(i_fast: int, i_patch: int, i_ransac: int) -> np.ndarray:
    """The action at the centre of the bins of the given grid indices, (3,) float64 in (-1, 1)."""
    idx = (i_fast, i_patch, i_ransac)
    for name, i, n in zip(("i_fast", "i_patch", "i_ransac"), idx, GRID_SIZES):
        if not (0 <= int(i) < n):
            raise UserError(f"{name} = {i}: expected an index in [0, {n - 1}]")
    return np.array([(int(i) + 0.5) / n * 2.0 - 1.0 for i, n in zip(idx, GRID_SIZES)])


def params_from_index(i_fast: int, i_patch: int, i_ransac: int) -> FrontendParams:
    """Frontend parameters at the given grid indices."""
    action_from_index(i_fast, i_patch, i_ransac)  # validates the indices
    return FrontendParams(fast_threshold=int(FAST_THRESHOLDS[i_fast]),
                          patch_size=int(PATCH_SIZES_PX[i_patch]),
                          ransac_px=float(RANSAC_PX[i_ransac]))


def params_from_action(action: np.ndarray) -> FrontendParams:
    """Frontend parameters of an action in [-1, 1]^3 (clipped outside)."""
    return params_from_index(*index_from_action(action))


def index_from_params(params: FrontendParams) -> tuple[int, int, int]:
    """Grid indices of the grid values nearest to ``params`` (ties go to the lower index)."""
    return (int(np.argmin(np.abs(FAST_THRESHOLDS - params.fast_threshold))),
            int(np.argmin(np.abs(PATCH_SIZES_PX - params.patch_size))),
            int(np.argmin(np.abs(RANSAC_PX - params.ransac_px))))


def action_from_params(params: FrontendParams) -> np.ndarray:
    """The action (bin centre) whose parameters are the grid values nearest to ``params``, (3,)."""
    return action_from_index(*index_from_params(params))


def snap_params(params: FrontendParams) -> FrontendParams:
    """``params`` moved to the nearest grid values (e.g. OpenVINS's rho = 2.0 px is not on the grid)."""
    return params_from_index(*index_from_params(params))


def on_grid(params: FrontendParams) -> bool:
    """Whether every parameter is exactly one of the grid values."""
    return params == snap_params(params)
