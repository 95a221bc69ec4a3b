"""Test factory: tiny stores whose regime images encode (trajectory, frame, regime), written with
vo_data.store, so any mix-up of frames, regimes or trajectories in a reader shows."""

from __future__ import annotations

import numpy as np

from vo_data import store as vstore
from vo_data.regimes import Regime

REGIMES = (Regime.NOMINAL, Regime.BLUR, Regime.BLUR_NOISE)


def code(traj: int, frame: int, regime: int) -> int:
    """Pixel value identifying (trajectory, frame, regime) in the coded test store."""
    return (traj * 61 + frame * 3 + regime) % 251


def make_coded_store(path, n_frames=(50, 37), size=8, chunk_frames=8, rate_hz=10.0):
    """A store whose images/<regime>[t] are filled with _code(traj, t, regime) and flow_px[t] = t."""
    root = vstore.create_store(path)
    for ti, t_len in enumerate(n_frames):
        key = f"Coded/Data_easy/P{ti:03d}"
        attrs = dict(rate_hz=rate_hz, width=size, height=size,
                     K=[[size / 2, 0, (size - 1) / 2], [0, size / 2, (size - 1) / 2], [0, 0, 1]],
                     camera="test", world_frame="ned", camera_axes="opencv", source="coded")
        arrays = {k: v for k, v in vstore.base_arrays(t_len, size, size).items()
                  if k in ("flow_px", "flow_mask", "stamp_s")}
        g = vstore.begin_trajectory(root, key, attrs, arrays, chunk_frames=chunk_frames)
        flow = np.broadcast_to(np.arange(t_len - 1, dtype=np.float32)[:, None, None, None],
                               (t_len - 1, size, size, 2)).copy()
        vstore.write_frames(g["flow_px"], 0, flow)
        vstore.write_frames(g["flow_mask"], 0, np.zeros((t_len - 1, size, size), np.uint8))
        vstore.write_frames(g["stamp_s"], 0, np.arange(t_len) / rate_hz)
        for ri, regime in enumerate(REGIMES):
            arr = vstore.add_array(g, regime.array_path, (t_len, size, size), np.uint8,
                                   chunk_frames=chunk_frames)
            img = np.array([np.full((size, size), code(ti, f, ri), np.uint8) for f in range(t_len)])
            vstore.write_frames(arr, 0, img)
            vstore.mark_array_complete(arr)
        vstore.mark_complete(g)
    return str(path)
