"""Frontend + VIO over one camera + IMU store sequence, scored against its ground truth.

:func:`run_vio` runs the KLT frontend (the dataset's OpenVINS preset, RANSAC on undistorted points)
with a method's parameters on every image, feeds its tracks to :class:`vo_rl.vio.estimator.Vio`,
and reports per run: ATE (translation RMSE after SE(3) Umeyama alignment over the span where
ground truth exists), the frontend runtime (measured wall time and the runtime model's), the
fraction of frames with fewer than 8 and 20 tracked features, and the VIO step time.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from vo_data import store as vstore
from vo_data.datasets.camera import CameraModel
from vo_data.datasets.sequence import ImuNoise
from vo_data.errors import UserError
from vo_rl.evaluation.ate import AteResult, ate
from vo_rl.vio.estimator import Vio, VioConfig, VioResult

PRESET_DIR = Path(__file__).resolve().parents[2] / "configs" / "frontend"
#: The OpenVINS frontend preset of each dataset (configs/frontend/<name>.yaml).
DATASET_PRESETS = {"euroc": "euroc", "tumvi": "tum_vi", "uzhfpv": "uzhfpv_indoor"}


@dataclass
class Sequence:
    """A camera + IMU store sequence, loaded for the VIO (images stay in the store)."""

    key: str
    dataset: str
    images: object
    stamp_ns: np.ndarray
    camera: CameraModel
    noise: ImuNoise
    imu_stamp_ns: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    gt_stamp_ns: np.ndarray
    gt_T: np.ndarray
    gt_v: np.ndarray | None


def load_sequence(url: str, key: str) -> Sequence:
    """Open trajectory ``key`` of the store at ``url``; it must be a complete camera + IMU sequence."""
    g = vstore.trajectory_group(vstore.open_store(url), key)
    if not vstore.is_complete(g):
        raise UserError(f"{url}/{key}: incomplete; expected a finished `vo-data convert`")
    if not vstore.is_camera_imu(g):
        raise UserError(f"{url}/{key}: not a camera + IMU sequence (kind {g.attrs.get('kind')!r}); expected "
                        "one converted from EuRoC, TUM-VI or UZH-FPV")
    gt_v = g["gt/v_world_m_s"][:] if "gt/v_world_m_s" in g else None
    return Sequence(key, g.attrs["dataset"], g["images/nominal"], g["stamp_ns"][:],
                    CameraModel.from_attrs(g.attrs["camera_model"]), ImuNoise.from_attrs(g.attrs["imu"]),
                    g["imu/stamp_ns"][:], g["imu/gyro_rad_s"][:], g["imu/accel_m_s2"][:],
                    g["gt/stamp_ns"][:], g["gt/T_world_body"][:], gt_v)


@dataclass
class RunResult:
    """One run: the VIO's output and the figures."""

    vio: VioResult
    ate: AteResult
    frontend_ms_mean: float
    frontend_model_ms_mean: float
    frac_below_8: float
    frac_below_20: float
    vio_step_ms_mean: float
    frames: int


def run_once(seq: Sequence, params, vio_cfg: VioConfig = VioConfig(), frontend_config=None,
             progress: Callable[[int], None] | None = None, frames: int | None = None,
             runtime_cfg=None) -> RunResult:
    """Frontend with fixed ``params`` (``FrontendParams``) + VIO over the sequence."""
    from vo_rl.frontend import KLTFrontend, load_frontend_preset
    from vo_rl.scoring.runtime_model import RuntimeModelConfig, update_runtime_us

    if frontend_config is None:
        frontend_config, _ = load_frontend_preset(PRESET_DIR / f"{DATASET_PRESETS[seq.dataset]}.yaml")
    fe = KLTFrontend(frontend_config, seq.camera.K, seq.camera.undistort)
    vio = Vio(seq.camera, seq.noise, seq.imu_stamp_ns, seq.gyro, seq.accel, vio_cfg,
              (seq.gt_stamp_ns, seq.gt_T, seq.gt_v))
    n = len(seq.stamp_ns) if frames is None else min(frames, len(seq.stamp_ns))
    chunk = seq.images.chunks[0]
    total_s, tracked, counters = [], [], []
    for start in range(0, n, chunk):
        block = seq.images[start:min(start + chunk, n)]
        for j, img in enumerate(block):
            r = fe.update(img, params)
            total_s.append(r.timings_s["total"])
            tracked.append(r.n_tracked if not r.detected_on_current else r.n_features)
            counters.append((r.n_klt, params.patch_size, r.n_ransac, r.N_ransac))
            vio.add_frame(int(seq.stamp_ns[start + j]), r.ids, r.pts)
        if progress is not None:
            progress(len(block))
    res = vio.result()
    # ground truth only where it exists (it starts after the images: the pickup)
    inside = (res.stamp_ns >= seq.gt_stamp_ns[0]) & (res.stamp_ns <= seq.gt_stamp_ns[-1])
    a = ate(res.stamp_ns[inside], res.T_world_body[inside, :3, 3], seq.gt_stamp_ns, seq.gt_T[:, :3, 3],
            max_diff_ns=int(np.median(np.diff(seq.gt_stamp_ns))))
    c = np.asarray(counters, np.float64)
    model_us = update_runtime_us(runtime_cfg or RuntimeModelConfig(), c[:, 0], c[:, 1], c[:, 2], c[:, 3])
    tr = np.asarray(tracked)
    return RunResult(res, a, float(np.mean(total_s)) * 1e3, float(model_us.mean()) * 1e-3,
                     float((tr < 8).mean()), float((tr < 20).mean()),
                     float(res.step_s.mean()) * 1e3, n)
