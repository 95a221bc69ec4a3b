"""Each dataset's sensor set-up as published (cam0 calibration, rates, IMU noise): what the
fixtures of ``vo-data synth --format`` imitate. Sources: docs/real_datasets.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vo_data.datasets.camera import CameraModel
from vo_data.datasets.sequence import PUBLISHED_NOISE, ImuNoise
from vo_data.geometry import invert_se3


@dataclass(frozen=True)
class Profile:
    """A dataset's sensors.

    Attributes:
        camera: cam0's model (calibration, resolution, extrinsics, time offset).
        camera_hz, imu_hz, gt_hz: sensor rates the fixtures use.
        noise: IMU noise figures.
        start_ns: a typical first stamp (ASL: Unix ns; UZH-FPV: a since-boot clock).
        gt_delay_s: how much later the ground truth starts than the images (the pickup).
    """

    camera: CameraModel
    camera_hz: float
    imu_hz: float
    gt_hz: float
    noise: ImuNoise
    start_ns: int
    gt_delay_s: float


def _rows(m: np.ndarray) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(float(v) for v in r) for r in m)


_EUROC_T_BS = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0]])
_TUMVI_T_CAM_IMU = np.array([
    [-0.9995250378696743, 0.029615343885863205, -0.008522328211654736, 0.04727988224914392],
    [0.0075019185074052044, -0.03439736061393144, -0.9993800792498829, -0.047443232143367084],
    [-0.02989013031643309, -0.998969345370175, 0.03415885127385616, -0.0681999605066297],
    [0.0, 0.0, 0.0, 1.0]])
_UZH_T_CAM_IMU = np.array([
    [-0.028228787368606456, -0.999601488301944, 1.2175294828553618e-05, 0.02172388268966517],
    [0.014401251861751119, -0.00041887083271471837, -0.9998962088597202, -6.605455433829172e-05],
    [0.999497743623523, -0.028225682131089447, 0.014407337010089172, -0.00048817563004522853],
    [0.0, 0.0, 0.0, 1.0]])


def _orthonormal(T: np.ndarray) -> np.ndarray:
    """The printed matrices are orthonormal to ~1e-9; snap the rotation (SVD) so the fixture's
    frames are exact and the readers' 1e-6 rigidity check has nothing to forgive."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = T.copy()
    out[:3, :3] = U @ Vt
    return out


PROFILES = {
    "euroc": Profile(
        CameraModel(752, 480, (458.654, 457.296, 367.215, 248.375), "radtan",
                    (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05), _rows(_orthonormal(_EUROC_T_BS))),
        20.0, 200.0, 200.0, PUBLISHED_NOISE["euroc"], 1403636579763555584, 1.0),
    "tumvi": Profile(
        CameraModel(512, 512, (190.97847715128717, 190.9733070521226, 254.93170605935475, 256.8974428996504),
                    "equidistant", (0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202,
                                    0.00020293673591811182),
                    _rows(invert_se3(_orthonormal(_TUMVI_T_CAM_IMU)))),
        20.0, 200.0, 120.0, PUBLISHED_NOISE["tumvi"], 1520530308199447626, 0.5),
    "uzhfpv": Profile(
        CameraModel(640, 480, (278.66723066149086, 278.48991409740296, 319.75221200593535, 241.96858910358173),
                    "equidistant", (-0.013721808247486035, 0.020727425669427896, -0.012786476702685545,
                                    0.0025242267320687625),
                    _rows(invert_se3(_orthonormal(_UZH_T_CAM_IMU))), -0.016684572091862235),
        30.0, 500.0, 500.0, PUBLISHED_NOISE["uzhfpv"], 4908790000000, 0.5),
}
