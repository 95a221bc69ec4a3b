"""`vo-data synth --format euroc|tumvi|uzhfpv`: fixture sequences in a real dataset's exact layout.

Each sequence is a fixture scene (:func:`vo_data.synth.fixture`) seen by the dataset's cam0 model
(radial-tangential for EuRoC, equidistant for TUM-VI and UZH-FPV) at its resolution and rate,
carried by a rig whose IMU is synthesised from the trajectory (:mod:`vo_data.synth.imu`) at the
dataset's rate and noise figures, with ground truth at the dataset's mocap rate starting a little
after the images (the pickup). Files: :mod:`vo_data.datasets.writers`. Stamps are integer
nanoseconds from the dataset's typical epoch; UZH-FPV's camera stamps carry its calibrated offset
(``t_imu = t_cam + timeshift_cam_imu``). Optionally a textureless stretch (flat grey frames).

Folders are written as ``OUT_ROOT/<name>`` through a hidden partial folder and a parameter record
in ``OUT_ROOT/.vo-synth/<format>/<name>.json``, committed like the TartanAir fixtures
(:func:`vo_data.synth.writer.commit`): a rerun skips sequences with the same parameters.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vo_data.config import check_choice, check_range
from vo_data.datasets.profiles import PROFILES
from vo_data.datasets.writers import image_relpath, write_image, write_texts
from vo_data.synth.fixture import SYNTH_VERSION, fixture
from vo_data.datasets.writers import uzh_calib_path
from vo_data.synth.imu import Rig, synth_imu
from vo_data.synth.scene import render_view
from vo_data.lock import writer_lock
from vo_data.progress import progress_bar
from vo_data.synth.writer import RECORD_DIR, SynthReport, already_written, commit, drop_leftovers

IMU_MARGIN_S = 0.1  # the IMU starts this much before the first image and ends as much after
FLAT_GREY = 128


@dataclass(frozen=True)
class DatasetSynthConfig:
    """Parameters of ``vo-data synth --format``.

    Attributes:
        format: ``euroc``, ``tumvi`` or ``uzhfpv``.
        sequences: sequences written (fixture indices 0..N-1).
        duration_s: length of each sequence (images span it at the camera rate).
        seed: base seed (scene, trajectory and IMU noise); same seed, same bytes.
        imu_noise: add white noise and bias random walks at the dataset's densities.
        blank_s: (start, end) seconds of a textureless stretch (flat grey frames), or None.
        rest_s: seconds the rig stands still at the start (then it accelerates smoothly onto the
            trajectory over 1 s), for VIOs that initialise from rest; 0 = moving from the start.
        overwrite: replace existing sequences written with other parameters.
    """

    format: str
    sequences: int = 1
    duration_s: float = 3.0
    seed: int = 0
    imu_noise: bool = True
    blank_s: tuple[float, float] | None = None
    rest_s: float = 0.0
    overwrite: bool = False

    def __post_init__(self) -> None:
        check_choice("--format", self.format, tuple(PROFILES))
        check_range("sequences", self.sequences, 1, 100)
        check_range("duration_s", self.duration_s, 0.2, 3600.0)
        check_range("seed", self.seed, 0, 2**63 - 1)
        check_range("rest_s", self.rest_s, 0.0, self.duration_s)
        if self.blank_s is not None:
            a, b = self.blank_s
            check_range("blank start", a, 0.0, self.duration_s)
            check_range("blank end", b, a, self.duration_s)


def sequence_name(fmt: str, index: int) -> str:
    """Folder name of fixture sequence ``index``, shaped like the dataset's own names."""
    return {"euroc": f"FX_{index + 1:02d}_fixture", "tumvi": f"dataset-fixture{index + 1}_512_16",
            "uzhfpv": f"fixture_forward_{index + 1}_snapdragon_with_gt"}[fmt]


def _record(cfg: DatasetSynthConfig, index: int) -> dict:
    return {"generator": "vo_data.synth.datasets", "synth_version": SYNTH_VERSION, "format": cfg.format,
            "index": index, "seed": cfg.seed, "duration_s": cfg.duration_s, "imu_noise": cfg.imu_noise,
            "blank_s": list(cfg.blank_s) if cfg.blank_s else None, "rest_s": cfg.rest_s}


def _grid_rays(camera):
    """``rays(u, v)`` for the renderer, caching the full pixel grid (asked for every frame)."""
    cache: dict = {}

    def rays(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        if len(u) == camera.width * camera.height:
            if "grid" not in cache:
                cache["grid"] = camera.rays(u, v)
            return cache["grid"]
        return camera.rays(u, v)

    return rays


def _stamps(start_ns: int, hz: float, t0_s: float, t1_s: float) -> np.ndarray:
    """int64 stamps ``start + round(k / hz s)`` for every k with t0 <= k/hz <= t1 (integer maths)."""
    k0, k1 = int(np.ceil(t0_s * hz - 1e-9)), int(np.floor(t1_s * hz + 1e-9))
    return np.array([start_ns + round(k * 1e9 / hz) for k in range(k0, k1 + 1)], dtype=np.int64)


def _rel_s(stamp_ns: np.ndarray, start_ns: int) -> np.ndarray:
    """Seconds since ``start_ns`` (the int difference first, so no precision is lost)."""
    return (np.asarray(stamp_ns, dtype=np.int64) - np.int64(start_ns)).astype(np.float64) / 1e9


def write_sequence(cfg: DatasetSynthConfig, index: int, folder: Path, on_frame=None,
                   calib_path: Path | None = None) -> None:
    """Render and write fixture sequence ``index`` into ``folder`` in ``cfg.format``'s layout
    (UZH-FPV's calibration to ``calib_path``, default next to ``folder``)."""
    prof = PROFILES[cfg.format]
    cam = prof.camera
    fx = fixture(cfg.seed, f"synth-{cfg.format}", index, (cam.width, cam.height))
    rig = Rig(fx, cam, prof.noise.gravity_m_s2, cfg.rest_s)
    start = prof.start_ns
    # images at true (IMU-clock) times tau_k; their stamps are in the camera clock: tau - offset
    shift_ns = round(cam.time_offset_s * 1e9)
    true_ns = _stamps(start, prof.camera_hz, 0.0, cfg.duration_s)
    cam_ns = true_ns - shift_ns
    imu_ns = _stamps(start, prof.imu_hz, -IMU_MARGIN_S, cfg.duration_s + IMU_MARGIN_S)
    # ground truth starts after the images (the pickup), by at most a quarter of a short sequence
    gt_ns = _stamps(start, prof.gt_hz, min(prof.gt_delay_s, cfg.duration_s / 4), cfg.duration_s)
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, index, 0x1AB]))
    imu = synth_imu(rig, _rel_s(imu_ns, start), prof.noise if cfg.imu_noise else None, rng)
    gt_t = _rel_s(gt_ns, start)
    T_gt = rig.T_world_body(gt_t)
    extra = {"v_world_m_s": rig.kinematics(gt_t)[2],
             "bias_gyro_rad_s": np.stack([np.interp(gt_t, imu.t_s, imu.bias_gyro[:, j]) for j in range(3)], 1),
             "bias_accel_m_s2": np.stack([np.interp(gt_t, imu.t_s, imu.bias_accel[:, j]) for j in range(3)], 1)}
    write_texts(cfg.format, folder, cam, prof.camera_hz, cam_ns, imu_ns, imu.gyro_rad_s, imu.accel_m_s2,
                prof.imu_hz, prof.noise, gt_ns, T_gt, extra, calib_path)
    rays = _grid_rays(cam)
    for k, (t_true, stamp) in enumerate(zip(_rel_s(true_ns, start), cam_ns)):
        if cfg.blank_s is not None and cfg.blank_s[0] <= t_true < cfg.blank_s[1]:
            grey = np.full((cam.height, cam.width), FLAT_GREY, np.uint8)
        else:
            rgb, _ = render_view(fx.scene, rig.T_ned_cam_at(t_true), cam.K, cam.width, cam.height, rays=rays)
            grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        write_image(cfg.format, folder / image_relpath(cfg.format, k, int(stamp)), grey)
        if on_frame is not None:
            on_frame()


def frame_count(cfg: DatasetSynthConfig) -> int:
    """Images per sequence."""
    return len(_stamps(0, PROFILES[cfg.format].camera_hz, 0.0, cfg.duration_s))


def write_dataset_synth(out_root: Path, cfg: DatasetSynthConfig, progress: bool = True) -> SynthReport:
    """Write ``cfg.sequences`` fixture sequences under ``out_root`` in ``cfg.format``'s layout.

    Raises:
        UserError: a sequence folder exists with other parameters and ``cfg.overwrite`` is false.
    """

    out_root = Path(out_root)
    # one writer per OUT_ROOT, as for the TartanAir fixtures (the lock lives with the records)
    with writer_lock(out_root / RECORD_DIR, "raw root's record folder"):
        return _write_locked(out_root, cfg, progress)


def _write_locked(out_root: Path, cfg: DatasetSynthConfig, progress: bool) -> SynthReport:
    report = SynthReport()
    todo = []
    for i in range(cfg.sequences):
        final = out_root / sequence_name(cfg.format, i)
        record = out_root / RECORD_DIR / cfg.format / f"{final.name}.json"
        if already_written(final, record, _record(cfg, i), cfg.overwrite):
            report.skipped.append(final)
        else:
            todo.append((i, final, record))
    out_root.mkdir(parents=True, exist_ok=True)
    with progress_bar(f"synth {cfg.format}", unit="frames", enabled=progress) as bar:
        task = bar.add_task(cfg.format, total=len(todo) * frame_count(cfg))
        for i, final, record in todo:
            drop_leftovers(final)
            partial = final.with_name(f".{final.name}.partial")
            write_sequence(cfg, i, partial, lambda: bar.advance(task),
                           uzh_calib_path(final) if cfg.format == "uzhfpv" else None)
            commit(partial, final, record, _record(cfg, i))
            report.written.append(final)
    return report

