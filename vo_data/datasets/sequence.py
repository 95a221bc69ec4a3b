"""What every real-dataset reader returns: one camera's images with int64 stamps, the camera model,
the IMU with its noise figures, and the ground truth at its own stamps.

Conventions of the returned arrays (the store keeps them as they are):

- stamps are int64 nanoseconds of the dataset's own clock (camera stamps as the files give them;
  the camera-to-IMU offset stays in :attr:`CameraModel.time_offset_s`);
- ``gyro_rad_s`` / ``accel_m_s2``: (N,3) float64 in the IMU frame, the accelerometer giving
  specific force (about +9.8 m/s^2 up at rest);
- ``T_world_body``: (M,4,4) float64 body (IMU) -> world poses of the dataset's ground-truth frame,
  built from the quaternion order each file uses (ASL CSVs ``w x y z``, UZH-FPV ``x y z w``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vo_data.datasets.camera import CameraModel

FORMATS = ("euroc", "tumvi", "uzhfpv")
#: Key prefix (the store's ``env`` level) of each format.
DATASET_NAMES = {"euroc": "EuRoC", "tumvi": "TUM-VI", "uzhfpv": "UZH-FPV"}


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise (Kalibr/EuRoC units) and where the figures come from.

    Attributes:
        gyro_noise_density: rad/s/sqrt(Hz).
        gyro_random_walk: rad/s^2/sqrt(Hz).
        accel_noise_density: m/s^2/sqrt(Hz).
        accel_random_walk: m/s^3/sqrt(Hz).
        gravity_m_s2: gravity magnitude the dataset's tools use.
        source: the file the figures were read from, or ``published: ...`` for the dataset's
            published figures (used when the sequence carries none).
    """

    gyro_noise_density: float
    gyro_random_walk: float
    accel_noise_density: float
    accel_random_walk: float
    gravity_m_s2: float = 9.81
    source: str = ""

    def to_attrs(self) -> dict[str, Any]:
        """JSON form (the ``imu`` attr of a trajectory group)."""
        return {"gyroscope_noise_density": self.gyro_noise_density,
                "gyroscope_random_walk": self.gyro_random_walk,
                "accelerometer_noise_density": self.accel_noise_density,
                "accelerometer_random_walk": self.accel_random_walk,
                "gravity_m_s2": self.gravity_m_s2, "noise_source": self.source}

    @classmethod
    def from_attrs(cls, a: dict[str, Any]) -> "ImuNoise":
        """Inverse of :meth:`to_attrs`."""
        return cls(float(a["gyroscope_noise_density"]), float(a["gyroscope_random_walk"]),
                   float(a["accelerometer_noise_density"]), float(a["accelerometer_random_walk"]),
                   float(a.get("gravity_m_s2", 9.81)), str(a.get("noise_source", "")))


# The datasets' published figures (REAL_FORMATS.md: EuRoC imu0/sensor.yaml; OpenVINS's tum_vi and
# uzhfpv_indoor kalibr_imu_chain.yaml, the latter reusing EuRoC's).
PUBLISHED_NOISE = {
    "euroc": ImuNoise(1.6968e-4, 1.9393e-5, 2.0e-3, 3.0e-3, 9.81,
                      "published: EuRoC imu0/sensor.yaml (ADIS16448)"),
    "tumvi": ImuNoise(0.00016, 2.2e-05, 0.0028, 0.00086, 9.80766,
                      "published: OpenVINS config/tum_vi/kalibr_imu_chain.yaml"),
    "uzhfpv": ImuNoise(1.6968e-4, 1.9393e-5, 2.0e-3, 3.0e-3, 9.8065,
                       "published: OpenVINS config/uzhfpv_indoor/kalibr_imu_chain.yaml (EuRoC's figures)"),
}


@dataclass
class Sequence:
    """One sequence of a real dataset, read and checked (nothing decoded yet but the text files).

    Attributes:
        dataset: ``euroc``, ``tumvi`` or ``uzhfpv``.
        name: the sequence folder's name (the store key's last part).
        path: the sequence folder.
        camera_id: ``cam0`` (the camera read).
        camera: its model.
        image_paths: one PNG per frame, in stamp order.
        stamp_ns: (T,) int64 camera stamps.
        imu_stamp_ns, gyro_rad_s, accel_m_s2: the IMU, (N,), (N,3), (N,3).
        imu_noise: the IMU's noise figures.
        gt_stamp_ns, T_world_body: ground truth at its own stamps, (M,), (M,4,4).
        gt_extra: further per-gt-row arrays the file carries (EuRoC: ``v_world_m_s``,
            ``bias_gyro_rad_s``, ``bias_accel_m_s2``), each (M,3).
        sources: which file each part came from (recorded in the store).
    """

    dataset: str
    name: str
    path: Path
    camera_id: str
    camera: CameraModel
    image_paths: list[Path]
    stamp_ns: np.ndarray
    imu_stamp_ns: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray
    imu_noise: ImuNoise
    gt_stamp_ns: np.ndarray
    T_world_body: np.ndarray
    gt_extra: dict[str, np.ndarray] = field(default_factory=dict)
    sources: dict[str, str] = field(default_factory=dict)

    @property
    def key(self) -> str:
        """Store key ``<Dataset>/<camera>/<name>``, e.g. ``EuRoC/cam0/MH_01_easy``."""
        return f"{DATASET_NAMES[self.dataset]}/{self.camera_id}/{self.name}"

    @property
    def frames(self) -> int:
        return len(self.image_paths)

    @property
    def rate_hz(self) -> float:
        """Camera rate from the stamps (median step); never hard-coded."""
        return rate_from_stamps(self.stamp_ns)


def rate_from_stamps(stamp_ns: np.ndarray) -> float:
    """1 / median stamp step, Hz (0 for fewer than 2 stamps)."""
    if len(stamp_ns) < 2:
        return 0.0
    return float(1e9 / np.median(np.diff(np.asarray(stamp_ns, dtype=np.int64))))
