"""Camera models of the real datasets: pinhole with radial-tangential or equidistant distortion.

Conventions (Kalibr's, which EuRoC, TUM-VI and UZH-FPV follow):

- camera axes are OpenCV's (x right, y down, z forward); ``T_body_cam`` maps camera points to the
  body (IMU) frame, ``p_B = T_body_cam @ p_C`` (EuRoC's ``T_BS``, inverse of Kalibr's ``T_cam_imu``);
- ``radtan``: OpenCV's plumb-bob model with coefficients ``[k1, k2, p1, p2]`` (k3 = 0);
- ``equidistant``: Kannala-Brandt with ``[k1, k2, k3, k4]``, ``theta_d = theta (1 + k1 theta^2 +
  k2 theta^4 + k3 theta^6 + k4 theta^8)``, which is OpenCV's ``cv::fisheye`` model;
- ``none``: an undistorted pinhole;
- ``time_offset_s``: Kalibr's ``timeshift_cam_imu``, ``t_imu = t_cam + time_offset_s``.

Projection and the point undistortion the frontend uses go through OpenCV (``cv2.projectPoints``,
``cv2.undistortPoints`` and their ``cv2.fisheye`` variants, with OpenCV's default iteration counts:
the calls OpenVINS makes). :meth:`CameraModel.rays` (pixel -> viewing ray, for the fixture
renderer) is written here because OpenCV's inverses return ``x/z``, which cannot represent the rays
at or beyond 90 degrees off axis that TUM-VI's 190-degree lens sees; it is checked against OpenCV
where both are defined.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import cv2
import numpy as np

from vo_data.errors import UserError

DISTORTIONS = ("radtan", "equidistant", "none")
# Names the dataset files use for each model.
_DISTORTION_ALIASES = {"radtan": "radtan", "radial-tangential": "radtan", "plumb_bob": "radtan",
                       "equidistant": "equidistant", "equi": "equidistant", "fisheye": "equidistant",
                       "kannala-brandt": "equidistant", "none": "none"}
RAY_NEWTON_ITERS = 30
RADTAN_RAY_ITERS = 200


def distortion_name(value: Any, where: str) -> str:
    """Our name (``radtan``, ``equidistant``, ``none``) of a dataset file's distortion model."""
    name = _DISTORTION_ALIASES.get(str(value).strip().lower())
    if name is None:
        raise UserError(f"{where}: distortion model {value!r}; expected one of "
                        f"{sorted(_DISTORTION_ALIASES)}")
    return name


@dataclass(frozen=True)
class CameraModel:
    """One calibrated camera.

    Attributes:
        width, height: image size in pixels.
        intrinsics: (fx, fy, cx, cy) in pixels.
        distortion: ``radtan``, ``equidistant`` or ``none``.
        coeffs: the 4 distortion coefficients (empty for ``none``).
        T_body_cam: (4,4) nested tuple, camera -> body (IMU) frame.
        time_offset_s: ``t_imu = t_cam + time_offset_s``.
    """

    width: int
    height: int
    intrinsics: tuple[float, float, float, float]
    distortion: str
    coeffs: tuple[float, ...]
    T_body_cam: tuple[tuple[float, ...], ...] = tuple(tuple(float(i == j) for j in range(4)) for i in range(4))
    time_offset_s: float = 0.0

    def __post_init__(self) -> None:
        if self.distortion not in DISTORTIONS:
            raise ValueError(f"distortion must be one of {DISTORTIONS}, got {self.distortion!r}")
        want = 0 if self.distortion == "none" else 4
        if len(self.coeffs) != want:
            raise ValueError(f"{self.distortion} takes {want} coefficients, got {len(self.coeffs)}")
        T = np.asarray(self.T_body_cam, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"T_body_cam must be 4x4, got {T.shape}")

    # ------------------------------------------------------------------ matrices
    @property
    def K(self) -> np.ndarray:
        """(3,3) float64 pinhole matrix."""
        fx, fy, cx, cy = self.intrinsics
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @property
    def D(self) -> np.ndarray:
        """Distortion coefficients as OpenCV wants them: (4,) plumb-bob or (4,1) fisheye."""
        if self.distortion == "equidistant":
            return np.asarray(self.coeffs, dtype=np.float64).reshape(4, 1)
        return np.asarray(self.coeffs or (0.0, 0.0, 0.0, 0.0), dtype=np.float64)

    @property
    def T_body_cam_matrix(self) -> np.ndarray:
        """(4,4) float64 ``T_body_cam``."""
        return np.asarray(self.T_body_cam, dtype=np.float64)

    @property
    def max_focal_px(self) -> float:
        """max(fx, fy): what OpenVINS divides its 2 px RANSAC threshold by."""
        return float(max(self.intrinsics[0], self.intrinsics[1]))

    # ------------------------------------------------------------------ projection
    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N,3) camera-frame points: ((N,2) float64 pixels, (N,) bool in front of the camera).

        Points with z <= 0 get NaN pixels (OpenCV's models divide by z first).
        """
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        front = p[:, 2] > 1e-9
        out = np.full((len(p), 2), np.nan)
        if front.any():
            obj = np.ascontiguousarray(p[front]).reshape(-1, 1, 3)
            zero = np.zeros(3)
            if self.distortion == "equidistant":
                px, _ = cv2.fisheye.projectPoints(obj, zero, zero, self.K, self.D)
            else:
                px, _ = cv2.projectPoints(obj, zero, zero, self.K, self.D)
            out[front] = px.reshape(-1, 2)
        return out, front

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """(N,2) distorted pixels -> (N,2) normalised undistorted coordinates (x/z, y/z), float64.

        OpenVINS's ``CamRadtan``/``CamEqui::undistort_f``: ``cv2.undistortPoints(pt, K, D)`` or
        ``cv2.fisheye.undistortPoints(pt, K, D)`` with OpenCV's default criteria (5 fixed-point
        iterations for radtan, up to 10 for fisheye).
        """
        pts = np.ascontiguousarray(np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2))
        if len(pts) == 0:
            return np.zeros((0, 2))
        if self.distortion == "equidistant":
            out = cv2.fisheye.undistortPoints(pts, self.K, self.D)
        elif self.distortion == "radtan":
            out = cv2.undistortPoints(pts, self.K, self.D)
        else:
            fx, fy, cx, cy = self.intrinsics
            return np.stack([(pts[:, 0, 0] - cx) / fx, (pts[:, 0, 1] - cy) / fy], axis=1)
        return out.reshape(-1, 2)

    def rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(N,3) unit camera-frame viewing rays through pixels (u, v), accurate to ~1e-12.

        ``equidistant``: theta from theta_d by Newton's method, so rays beyond 90 degrees come out
        right (z < 0). ``radtan``: OpenCV's iterative undistortion run to convergence.
        """
        u = np.asarray(u, dtype=np.float64).ravel()
        v = np.asarray(v, dtype=np.float64).ravel()
        fx, fy, cx, cy = self.intrinsics
        xd, yd = (u - cx) / fx, (v - cy) / fy
        if self.distortion == "equidistant":
            k1, k2, k3, k4 = self.coeffs
            rd = np.hypot(xd, yd)
            theta = rd.copy()
            for _ in range(RAY_NEWTON_ITERS):
                t2 = theta * theta
                f = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - rd
                df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
                theta = theta - f / df
            scale = np.where(rd > 1e-15, np.sin(theta) / np.maximum(rd, 1e-300), 1.0)
            d = np.stack([xd * scale, yd * scale, np.cos(theta)], axis=1)
        elif self.distortion == "radtan":
            pts = np.stack([u, v], axis=1).reshape(-1, 1, 2)
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, RADTAN_RAY_ITERS, 1e-14)
            n = cv2.undistortPoints(pts, self.K, self.D, None, None, None, crit).reshape(-1, 2)
            d = np.concatenate([n, np.ones((len(n), 1))], axis=1)
        else:
            d = np.stack([xd, yd, np.ones_like(xd)], axis=1)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    # ------------------------------------------------------------------ store attrs
    def to_attrs(self) -> dict[str, Any]:
        """The JSON form stored in a trajectory group's ``camera_model`` attr."""
        return {"model": "pinhole", "distortion": self.distortion,
                "intrinsics": [float(v) for v in self.intrinsics],
                "coeffs": [float(v) for v in self.coeffs], "resolution": [int(self.width), int(self.height)],
                "T_body_cam": [[float(v) for v in row] for row in self.T_body_cam],
                "time_offset_s": float(self.time_offset_s)}

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any]) -> "CameraModel":
        """Inverse of :meth:`to_attrs`."""
        w, h = attrs["resolution"]
        return cls(int(w), int(h), tuple(float(v) for v in attrs["intrinsics"]), str(attrs["distortion"]),
                   tuple(float(v) for v in attrs["coeffs"]),
                   tuple(tuple(float(v) for v in row) for row in attrs["T_body_cam"]),
                   float(attrs.get("time_offset_s", 0.0)))


def camera_from_values(where: str, resolution: Any, intrinsics: Any, distortion: Any, coeffs: Any,
                       T_body_cam: np.ndarray, time_offset_s: float = 0.0,
                       camera_model: Any = "pinhole") -> CameraModel:
    """A :class:`CameraModel` from a calibration file's values, each checked (``where`` names the file)."""
    if str(camera_model).strip().lower() != "pinhole":
        raise UserError(f"{where}: camera_model {camera_model!r}; expected pinhole (omni/eucm/ds "
                        "are not supported)")
    try:
        w, h = (int(v) for v in resolution)
    except (TypeError, ValueError):
        raise UserError(f"{where}: resolution {resolution!r}; expected [width, height]") from None
    try:
        k = tuple(float(v) for v in intrinsics)
    except (TypeError, ValueError):
        k = ()
    if len(k) != 4 or not all(np.isfinite(k)) or k[0] <= 0 or k[1] <= 0:
        raise UserError(f"{where}: intrinsics {intrinsics!r}; expected [fu, fv, cu, cv] with fu, fv > 0")
    name = distortion_name(distortion, where)
    try:
        c = tuple(float(v) for v in (coeffs or ()))
    except (TypeError, ValueError):
        raise UserError(f"{where}: distortion coefficients {coeffs!r}; expected numbers") from None
    if name == "none" and not any(c):
        c = ()
    want = 0 if name == "none" else 4
    if len(c) != want or not all(np.isfinite(c)):
        raise UserError(f"{where}: {len(c)} distortion coefficient(s) for {name}; expected {want}")
    T = np.asarray(T_body_cam, dtype=np.float64)
    R = T[:3, :3]
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]) or np.abs(R @ R.T - np.eye(3)).max() > 1e-6:
        raise UserError(f"{where}: camera extrinsics are not a rigid 4x4 transform (rotation "
                        "orthonormal to 1e-6, last row [0,0,0,1])")
    return CameraModel(w, h, k, name, c, tuple(tuple(float(v) for v in row) for row in T), float(time_offset_s))
