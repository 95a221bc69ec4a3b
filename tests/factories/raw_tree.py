"""Test factory: tiny raw TartanAirV2 trajectories with known contents, written with the
tartanair writers (random pixels, so any mix-up of frames, channels or files shows)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from vo_data import tartanair as ta


@dataclass
class RawContents:
    """What was written: the arrays a correct converter must reproduce."""

    path: Path
    rgb: np.ndarray  # (T,H,W,3) uint8
    depth_m: np.ndarray  # (T,H,W) float32
    flow_px: np.ndarray  # (T-1,H,W,2) float32, multiples of 1/64
    flow_mask: np.ndarray  # (T-1,H,W) uint8
    xyz: np.ndarray  # (T,3) NED world positions
    quat_xyzw: np.ndarray  # (T,4) body-to-world rotations, NED body axes


def write_raw(root: Path, env: str = "Fixture", name: str = "P000", frames: int = 6, height: int = 12,
              width: int = 16, seed: int = 0, difficulty: str = "Data_easy",
              flow_style: str = "png") -> RawContents:
    """Write one raw trajectory ``root/env/difficulty/name`` and return what it holds."""
    rng = np.random.default_rng(seed)
    p = Path(root) / env / difficulty / name
    for d in (ta.image_dir(), ta.depth_dir(), ta.flow_dir()):
        (p / d).mkdir(parents=True, exist_ok=True)
    t, h, w = frames, height, width
    rgb = rng.integers(0, 256, (t, h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.1, 80.0, (t, h, w)).astype(np.float32)
    depth[:, 0, 0] = 1e4  # "sky": very large but finite
    flow = (rng.integers(-4000, 4000, (t - 1, h, w, 2)) / 64.0).astype(np.float32)
    mask = rng.choice(np.array([0, 0, 0, 1, 10, 100], np.uint8), (t - 1, h, w))
    xyz = rng.normal(0.0, 3.0, (t, 3))
    quat = Rotation.random(t, random_state=seed).as_quat()
    for i in range(t):
        ta.write_rgb(p / ta.image_dir() / ta.rgb_name(i), rgb[i])
        ta.write_depth(p / ta.depth_dir() / ta.depth_name(i), depth[i])
    for i in range(t - 1):
        path = p / ta.flow_dir() / ta.flow_name(i, style=flow_style)
        if flow_style == "npz":
            ta.write_flow_npz(path, flow[i], mask[i])
        else:
            ta.write_flow_png(path, flow[i], mask[i])
    lines = [" ".join(repr(float(v)) for v in (*a, *q)) for a, q in zip(xyz, quat)]
    (p / ta.pose_file()).write_text("\n".join(lines) + "\n")
    return RawContents(p, rgb, depth, flow, mask, xyz, quat)
