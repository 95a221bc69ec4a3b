"""Real-dataset readers (EuRoC, TUM-VI, UZH-FPV), camera models, synthetic IMU and their store.

The fixtures are written by `vo-data synth --format` in each dataset's exact files and read back
through the same `vo-data convert` path a real download takes. Expected values come from
independent computations: the rig's continuous trajectory, the published calibration, parsing the
text files by hand, OpenCV, or finite differences of the ground truth.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr
from scipy.spatial.transform import Rotation

from conftest import run_vo_data
from vo_data import store
from vo_data.datasets.camera import CameraModel
from vo_data.datasets.profiles import PROFILES
from vo_data.synth.datasets import DatasetSynthConfig, sequence_name, write_dataset_synth
from vo_data.synth.fixture import fixture
from vo_data.synth.imu import Rig, synth_imu

FORMATS = ("euroc", "tumvi", "uzhfpv")
KEYS = {"euroc": "EuRoC/cam0/FX_01_fixture", "tumvi": "TUM-VI/cam0/dataset-fixture1_512_16",
        "uzhfpv": "UZH-FPV/cam0/fixture_forward_1_snapdragon_with_gt"}
DURATION = 0.6


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> dict[str, Path]:
    """One 0.6 s noise-free fixture sequence per format (read only)."""
    root = tmp_path_factory.mktemp("real_raw")
    out = {}
    for fmt in FORMATS:
        write_dataset_synth(root / fmt, DatasetSynthConfig(fmt, duration_s=DURATION, imu_noise=False),
                            progress=False)
        out[fmt] = root / fmt
    return out


@pytest.fixture(scope="module")
def converted(raw, tmp_path_factory) -> dict[str, str]:
    from vo_data.stages.convert_real import convert_real

    out = {}
    for fmt, folder in raw.items():
        url = str(tmp_path_factory.mktemp("real_store") / f"{fmt}.zarr")
        report = convert_real(folder, url, show_progress=False)
        assert not report.failures, report.failures
        out[fmt] = url
    return out


def _copy(raw: dict[str, Path], fmt: str, dst: Path) -> Path:
    """A writable copy of a format's fixture root; returns the sequence folder in it."""
    shutil.copytree(raw[fmt], dst / fmt)
    return dst / fmt / sequence_name(fmt, 0)


def _rig(fmt: str) -> Rig:
    prof = PROFILES[fmt]
    cam = prof.camera
    return Rig(fixture(0, f"synth-{fmt}", 0, (cam.width, cam.height)), cam, prof.noise.gravity_m_s2)


# ----------------------------------------------------------------------------- camera models
def test_equidistant_projection_is_kannala_brandt():
    cam = PROFILES["tumvi"].camera
    rng = np.random.default_rng(0)
    p = rng.uniform([-2, -2, 0.2], [2, 2, 3], size=(200, 3))
    px, front = cam.project(p)
    # the formula in Kalibr's EquidistantDistortion, written out independently
    fx, fy, cx, cy = cam.intrinsics
    k1, k2, k3, k4 = cam.coeffs
    a, b = p[:, 0] / p[:, 2], p[:, 1] / p[:, 2]
    r = np.hypot(a, b)
    th = np.arctan(r)
    thd = th * (1 + k1 * th**2 + k2 * th**4 + k3 * th**6 + k4 * th**8)
    expect = np.stack([fx * a / r * thd + cx, fy * b / r * thd + cy], axis=1)
    assert front.all()
    np.testing.assert_allclose(px, expect, atol=1e-9)


@pytest.mark.parametrize("fmt", FORMATS)
def test_rays_invert_projection_and_match_opencv_undistortion(fmt):
    cam = PROFILES[fmt].camera
    v, u = np.mgrid[0:cam.height:9, 0:cam.width:9]
    u, v = u.ravel().astype(float), v.ravel().astype(float)
    d = cam.rays(u, v)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    ok = d[:, 2] > 0.05
    px, _ = cam.project(d[ok])
    np.testing.assert_allclose(px, np.stack([u[ok], v[ok]], 1), atol=1e-6)
    # OpenCV's inverse run to convergence gives the same normalised points in front of the camera
    pts = np.stack([u[ok], v[ok]], 1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
    if cam.distortion == "equidistant":
        n = cv2.fisheye.undistortPoints(pts, cam.K, cam.D, criteria=crit).reshape(-1, 2)
    else:
        n = cv2.undistortPoints(pts, cam.K, cam.D, None, None, None, crit).reshape(-1, 2)
    np.testing.assert_allclose(n, d[ok, :2] / d[ok, 2:], atol=1e-7)
    if fmt == "tumvi":
        assert (d[:, 2] < 0).any()  # the 190-degree lens sees behind 90 degrees


def test_openvins_undistortion_error_is_stated():
    """``undistort`` is OpenVINS's call (OpenCV's default 5 iterations for radtan): near EuRoC's
    left and right edges it is off by about half a pixel (the figure docs/real_datasets.md states)."""
    cam = PROFILES["euroc"].camera
    v, u = np.mgrid[0:480:4, 0:752:4]
    pts = np.stack([u.ravel(), v.ravel()], 1).astype(float)
    d = cam.rays(pts[:, 0], pts[:, 1])
    err_px = np.abs(cam.undistort(pts) - d[:, :2] / d[:, 2:]).max(axis=1) * cam.intrinsics[0]
    assert 0.3 < err_px.max() < 1.0
    centre = np.hypot(pts[:, 0] - 367, pts[:, 1] - 248) < 100
    assert err_px[centre].max() < 1e-3


def test_camera_attrs_round_trip():
    for fmt in FORMATS:
        cam = PROFILES[fmt].camera
        assert CameraModel.from_attrs(cam.to_attrs()) == cam


# ----------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip_stamps_images_camera(fmt, raw, converted):
    prof = PROFILES[fmt]
    g = store.trajectory_group(store.open_store(converted[fmt]), KEYS[fmt])
    assert store.is_complete(g) and g.attrs["kind"] == store.KIND_CAMERA_IMU
    stamp_ns = g["stamp_ns"][:]
    assert stamp_ns.dtype == np.int64
    # camera stamps: start + k / rate (integer ns), minus UZH-FPV's camera-to-IMU offset
    k = np.arange(len(stamp_ns))
    expect = np.array([prof.start_ns + round(i * 1e9 / prof.camera_hz) - round(prof.camera.time_offset_s * 1e9)
                       for i in k], dtype=np.int64)
    np.testing.assert_array_equal(stamp_ns, expect)
    assert len(stamp_ns) == int(DURATION * prof.camera_hz) + 1
    cam = CameraModel.from_attrs(g.attrs["camera_model"])
    assert cam.distortion == prof.camera.distortion and cam.intrinsics == prof.camera.intrinsics
    np.testing.assert_allclose(cam.T_body_cam_matrix, prof.camera.T_body_cam_matrix, atol=1e-14)
    assert cam.time_offset_s == prof.camera.time_offset_s
    assert g.attrs["rate_hz"] == pytest.approx(prof.camera_hz, rel=1e-6)
    # images: the PNGs decoded independently (16-bit >> 8, colour -> channel 0)
    seq = raw[fmt] / sequence_name(fmt, 0)
    files = (sorted((seq / "img").glob("*.png"), key=lambda p: int(p.stem.rsplit("_", 1)[1]))
             if fmt == "uzhfpv" else sorted((seq / "mav0/cam0/data").glob("*.png")))
    images = g["images/nominal"][:]
    assert images.shape == (len(files), prof.camera.height, prof.camera.width)
    for i in (0, len(files) - 1):
        png = cv2.imread(str(files[i]), cv2.IMREAD_UNCHANGED)
        grey = (png >> 8).astype(np.uint8) if png.dtype == np.uint16 else (png[..., 0] if png.ndim == 3 else png)
        np.testing.assert_array_equal(images[i], grey)
    assert images.std() > 10  # textured frames, not a blank


def test_int64_stamps_never_through_float(converted):
    g = store.open_store(converted["euroc"])[KEYS["euroc"]]
    stamps = [int(v) for v in g["stamp_ns"][:]]
    assert stamps[0] == PROFILES["euroc"].start_ns == 1403636579763555584
    assert stamps[1] - stamps[0] == 50_000_000
    # every other one a float64 cannot hold: a float path would have moved it by 128 ns
    assert sum(int(np.float64(v)) != v for v in stamps) >= len(stamps) // 3


@pytest.mark.parametrize("fmt", FORMATS)
def test_ground_truth_at_own_stamps_with_frames_and_quaternion_order(fmt, converted):
    prof = PROFILES[fmt]
    g = store.open_store(converted[fmt])[KEYS[fmt]]
    gt_ns = g["gt/stamp_ns"][:]
    steps = np.diff(gt_ns)
    assert abs(1e9 / np.median(steps) - prof.gt_hz) < 1e-3 * prof.gt_hz  # its own rate, not the camera's
    assert gt_ns[0] - g["stamp_ns"][0] >= min(prof.gt_delay_s, DURATION / 4) * 1e9 - 2e7  # starts after the images
    t = (gt_ns - prof.start_ns) / 1e9
    T = g["gt/T_world_body"][:]
    expect = _rig(fmt).T_world_body(t)
    np.testing.assert_allclose(T[:, :3, 3], expect[:, :3, 3], atol=1e-9)
    # rotation angle of T^-1 expect: a swapped quaternion order would be far off
    rel = np.swapaxes(T[:, :3, :3], 1, 2) @ expect[:, :3, :3]
    assert np.linalg.norm(Rotation.from_matrix(rel).as_rotvec(), axis=1).max() < 1e-9
    if fmt == "euroc":
        v = g["gt/v_world_m_s"][:]
        np.testing.assert_allclose(v, _rig(fmt).kinematics(t)[2], atol=1e-6)


@pytest.mark.parametrize("fmt", FORMATS)
def test_imu_matches_finite_differences_of_ground_truth(fmt, converted):
    """Noise-free IMU against central differences of the stored ground-truth poses (a different
    computation from the synthesiser's, on the mocap samples): specific force and body rate."""
    prof = PROFILES[fmt]
    g = store.open_store(converted[fmt])[KEYS[fmt]]
    gt_ns, T = g["gt/stamp_ns"][:], g["gt/T_world_body"][:]
    imu_ns, gyro, accel = g["imu/stamp_ns"][:], g["imu/gyro_rad_s"][:], g["imu/accel_m_s2"][:]
    assert abs(1e9 / np.median(np.diff(imu_ns)) - prof.imu_hz) < 1e-3 * prof.imu_hz
    h = np.diff(gt_ns).mean() / 1e9
    p = T[:, :3, 3]
    acc_w = (p[2:] - 2 * p[1:-1] + p[:-2]) / h**2
    f_body = np.einsum("nji,nj->ni", T[1:-1, :3, :3], acc_w - [0, 0, -prof.noise.gravity_m_s2])
    t_mid = (gt_ns[1:-1] - prof.start_ns) / 1e9
    t_imu = (imu_ns - prof.start_ns) / 1e9
    interp = np.stack([np.interp(t_mid, t_imu, accel[:, j]) for j in range(3)], 1)
    assert np.abs(interp - f_body).max() < 0.05  # m/s^2; the difference's own error ~h^2
    R = T[:, :3, :3]
    w = Rotation.from_matrix(np.swapaxes(R[:-1], 1, 2) @ R[1:]).as_rotvec() / h  # body rate at midpoints
    t_half = (gt_ns[:-1] + np.diff(gt_ns) / 2 - prof.start_ns) / 1e9
    wi = np.stack([np.interp(t_half, t_imu, gyro[:, j]) for j in range(3)], 1)
    assert np.abs(wi - w).max() < 5e-3  # rad/s
    assert np.abs(accel).max() > 5  # gravity is in there
    np.testing.assert_allclose(np.linalg.norm(accel, axis=1).mean(), prof.noise.gravity_m_s2, rtol=0.2)


def test_imu_noise_matches_published_densities():
    prof = PROFILES["euroc"]
    rig = _rig("euroc")
    t = np.arange(0, 20.0, 1 / prof.imu_hz)
    clean = synth_imu(rig, t, None, np.random.default_rng(0))
    noisy = synth_imu(rig, t, prof.noise, np.random.default_rng(1))
    white = (noisy.gyro_rad_s - noisy.bias_gyro) - clean.gyro_rad_s
    np.testing.assert_allclose(white.std(axis=0), prof.noise.gyro_noise_density * np.sqrt(prof.imu_hz), rtol=0.05)
    white = (noisy.accel_m_s2 - noisy.bias_accel) - clean.accel_m_s2
    np.testing.assert_allclose(white.std(axis=0), prof.noise.accel_noise_density * np.sqrt(prof.imu_hz), rtol=0.05)
    # bias random walk: increments' std = random_walk * sqrt(dt)
    inc = np.diff(noisy.bias_accel, axis=0)
    np.testing.assert_allclose(inc.std(axis=0), prof.noise.accel_random_walk / np.sqrt(prof.imu_hz), rtol=0.05)
    again = synth_imu(rig, t, prof.noise, np.random.default_rng(1))
    np.testing.assert_array_equal(again.gyro_rad_s, noisy.gyro_rad_s)


def test_noise_figures_read_from_files(converted):
    g = store.open_store(converted["euroc"])[KEYS["euroc"]]
    assert g.attrs["imu"]["noise_source"].endswith("imu0/sensor.yaml")
    assert g.attrs["imu"]["accelerometer_random_walk"] == 3.0e-3
    g = store.open_store(converted["uzhfpv"])[KEYS["uzhfpv"]]
    assert g.attrs["imu"]["noise_source"].startswith("published")


def test_validate_and_resume_and_same_bytes(raw, converted, tmp_path, monkeypatch, capsys):
    for fmt in FORMATS:
        code, out, _ = run_vo_data(monkeypatch, capsys, "validate", converted[fmt])
        assert code == 0 and ": valid" in out.strip().splitlines()[-1]
    url = str(tmp_path / "again.zarr")
    code, out, _ = run_vo_data(monkeypatch, capsys, "convert", raw["euroc"], url)
    assert code == 0 and "1 converted" in out
    code, out, _ = run_vo_data(monkeypatch, capsys, "convert", raw["euroc"], url)
    assert code == 0 and "0 converted, 1 already complete" in out
    a = zarr.open_group(url, mode="r")[KEYS["euroc"]]
    b = zarr.open_group(converted["euroc"], mode="r")[KEYS["euroc"]]
    for name in ("images/nominal", "imu/accel_m_s2", "gt/T_world_body", "stamp_ns"):
        np.testing.assert_array_equal(a[name][:], b[name][:])


def test_format_flag_and_nested_discovery(raw, tmp_path, monkeypatch, capsys):
    root = tmp_path / "all"
    for fmt in FORMATS:
        shutil.copytree(raw[fmt], root / fmt)
    code, out, err = run_vo_data(monkeypatch, capsys, "convert", root, tmp_path / "all.zarr")
    assert code == 0 and "3 converted" in out, err
    keys = store.list_trajectories(store.open_store(str(tmp_path / "all.zarr")))
    assert keys == sorted(KEYS.values())
    # a TUM-VI sequence named as EuRoC is read as EuRoC: its calibration is looked for in cam0/sensor.yaml
    seq = raw["tumvi"] / sequence_name("tumvi", 0)
    code, _, err = run_vo_data(monkeypatch, capsys, "convert", seq, tmp_path / "x.zarr", "--format", "euroc")
    assert code == 2 and "sensor.yaml" in err and len(err.strip().splitlines()) == 1


def test_synth_rerun_skips_and_same_seed_same_bytes(tmp_path):
    cfg = DatasetSynthConfig("uzhfpv", duration_s=0.3)
    write_dataset_synth(tmp_path / "a", cfg, progress=False)
    again = write_dataset_synth(tmp_path / "a", cfg, progress=False)
    assert len(again.skipped) == 1 and not again.written
    write_dataset_synth(tmp_path / "b", cfg, progress=False)
    name = sequence_name("uzhfpv", 0)
    for f in ("imu.txt", "groundtruth.txt", "left_images.txt", "img/image_0_3.png"):
        assert (tmp_path / "a" / name / f).read_bytes() == (tmp_path / "b" / name / f).read_bytes()


# ----------------------------------------------------------------------------- bad input
def _edit_line(path: Path, line_no: int, fn) -> None:
    lines = path.read_text().splitlines()
    lines[line_no - 1] = fn(lines[line_no - 1])
    path.write_text("\n".join(lines) + "\n")


BAD_CASES = {
    "imu_bad_number": ("euroc", lambda s: _edit_line(s / "mav0/imu0/data.csv", 5, lambda l: l.replace(",", ",x", 1)[:-1] + "z"),
                       "mav0/imu0/data.csv:5:"),
    "imu_columns": ("euroc", lambda s: _edit_line(s / "mav0/imu0/data.csv", 7, lambda l: l.rsplit(",", 1)[0]),
                    "mav0/imu0/data.csv:7: 6 column(s)"),
    "gt_not_increasing": ("euroc", lambda s: _edit_line(s / "mav0/state_groundtruth_estimate0/data.csv", 4,
                                                         lambda l: "1403636570000000000" + l[19:]),
                          "state_groundtruth_estimate0/data.csv:4: ground-truth timestamp"),
    "image_missing": ("euroc", lambda s: sorted((s / "mav0/cam0/data").glob("*.png"))[3].unlink(),
                      "mav0/cam0/data.csv:5: image"),
    "image_unlisted": ("tumvi", lambda s: _edit_line(s / "mav0/cam0/data.csv", 3, lambda l: "# dropped"),
                       "image(s) not listed in data.csv"),
    "image_size": ("euroc", lambda s: cv2.imwrite(str(sorted((s / "mav0/cam0/data").glob("*.png"))[2]),
                                                  np.zeros((10, 10), np.uint8)),
                   "is 10x10 pixels; expected 752x480"),
    "mocap_quaternion": ("tumvi", lambda s: _edit_line(s / "mav0/mocap0/data.csv", 6,
                                                       lambda l: ",".join(l.split(",")[:4] + ["2.0"] + l.split(",")[5:])),
                         "mav0/mocap0/data.csv:6: quaternion norm"),
    "uzh_stamp": ("uzhfpv", lambda s: _edit_line(s / "groundtruth.txt", 3, lambda l: l.replace(".", ",", 1)),
                  "groundtruth.txt:3: timestamp"),
    "uzh_image_list": ("uzhfpv", lambda s: _edit_line(s / "left_images.txt", 2, lambda l: l + " extra"),
                       "left_images.txt:2: 4 column(s)"),
    "uzh_no_calib": ("uzhfpv", lambda s: shutil.rmtree(s.parent / "fixture_forward_calib_snapdragon"),
                     "no camchain-imucam"),
    "calib_key": ("tumvi", lambda s: (s / "dso/camchain.yaml").write_text((s / "dso/camchain.yaml").read_text()
                                                                          .replace("intrinsics", "intrinsix")),
                  "camchain.yaml: no 'intrinsics' key"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_gives_one_line(case, raw, tmp_path, monkeypatch, capsys):
    fmt, damage, needle = BAD_CASES[case]
    seq = _copy(raw, fmt, tmp_path)
    damage(seq)
    url = tmp_path / "bad.zarr"
    code, out, err = run_vo_data(monkeypatch, capsys, "convert", seq, url)
    lines = [l for l in err.splitlines() if l.strip()]
    assert code == 2, (out, err)
    assert len(lines) == 1 and lines[0].startswith("vo-data: error:") and needle in lines[0], lines
    # nothing that looks complete was left behind
    if url.exists():
        assert store.list_trajectories(store.open_store(str(url))) == []
