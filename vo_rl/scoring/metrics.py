"""Tracking metrics of one frontend update against ground-truth optical flow.

Exactly the seed paper's definitions ("RL-Training Rewards"):

- Ground-truth flow is bilinearly sampled at each track's previous position ``u_prev``; samples
  outside the image or next to invalid flow are discarded. The remaining tracks form M.
- Endpoint error ``e_i = || u_hat_i - (u_prev_i + f(u_prev_i)) ||_2`` in px.
- Soft quality ``q_i = exp(-min(e_i, 20) / 3)``; ``Q = mean(q)`` (0 when M is empty);
  ``N_eff = sum(q)``; ``S = max(0, (30 - N_eff) / 30)``; ``F = 1[N_eff < 8]``;
  ``r_track = Q - 3 S^2 - 5 F``.
- Coverage ``C`` = occupied cells / 64 of an 8x8 grid over the image, counting tracks of M with
  ``e < 5`` px; ``r_cov = min(C / 0.3, 1)``.

Pixel convention (TartanAir, OpenCV): pixel centres at integer coordinates, ``x`` = column,
``y`` = row; the image spans [-0.5, W - 0.5) x [-0.5, H - 0.5).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from vo_data.geometry import FlowMask

#: EPE cap inside q (px), scale of q (px), reliable-track target, failure threshold.
E_CAP_PX = 20.0
E_SCALE_PX = 3.0
N_TARGET = 30.0
N_FAIL = 8.0
#: Coverage grid (cells per side), EPE gate (px), saturation coverage.
COVERAGE_GRID = 8
COVERAGE_EPE_PX = 5.0
COVERAGE_SATURATION = 0.3


def _flow_and_mask(flow_px: np.ndarray, flow_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``flow_px`` (H, W, 2) and ``flow_mask`` (H, W) as arrays; ValueError if the shapes differ."""
    flow_px, flow_mask = np.asarray(flow_px), np.asarray(flow_mask)
    if flow_mask.ndim != 2 or flow_px.shape != flow_mask.shape + (2,):
        raise ValueError(f"flow_px shape {flow_px.shape} does not match flow_mask {flow_mask.shape}")
    return flow_px, flow_mask


def sample_flow_bilinear(flow_px: np.ndarray, flow_mask: np.ndarray,
                         pts_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear sample of a flow field at sub-pixel points, with the paper's validity rule.

    Written by hand (not ``cv2.remap``) because the validity rule needs the four neighbours'
    masks, which remap does not expose.

    Args:
        flow_px: (H, W, 2) float, flow in px at frame t-1's pixels (channel 0 = x, 1 = y).
        flow_mask: (H, W) integer, 0 where the flow is valid (TartanAir codes otherwise).
        pts_xy: (N, 2) float, points (x, y) in px in frame t-1.

    Returns:
        (flow_at (N, 2) float64 with NaN where invalid, valid (N,) bool). A sample is valid when
        all four bilinear neighbours lie inside the image, have mask 0 and finite flow.
    """
    flow_px, flow_mask = _flow_and_mask(flow_px, flow_mask)
    pts = np.asarray(pts_xy, dtype=np.float64).reshape(-1, 2)
    h, w = flow_mask.shape
    n = pts.shape[0]
    out = np.full((n, 2), np.nan)
    x, y = pts[:, 0], pts[:, 1]
    inside = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    if w < 2 or h < 2 or not inside.any():
        return out, np.zeros(n, dtype=bool)
    xi, yi = x[inside], y[inside]
    # Clamp the base so that a point on the last row/column still has 4 neighbours (weight 0 on
    # the far ones): points exactly on the border are inside the image.
    x0 = np.minimum(np.floor(xi).astype(np.int64), w - 2)
    y0 = np.minimum(np.floor(yi).astype(np.int64), h - 2)
    ax = (xi - x0)[:, None]
    ay = (yi - y0)[:, None]
    f00, f01 = flow_px[y0, x0].astype(np.float64), flow_px[y0, x0 + 1].astype(np.float64)
    f10, f11 = flow_px[y0 + 1, x0].astype(np.float64), flow_px[y0 + 1, x0 + 1].astype(np.float64)
    v = FlowMask.VALID
    ok = ((flow_mask[y0, x0] == v) & (flow_mask[y0, x0 + 1] == v)
          & (flow_mask[y0 + 1, x0] == v) & (flow_mask[y0 + 1, x0 + 1] == v))
    ok &= (np.isfinite(f00).all(1) & np.isfinite(f01).all(1)
           & np.isfinite(f10).all(1) & np.isfinite(f11).all(1))
    with np.errstate(invalid="ignore"):
        val = ((1 - ay) * ((1 - ax) * f00 + ax * f01) + ay * ((1 - ax) * f10 + ax * f11))
    valid = np.zeros(n, dtype=bool)
    idx = np.flatnonzero(inside)
    valid[idx[ok]] = True
    out[idx[ok]] = val[ok]
    return out, valid


def endpoint_errors(pts_xy: np.ndarray, prev_pts_xy: np.ndarray, flow_px: np.ndarray,
                    flow_mask: np.ndarray) -> np.ndarray:
    """Endpoint error of each track against ground-truth flow.

    Args:
        pts_xy: (N, 2) float, tracked positions u_hat in frame t (px).
        prev_pts_xy: (N, 2) float, the same tracks' positions u_prev in frame t-1 (px).
        flow_px: (H, W, 2) float, ground-truth flow t-1 -> t at frame t-1's pixels (px).
        flow_mask: (H, W) integer, 0 where the flow is valid.

    Returns:
        (N,) float64 EPE in px, NaN for tracks without a valid ground-truth correspondence.
    """
    pts = np.asarray(pts_xy, dtype=np.float64).reshape(-1, 2)
    prev = np.asarray(prev_pts_xy, dtype=np.float64).reshape(-1, 2)
    if pts.shape != prev.shape:
        raise ValueError(f"pts {pts.shape} and prev_pts {prev.shape} differ in shape")
    flow_px, flow_mask = _flow_and_mask(flow_px, flow_mask)
    from vo_rl.scoring._metric_kernels import endpoint_errors_kernel

    # sample_flow_bilinear's sample, then || pts - (prev + f) ||, one point at a time
    e = np.empty(pts.shape[0])
    endpoint_errors_kernel(pts, prev, flow_px, flow_mask, e)
    return e


@dataclass(frozen=True)
class TrackingTerms:
    """The tracking reward's terms for one update (M = valid correspondences)."""

    n_valid: int     # |M|
    Q: float         # mean quality, 0 when M is empty
    N_eff: float     # quality-weighted feature count
    S: float         # shortage of reliable tracks, in [0, 1]
    F: float         # failure indicator, 0 or 1
    r_track: float   # Q - 3 S^2 - 5 F

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def quality(epe_px: np.ndarray) -> np.ndarray:
    """Soft tracking quality q = exp(-min(e, 20) / 3), same shape as ``epe_px``."""
    return np.exp(-np.minimum(np.asarray(epe_px, dtype=np.float64), E_CAP_PX) / E_SCALE_PX)


def tracking_terms(epe_px: np.ndarray) -> TrackingTerms:
    """Q, N_eff, S, F and r_track from the EPEs of one update (NaN entries are not in M)."""
    e = np.asarray(epe_px, dtype=np.float64).reshape(-1)
    e = e[np.isfinite(e)]
    q = quality(e)
    n_eff = float(q.sum())
    big_q = float(q.mean()) if e.size else 0.0
    s = max(0.0, (N_TARGET - n_eff) / N_TARGET)
    f = 1.0 if n_eff < N_FAIL else 0.0
    return TrackingTerms(n_valid=int(e.size), Q=big_q, N_eff=n_eff, S=s, F=f,
                         r_track=big_q - 3.0 * s * s - 5.0 * f)


def coverage(pts_xy: np.ndarray, epe_px: np.ndarray, width: int, height: int) -> float:
    """Fraction C of the 8x8 image grid's cells holding a track with valid EPE < 5 px.

    Args:
        pts_xy: (N, 2) float, tracked positions in frame t (px); cells are taken there.
        epe_px: (N,) float, EPE per track (NaN = no valid correspondence).
        width, height: image size in px.

    Returns:
        C in [0, 1].
    """
    from vo_rl.scoring._metric_kernels import covered_cells_kernel

    pts = np.asarray(pts_xy, dtype=np.float64).reshape(-1, 2)
    e = np.asarray(epe_px, dtype=np.float64).reshape(-1)
    if e.shape[0] != pts.shape[0]:
        raise ValueError(f"pts {pts.shape} and epe {e.shape} differ in length")
    g = COVERAGE_GRID
    # cell of (x, y): floor((x + 0.5) g / width), floor((y + 0.5) g / height)
    return covered_cells_kernel(pts, e, int(width), int(height), g, COVERAGE_EPE_PX) / float(g * g)


def coverage_reward(c: float) -> float:
    """r_cov = min(C / 0.3, 1)."""
    return min(c / COVERAGE_SATURATION, 1.0)
