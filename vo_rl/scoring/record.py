"""The per-frame record of one frontend update (one decision step of K = 1), and its JSON Lines files."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vo_data import atomic
from vo_data.geometry import FlowMask
from vo_rl.scoring import reward as rw
from vo_rl.scoring import runtime_model
from vo_rl.scoring.reward import RewardConfig
from vo_rl.scoring.runtime_model import RuntimeModelConfig


@dataclass(frozen=True)
class Frame:
    """One frame of a trajectory as the frontend and the reward see it.

    Attributes:
        index: frame index t in the trajectory.
        gray: (H, W) uint8 image.
        flow_px: (H, W, 2) float32 ground-truth flow t-1 -> t at frame t-1's pixels; None at t = 0.
        flow_mask: (H, W) uint8, 0 where ``flow_px`` is valid; None at t = 0.
    """

    index: int
    gray: np.ndarray
    flow_px: np.ndarray | None
    flow_mask: np.ndarray | None


def _opt(v: float) -> float | None:
    return float(v) if v is not None and np.isfinite(v) else None


def measured_ms(update: Any) -> float:
    """Measured wall time of an update in ms: its ``total`` section, else the sum of sections."""
    t = dict(update.timings_s)
    return 1e3 * float(t["total"] if "total" in t else sum(t.values()))


def frame_record(frame: int, update: Any, params: Any, gt_flow_px: np.ndarray | None,
                 gt_flow_mask: np.ndarray | None, image_hw: tuple[int, int],
                 reward_cfg: RewardConfig, runtime_cfg: RuntimeModelConfig) -> dict[str, Any]:
    """The per-frame record of one frontend update (one decision step of K = 1).

    Args:
        frame: frame index of the update.
        update: the frontend's ``UpdateResult``.
        params: the ``FrontendParams`` applied.
        gt_flow_px, gt_flow_mask: ground truth from the previous frame to this one, or None when
            there is no previous frame (then there are no correspondences).
        image_hw: (H, W) of the frame (for the coverage grid without ground truth).
        reward_cfg, runtime_cfg: reward budget and runtime model.

    Returns:
        A JSON-ready dict with :data:`vo_rl.scoring.summary.RECORD_KEYS` and the reward's terms
        (``r_track, r_cov, r_comp, Q, N_eff, S, F, n_valid, D_s``), section times
        ``time_<section>_ms``; undefined values are None.
    """
    pts, prev = rw.correspondences(update)
    if gt_flow_px is None:
        h, w = image_hw
        gt_flow_px = np.zeros((h, w, 2), np.float32)
        gt_flow_mask = np.full((h, w), FlowMask.OUT_OF_VIEW, np.uint8)  # nothing valid
        pts, prev = pts[:0], prev[:0]
    m = rw.update_metrics(pts, prev, gt_flow_px, gt_flow_mask)
    tau_ms = runtime_model.step_runtime_ms(runtime_cfg, update.n_klt, params.patch_size,
                                           update.n_ransac, update.N_ransac)
    step = rw.combine([m], tau_ms, reward_cfg, runtime_cfg)
    e = m.valid_epe_px
    ages = tracked_ages(update)
    rec: dict[str, Any] = {
        "frame": int(frame),
        "n_features": int(update.n_features),
        "n_tracked": int(update.n_tracked),
        "epe_px_mean": _opt(e.mean()) if e.size else None,
        "epe_px_median": _opt(np.median(e)) if e.size else None,
        "coverage": float(m.coverage),
        "feature_age_mean": float(ages.mean()) if (ages.size and e.size) else None,
        "n_klt": int(update.n_klt),
        "n_ransac": int(update.n_ransac),
        "N_ransac": int(update.N_ransac),
        "runtime_model_ms": float(tau_ms),
        "runtime_measured_ms": measured_ms(update),
        "over_budget": bool(step.over_budget),
        "reward": float(step.reward),
        "fast_threshold": int(params.fast_threshold),
        "patch_size": int(params.patch_size),
        "ransac_px": float(params.ransac_px),
    }
    for k in ("r_track", "r_cov", "r_comp", "Q", "N_eff", "S", "F", "n_valid", "D_s"):
        rec[k] = getattr(step, k)
    for name, sec in dict(update.timings_s).items():
        rec[f"time_{name}_ms"] = 1e3 * float(sec)
    return rec


def tracked_ages(update: Any) -> np.ndarray:
    """Ages (frames since first observation) of the tracks carried over from the previous frame."""
    ages = np.asarray(update.ages, dtype=np.float64).reshape(-1)
    prev = np.asarray(update.prev_pts, dtype=np.float64).reshape(-1, 2)
    return ages[np.isfinite(prev).all(1)]


def write_jsonl(path: str | Path, records: Sequence[dict[str, Any]]) -> Path:
    """Write records as JSON Lines, atomically (:mod:`vo_data.atomic`)."""
    with atomic.atomic_path(path) as tmp, open(tmp, "w") as fh:
        for r in records:
            fh.write(json.dumps(r, allow_nan=False) + "\n")
    return Path(path)


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """Records written by :func:`write_jsonl`."""
    with open(path) as fh:
        return [json.loads(line) for line in fh if line.strip()]
