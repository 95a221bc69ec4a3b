"""Writers of each dataset's exact files (the inverse of :mod:`vo_data.datasets.readers`), used by
the fixtures of ``vo-data synth --format``. Header lines, separators, quaternion orders, stamp
formats and image encodings follow docs/real_datasets.md:

- EuRoC: ``mav0/cam0/data.csv`` (``#timestamp [ns],filename``), 8-bit grey ``data/<ns>.png``,
  ``cam0/sensor.yaml`` (``T_BS`` row-major), ``imu0/data.csv`` + ``sensor.yaml`` (noise),
  ``state_groundtruth_estimate0/data.csv`` (17 columns, header with ", ", q w x y z);
- TUM-VI: the same ASL camera and IMU files, 16-bit PNGs, ``mocap0/data.csv`` (8 columns, q w x y z),
  the Kalibr ``dso/camchain.yaml`` (``T_cam_imu``);
- UZH-FPV: ``left_images.txt`` (``id t img/image_0_<k>.png`` with RPG's trailing space),
  3-channel ``img/image_0_<k>.png``, ``imu.txt`` (header without ``id``, rows with it),
  ``groundtruth.txt`` (q x y z w), stamps as ``%.12f`` seconds, and the Kalibr camchain-imucam
  yaml in the sibling ``<env>_calib_snapdragon`` folder.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from vo_data import atomic
from vo_data.datasets.camera import CameraModel
from vo_data.datasets.sequence import ImuNoise
from vo_data.geometry import invert_se3
from vo_data.tartanair import write_png_raw

EUROC_IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
                    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
EUROC_GT_HEADER = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], "
                   "q_RS_z [], v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], "
                   "b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], "
                   "b_a_RS_S_z [m s^-2]")
TUMVI_MOCAP_HEADER = ("#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], "
                      "q_RS_y [], q_RS_z []")
CAM_HEADER = "#timestamp [ns],filename"
UZH_IMAGES_HEADER = "# id timestamp image_name"
UZH_IMU_HEADER = "# timestamp ang_vel_x ang_vel_y ang_vel_z lin_acc_x lin_acc_y lin_acc_z"
UZH_GT_HEADER = "# id timestamp tx ty tz qx qy qz qw"


def seconds_text(ns: int) -> str:
    """Integer nanoseconds as UZH-FPV's ``%.12f`` seconds, exactly (no float)."""
    ns = int(ns)
    return f"{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}000"


def _num(v: float) -> str:
    return repr(float(v))


def image_relpath(fmt: str, index: int, stamp_ns: int) -> str:
    """Where frame ``index`` goes, relative to the sequence folder."""
    if fmt == "uzhfpv":
        return f"img/image_0_{index}.png"
    return f"mav0/cam0/data/{int(stamp_ns)}.png"


def write_image(fmt: str, path: Path, grey: np.ndarray) -> None:
    """Write an (H,W) uint8 grey frame as the dataset stores it: EuRoC 8-bit grey, TUM-VI 16-bit
    (``grey * 257``, so ``>> 8`` gives it back), UZH-FPV 3-channel (RPG's ``bgr8`` extraction)."""
    grey = np.asarray(grey, dtype=np.uint8)
    if fmt == "tumvi":
        img = grey.astype(np.uint16) * 257
    elif fmt == "uzhfpv":
        img = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    else:
        img = grey
    path.parent.mkdir(parents=True, exist_ok=True)
    write_png_raw(path, img)


def _quat(T: np.ndarray, order: str) -> np.ndarray:
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()  # x y z w
    q = q * np.where(q[:, 3:4] < 0, -1.0, 1.0)  # w >= 0, as the datasets print them
    return q[:, [3, 0, 1, 2]] if order == "wxyz" else q


def _write_lines(path: Path, header: str, rows: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(header + "\n" + "".join(r + "\n" for r in rows))


def _kalibr_yaml(camera: CameraModel, rostopic: str) -> str:
    T_cam_imu = invert_se3(camera.T_body_cam_matrix)
    cam = {"T_cam_imu": [[float(v) for v in row] for row in T_cam_imu], "cam_overlaps": [],
           "camera_model": "pinhole", "distortion_coeffs": [float(v) for v in camera.coeffs],
           "distortion_model": camera.distortion, "intrinsics": [float(v) for v in camera.intrinsics],
           "resolution": [camera.width, camera.height], "rostopic": rostopic}
    if camera.time_offset_s:
        cam["timeshift_cam_imu"] = float(camera.time_offset_s)
    return yaml.safe_dump({"cam0": cam}, sort_keys=False, default_flow_style=None)


def _asl_camera_yaml(camera: CameraModel, rate_hz: float) -> str:
    data = ", ".join(_num(v) for v in camera.T_body_cam_matrix.ravel())
    k = ", ".join(_num(v) for v in camera.intrinsics)
    d = ", ".join(_num(v) for v in camera.coeffs)
    return ("# General sensor definitions.\nsensor_type: camera\ncomment: VI-Sensor cam0 (MT9M034)\n"
            "# Sensor extrinsics wrt. the body-frame.\nT_BS:\n  cols: 4\n  rows: 4\n"
            f"  data: [{data}]\n# Camera specific definitions.\nrate_hz: {int(round(rate_hz))}\n"
            f"resolution: [{camera.width}, {camera.height}]\ncamera_model: pinhole\n"
            f"intrinsics: [{k}] #fu, fv, cu, cv\ndistortion_model: radial-tangential\n"
            f"distortion_coefficients: [{d}]\n")


def _asl_imu_yaml(noise: ImuNoise, rate_hz: float) -> str:
    return ("#Default imu sensor yaml file\nsensor_type: imu\ncomment: VI-Sensor IMU (ADIS16448)\n"
            "T_BS:\n  cols: 4\n  rows: 4\n  data: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,"
            " 0.0, 0.0, 0.0, 1.0]\n"
            f"rate_hz: {int(round(rate_hz))}\n\n# inertial sensor noise model parameters (static)\n"
            f"gyroscope_noise_density: {noise.gyro_noise_density!r}\n"
            f"gyroscope_random_walk: {noise.gyro_random_walk!r}\n"
            f"accelerometer_noise_density: {noise.accel_noise_density!r}\n"
            f"accelerometer_random_walk: {noise.accel_random_walk!r}\n")


def uzh_calib_path(seq_folder: Path) -> Path:
    """``<parent>/<env>_calib_snapdragon/camchain-imucam-..<env>_calib_snapdragon_imu.yaml`` for
    a sequence folder named ``<env>_<n>_snapdragon_with_gt``."""
    env = seq_folder.name.split("_snapdragon")[0].rsplit("_", 1)[0]
    calib = f"{env}_calib_snapdragon"
    return seq_folder.parent / calib / f"camchain-imucam-..{calib}_imu.yaml"


def write_texts(fmt: str, folder: Path, camera: CameraModel, camera_hz: float, stamp_ns: np.ndarray,
                imu_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray, imu_hz: float, noise: ImuNoise,
                gt_ns: np.ndarray, T_world_body: np.ndarray, gt_extra: dict[str, np.ndarray],
                calib_path: Path | None = None) -> None:
    """Every text file of the dataset's layout under ``folder`` (images are written separately).

    UZH-FPV's calibration goes to ``calib_path`` (default :func:`uzh_calib_path`).
    """
    folder = Path(folder)
    if fmt in ("euroc", "tumvi"):
        mav = folder / "mav0"
        _write_lines(mav / "cam0" / "data.csv", CAM_HEADER, [f"{int(t)},{int(t)}.png" for t in stamp_ns])
        _write_lines(mav / "imu0" / "data.csv", EUROC_IMU_HEADER,
                     [",".join([str(int(t))] + [_num(v) for v in (*g, *a)]) for t, g, a in zip(imu_ns, gyro, accel)])
        q = _quat(T_world_body, "wxyz")
        p = T_world_body[:, :3, 3]
        if fmt == "euroc":
            (mav / "cam0" / "sensor.yaml").write_text(_asl_camera_yaml(camera, camera_hz))
            (mav / "imu0" / "sensor.yaml").write_text(_asl_imu_yaml(noise, imu_hz))
            ex = [gt_extra["v_world_m_s"], gt_extra["bias_gyro_rad_s"], gt_extra["bias_accel_m_s2"]]
            _write_lines(mav / "state_groundtruth_estimate0" / "data.csv", EUROC_GT_HEADER,
                         [",".join([str(int(t))] + [_num(v) for v in (*p[i], *q[i], *ex[0][i], *ex[1][i], *ex[2][i])])
                          for i, t in enumerate(gt_ns)])
        else:
            _write_lines(mav / "mocap0" / "data.csv", TUMVI_MOCAP_HEADER,
                         [",".join([str(int(t))] + [_num(v) for v in (*p[i], *q[i])]) for i, t in enumerate(gt_ns)])
            (folder / "dso").mkdir(parents=True, exist_ok=True)
            (folder / "dso" / "camchain.yaml").write_text(_kalibr_yaml(camera, "/cam0/image_raw"))
        return
    if fmt != "uzhfpv":
        raise ValueError(f"unknown format {fmt!r}")
    _write_lines(folder / "left_images.txt", UZH_IMAGES_HEADER,
                 [f"{i} {seconds_text(t)} {image_relpath(fmt, i, t)} " for i, t in enumerate(stamp_ns)])
    _write_lines(folder / "imu.txt", UZH_IMU_HEADER,
                 [" ".join([str(i), seconds_text(t)] + [_num(v) for v in (*g, *a)])
                  for i, (t, g, a) in enumerate(zip(imu_ns, gyro, accel))])
    q = _quat(T_world_body, "xyzw")
    p = T_world_body[:, :3, 3]
    _write_lines(folder / "groundtruth.txt", UZH_GT_HEADER,
                 [" ".join([str(i), seconds_text(t)] + [_num(v) for v in (*p[i], *q[i])]) for i, t in enumerate(gt_ns)])
    calib = Path(calib_path) if calib_path is not None else uzh_calib_path(folder)
    calib.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(calib, _kalibr_yaml(camera, "/snappy_cam/stereo_l"))  # outside the partial folder
