"""Readers of EuRoC, TUM-VI (ASL layout) and UZH-FPV sequences into a :class:`Sequence`.

Layouts (facts and sources in docs/real_datasets.md)::

    EuRoC   SEQ/mav0/cam0/{data.csv, data/<ns>.png, sensor.yaml}  SEQ/mav0/imu0/{data.csv, sensor.yaml}
            SEQ/mav0/state_groundtruth_estimate0/data.csv   (17 columns, q w x y z)
    TUM-VI  SEQ/mav0/cam0/...  SEQ/mav0/imu0/data.csv  SEQ/mav0/mocap0/data.csv (8 columns, q w x y z)
            calibration: SEQ/dso/camchain.yaml (Kalibr) or SEQ/mav0/cam0/sensor.yaml (ASL)
    UZH-FPV SEQ/{left_images.txt, imu.txt, groundtruth.txt, img/image_0_<k>.png}
            calibration: a Kalibr ``camchain-imucam-*.yaml`` in SEQ or in a sibling ``*calib*`` folder

A calibration file can always be named explicitly (``calib``): a Kalibr camchain(-imucam) yaml or
an ASL ``sensor.yaml``, told apart by their keys. Each reader checks every row (column count,
numbers, strictly increasing stamps, unit quaternions) and that the image list and the image folder
agree, and raises a :class:`UserError` naming the file and line of the first problem.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Callable

import numpy as np
from scipy.spatial.transform import Rotation

from vo_data.datasets.camera import CameraModel, camera_from_values
from vo_data.datasets.sequence import PUBLISHED_NOISE, ImuNoise, Sequence
from vo_data.datasets.text import (Rows, check_columns, check_increasing, need, parse_floats,
                                   parse_int_ns, parse_seconds_ns, read_rows, read_yaml)
from vo_data.errors import UserError
from vo_data.geometry import invert_se3, se3

QUAT_NORM_TOL = 1e-3
NOISE_KEYS = ("gyroscope_noise_density", "gyroscope_random_walk", "accelerometer_noise_density",
              "accelerometer_random_walk")
Stamp = Callable[[str, str], int]


# ----------------------------------------------------------------------------- calibration
def _matrix(value: Any, where: str, what: str) -> np.ndarray:
    """A 4x4 matrix from a list of 4 rows or an ASL ``{rows, cols, data}`` (row-major) mapping."""
    try:
        if isinstance(value, dict):
            rows, cols = int(value["rows"]), int(value["cols"])
            m = np.asarray(value["data"], dtype=np.float64).reshape(rows, cols)
        else:
            m = np.asarray(value, dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        m = np.zeros(0)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise UserError(f"{where}: {what} is not a 4x4 matrix; expected 4 rows of 4 numbers")
    return m


def camera_from_asl_sensor(path: Path) -> CameraModel:
    """An ASL ``sensor.yaml`` (EuRoC cam0): ``T_BS`` is T_body_cam, row-major."""
    d = read_yaml(path, "ASL camera sensor.yaml")
    what = "ASL camera sensor.yaml"
    T = _matrix(need(d, "T_BS", path, what), str(path), "T_BS")
    return camera_from_values(str(path), need(d, "resolution", path, what), need(d, "intrinsics", path, what),
                              need(d, "distortion_model", path, what),
                              need(d, "distortion_coefficients", path, what), T,
                              camera_model=d.get("camera_model", "pinhole"))


def camera_from_kalibr(path: Path, camera_id: str = "cam0") -> CameraModel:
    """A Kalibr camchain(-imucam) yaml: ``T_cam_imu`` (IMU -> camera) is inverted; ``T_imu_cam``
    is used as it is; no extrinsics gives the identity; ``timeshift_cam_imu`` is the time offset."""
    d = read_yaml(path, "Kalibr camchain yaml")
    cam = d.get(camera_id)
    if not isinstance(cam, dict):
        raise UserError(f"{path}: no {camera_id!r} section; expected a Kalibr camchain with "
                        f"{camera_id}: {{intrinsics, distortion_model, ...}}")
    what = f"Kalibr {camera_id} section"
    if "T_imu_cam" in cam:
        T = _matrix(cam["T_imu_cam"], str(path), f"{camera_id}.T_imu_cam")
    elif "T_cam_imu" in cam:
        T = invert_se3(_matrix(cam["T_cam_imu"], str(path), f"{camera_id}.T_cam_imu"))
    else:
        T = np.eye(4)
    shift = cam.get("timeshift_cam_imu", 0.0)
    try:
        shift = float(shift)
    except (TypeError, ValueError):
        raise UserError(f"{path}: {camera_id}.timeshift_cam_imu {shift!r}; expected seconds") from None
    return camera_from_values(str(path), need(cam, "resolution", path, what), need(cam, "intrinsics", path, what),
                              need(cam, "distortion_model", path, what), cam.get("distortion_coeffs", []), T,
                              shift, cam.get("camera_model", "pinhole"))


def camera_from_file(path: Path, camera_id: str = "cam0") -> CameraModel:
    """Either calibration format, told apart by its keys (``T_BS`` + ``intrinsics`` = ASL)."""
    d = read_yaml(path, "camera calibration")
    if "intrinsics" in d and "T_BS" in d:
        return camera_from_asl_sensor(path)
    if camera_id in d:
        return camera_from_kalibr(path, camera_id)
    raise UserError(f"{path}: neither an ASL sensor.yaml (T_BS, intrinsics) nor a Kalibr camchain "
                    f"({camera_id}: ...); expected one of them")


def noise_from_yaml(path: Path, dataset: str) -> ImuNoise | None:
    """The 4 Kalibr/ASL noise keys of a yaml (top level or under ``imu0``), or None without them."""
    d = read_yaml(path, "IMU yaml")
    if isinstance(d.get("imu0"), dict):
        d = d["imu0"]
    if not all(k in d for k in NOISE_KEYS):
        return None
    vals = []
    for k in NOISE_KEYS:
        try:
            v = float(d[k])
        except (TypeError, ValueError):
            v = float("nan")
        if not (np.isfinite(v) and v > 0):
            raise UserError(f"{path}: {k} = {d[k]!r}; expected a positive number")
        vals.append(v)
    g = PUBLISHED_NOISE[dataset].gravity_m_s2
    return ImuNoise(vals[0], vals[1], vals[2], vals[3], g, str(path))


def _noise(dataset: str, candidates: list[Path]) -> ImuNoise:
    for p in candidates:
        if p.is_file():
            found = noise_from_yaml(p, dataset)
            if found is not None:
                return found
    return PUBLISHED_NOISE[dataset]


# ----------------------------------------------------------------------------- rows -> arrays
def _stamps(rows: Rows, col: int, parse: Stamp, what: str) -> np.ndarray:
    out = np.empty(len(rows.fields), np.int64)
    for i, f in enumerate(rows.fields):
        out[i] = parse(f[col], rows.where(i))
    check_increasing(out, rows, what)
    return out


def _floats(rows: Rows, cols: slice, what: str) -> np.ndarray:
    return np.array([parse_floats(f[cols], rows.where(i), what) for i, f in enumerate(rows.fields)],
                    dtype=np.float64)


def read_imu(path: Path, sep: str | None, parse: Stamp, with_id: bool | None) -> tuple[np.ndarray, ...]:
    """(stamp_ns, gyro, accel) of an IMU file whose columns are ``[id] t gx gy gz ax ay az``.

    ``with_id`` None: decided by the column count (8 = with an id), as UZH-FPV's headers disagree.
    """
    rows = read_rows(path, sep, "IMU samples")
    allowed = (7, 8) if with_id is None else ((8,) if with_id else (7,))
    n = check_columns(rows, allowed, "[id] timestamp gyro_xyz[rad/s] accel_xyz[m/s^2]")
    o = n - 7
    stamps = _stamps(rows, o, parse, "IMU")
    vals = _floats(rows, slice(o + 1, o + 7), "IMU")
    return stamps, vals[:, 0:3], vals[:, 3:6]


def read_poses(path: Path, sep: str | None, parse: Stamp, columns: tuple[int, ...], quat: str,
               layout: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, Rows]:
    """(stamp_ns, T_world_body (M,4,4), all numeric columns after the stamp, rows) of a pose file.

    Rows are ``[id] t px py pz q(4) ...``: ``columns`` are the allowed column counts (``layout``
    describes them in errors); ``quat`` is ``wxyz`` (ASL) or ``xyzw`` (UZH-FPV, whose 9-column
    form has a leading id).
    """
    rows = read_rows(path, sep, "ground-truth poses")
    n = check_columns(rows, columns, layout)
    o = 1 if (quat == "xyzw" and n == 9) else 0  # UZH-FPV: an id column before the stamp
    stamps = _stamps(rows, o, parse, "ground-truth")
    vals = _floats(rows, slice(o + 1, n), "ground-truth")
    q = vals[:, 3:7]
    q_xyzw = q[:, [1, 2, 3, 0]] if quat == "wxyz" else q
    norm = np.linalg.norm(q_xyzw, axis=1)
    bad = np.nonzero(np.abs(norm - 1.0) > QUAT_NORM_TOL)[0]
    if bad.size:
        i = int(bad[0])
        raise UserError(f"{rows.where(i)}: quaternion norm {norm[i]:.6f}; expected a unit quaternion "
                        f"({quat} order, to {QUAT_NORM_TOL:g})")
    R = Rotation.from_quat(q_xyzw / norm[:, None]).as_matrix()
    return stamps, se3(R, vals[:, 0:3]), vals, rows


def _check_images(listed: list[Path], folder: Path, pattern: str, list_file: Rows) -> None:
    """Every listed image exists, and the folder holds no image the list does not name."""
    for i, p in enumerate(listed):
        if not p.is_file():
            raise UserError(f"{list_file.where(i)}: image {p.name} is missing from {p.parent}; "
                            "expected every listed image on disk")
    names = {p.resolve() for p in listed}
    extra = sorted(p for p in folder.glob(pattern) if p.resolve() not in names)
    if extra:
        raise UserError(f"{folder}: {len(extra)} image(s) not listed in {list_file.path.name} (first "
                        f"{extra[0].name}); expected the image list and the folder to agree")


# ----------------------------------------------------------------------------- ASL (EuRoC, TUM-VI)
def asl_root(seq: Path) -> Path:
    """The ``mav0`` folder of an ASL sequence (the sequence folder itself may be ``mav0``)."""
    return seq if seq.name == "mav0" else seq / "mav0"


def read_asl(seq: Path, dataset: str, calib: Path | None = None, camera_id: str = "cam0") -> Sequence:
    """An EuRoC or TUM-VI sequence in the ASL layout (``dataset``: ``euroc`` or ``tumvi``)."""
    seq = Path(seq)
    mav = asl_root(seq)
    name = (seq.parent if seq.name == "mav0" else seq).name
    cam_dir = mav / camera_id
    if not cam_dir.is_dir():
        raise UserError(f"{seq}: no {camera_id} folder at {cam_dir}; expected the ASL layout "
                        f"mav0/{camera_id}/data.csv")
    rows = read_rows(cam_dir / "data.csv", ",", "image list (#timestamp [ns],filename)")
    check_columns(rows, (2,), "timestamp [ns],filename")
    stamp_ns = _stamps(rows, 0, parse_int_ns, "image")
    images = [cam_dir / "data" / f[1] for f in rows.fields]
    _check_images(images, cam_dir / "data", "*.png", rows)

    tried = [calib] if calib is not None else [seq / "dso" / "camchain.yaml", cam_dir / "sensor.yaml"]
    if dataset == "euroc" and calib is None:
        tried = [cam_dir / "sensor.yaml"]
    found = next((p for p in tried if p.is_file()), None)
    if found is None:
        raise UserError(f"{seq}: no camera calibration ({', '.join(str(p) for p in tried)}); expected "
                        "one, or name it with --calib")
    camera = camera_from_file(found, camera_id)

    imu_path = mav / "imu0" / "data.csv"
    imu_ns, gyro, accel = read_imu(imu_path, ",", parse_int_ns, with_id=False)
    noise = _noise(dataset, [mav / "imu0" / "sensor.yaml", seq / "dso" / "imu_config.yaml"])

    gt_euroc = mav / "state_groundtruth_estimate0" / "data.csv"
    gt_mocap = mav / "mocap0" / "data.csv"
    extra: dict[str, np.ndarray] = {}
    if gt_euroc.is_file():
        gt_ns, T, vals, _ = read_poses(gt_euroc, ",", parse_int_ns, (17,), "wxyz",
                                       "timestamp, p xyz, q wxyz, v xyz, b_w xyz, b_a xyz")
        extra = {"v_world_m_s": vals[:, 7:10], "bias_gyro_rad_s": vals[:, 10:13],
                 "bias_accel_m_s2": vals[:, 13:16]}
        gt_path = gt_euroc
    elif gt_mocap.is_file():
        gt_ns, T, _, _ = read_poses(gt_mocap, ",", parse_int_ns, (8,), "wxyz", "timestamp, p xyz, q wxyz")
        gt_path = gt_mocap
    else:
        raise UserError(f"{mav}: no ground truth ({gt_euroc} or {gt_mocap}); expected one of them")
    return Sequence(dataset, name, seq, camera_id, camera, images, stamp_ns, imu_ns, gyro, accel, noise,
                    gt_ns, T, extra, {"images": str(cam_dir / "data.csv"), "calibration": str(found),
                                      "imu": str(imu_path), "imu_noise": noise.source,
                                      "ground_truth": str(gt_path), "gt_quaternion_order": "wxyz"})


# ----------------------------------------------------------------------------- UZH-FPV
_UZH_ENV = re.compile(r"(.+?)_\d+_snapdragon.*")


def find_uzh_calib(seq: Path) -> Path | None:
    """The Kalibr camchain-imucam yaml of a UZH-FPV sequence: in the sequence folder, else in a
    sibling ``<env>_calib_snapdragon*`` folder (``indoor_forward_3_snapdragon_with_gt`` ->
    ``indoor_forward_calib_snapdragon``), else None."""
    own = sorted(seq.glob("camchain-imucam*.yaml"))
    if own:
        return own[0]
    m = _UZH_ENV.fullmatch(seq.name)
    if m is None:
        return None
    for folder in sorted(seq.parent.glob(f"{m.group(1)}_calib_snapdragon*")):
        found = sorted(folder.glob("camchain-imucam*.yaml"))
        if found:
            return found[0]
    return None


def read_uzhfpv(seq: Path, calib: Path | None = None, camera_id: str = "cam0") -> Sequence:
    """A UZH-FPV Snapdragon sequence (left camera = cam0)."""
    seq = Path(seq)
    if camera_id != "cam0":
        raise UserError(f"--camera {camera_id}: UZH-FPV is read as cam0 (left_images.txt); expected cam0")
    rows = read_rows(seq / "left_images.txt", None, "image list (id timestamp image_name)")
    check_columns(rows, (3,), "id timestamp[s] image_name")
    stamp_ns = _stamps(rows, 1, parse_seconds_ns, "image")
    images = [seq / f[2] for f in rows.fields]
    _check_images(images, seq / "img", "image_0_*.png", rows)
    calib = calib if calib is not None else find_uzh_calib(seq)
    if calib is None:
        raise UserError(f"{seq}: no camchain-imucam-*.yaml in it or in a sibling "
                        "<env>_calib_snapdragon folder; expected one, or name it with --calib")
    camera = camera_from_file(calib, camera_id)
    imu_ns, gyro, accel = read_imu(seq / "imu.txt", None, parse_seconds_ns, with_id=None)
    gt_ns, T, _, _ = read_poses(seq / "groundtruth.txt", None, parse_seconds_ns, (8, 9), "xyzw",
                                "[id] timestamp[s] tx ty tz qx qy qz qw")
    noise = PUBLISHED_NOISE["uzhfpv"]
    return Sequence("uzhfpv", seq.name, seq, camera_id, camera, images, stamp_ns, imu_ns, gyro, accel, noise,
                    gt_ns, T, {}, {"images": str(seq / "left_images.txt"), "calibration": str(calib),
                                   "imu": str(seq / "imu.txt"), "imu_noise": noise.source,
                                   "ground_truth": str(seq / "groundtruth.txt"), "gt_quaternion_order": "xyzw"})


# ----------------------------------------------------------------------------- detection
def detect_format(seq: Path) -> str | None:
    """``euroc``, ``tumvi`` or ``uzhfpv`` from a sequence folder's contents, or None."""
    seq = Path(seq)
    if (seq / "left_images.txt").is_file() and (seq / "imu.txt").is_file():
        return "uzhfpv"
    mav = asl_root(seq)
    if not (mav / "cam0" / "data.csv").is_file():
        return None
    if (mav / "state_groundtruth_estimate0").is_dir():
        return "euroc"
    if (mav / "mocap0").is_dir() or (seq / "dso").is_dir():
        return "tumvi"
    return "euroc"


def sequence_key(fmt: str, seq: Path, camera_id: str = "cam0") -> str:
    """Store key ``<Dataset>/<camera>/<sequence folder>`` (an ASL ``mav0`` folder is named by its parent)."""
    from vo_data.datasets.sequence import DATASET_NAMES

    seq = Path(seq)
    name = seq.parent.name if seq.name == "mav0" else seq.name
    return f"{DATASET_NAMES[fmt]}/{camera_id}/{name}"


def read_sequence(seq: Path, fmt: str, calib: Path | None = None, camera_id: str = "cam0") -> Sequence:
    """Read a sequence of format ``fmt``."""
    if fmt == "uzhfpv":
        return read_uzhfpv(seq, calib, camera_id)
    if fmt in ("euroc", "tumvi"):
        return read_asl(seq, fmt, calib, camera_id)
    raise UserError(f"--format {fmt!r}; expected euroc, tumvi or uzhfpv")


def discover_sequences(root: Path, fmt: str | None = None) -> list[tuple[str, Path]]:
    """(format, folder) of every sequence at ``root`` or up to two levels below it, sorted.

    ``fmt`` forces the format (every found folder is read as it); otherwise it is detected.
    Raises:
        UserError: ``root`` is missing or holds no sequence.
    """
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"{root}: not a folder; expected a EuRoC/TUM-VI sequence (mav0/...) or a "
                        "UZH-FPV sequence (left_images.txt, imu.txt, groundtruth.txt)")

    def found(p: Path) -> str | None:
        got = detect_format(p)
        return (fmt or got) if got else None

    if found(root):
        return [(found(root), root)]
    out = []
    for child in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if found(child):
            out.append((found(child), child))
            continue
        for grand in sorted(p for p in child.iterdir() if p.is_dir() and not p.name.startswith(".")):
            if found(grand):
                out.append((found(grand), grand))
    if not out:
        raise UserError(f"{root}: no sequence found (looked for mav0/cam0/data.csv and left_images.txt "
                        "up to two levels down); expected a EuRoC, TUM-VI or UZH-FPV sequence")
    return out
