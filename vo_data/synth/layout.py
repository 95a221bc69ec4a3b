"""Placement helpers shared by the easy and hard scene generators: where a box may stand."""

from __future__ import annotations

import numpy as np

from vo_data.synth.scene import Box

WALL_GAP_M = 0.2   # box corners keep this far from the walls
BOX_GAP_M = 0.3    # bounding circles of two boxes keep this far apart


def box_clear(box: Box, path_pts: np.ndarray, boxes: list[Box], room_min: np.ndarray,
              room_max: np.ndarray, clearance_m: float) -> bool:
    """Whether ``box`` keeps ``clearance_m`` from every point of the camera path ``path_pts``
    (N,3), stays :data:`WALL_GAP_M` inside the walls and :data:`BOX_GAP_M` from the other boxes."""
    R = box.rotation()
    half = np.asarray(box.half)
    local = (path_pts - np.asarray(box.center)) @ R
    outside = np.maximum(np.abs(local) - half, 0.0)
    if np.linalg.norm(outside, axis=1).min() < clearance_m:
        return False
    corners = np.array([[sx * half[0], sy * half[1], 0.0] for sx in (-1, 1) for sy in (-1, 1)]) @ R.T
    xy = corners[:, :2] + np.asarray(box.center)[:2]
    if (xy < room_min[:2] + WALL_GAP_M).any() or (xy > room_max[:2] - WALL_GAP_M).any():
        return False
    r = np.linalg.norm(half[:2])
    for other in boxes:
        d = np.linalg.norm(np.subtract(box.center[:2], other.center[:2]))
        if d < r + np.linalg.norm(other.half[:2]) + BOX_GAP_M:
            return False
    return True
