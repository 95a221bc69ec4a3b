"""Ingest of real sequences (EuRoC, TUM-VI, UZH-FPV) into the store, as ``camera_imu`` groups.

Per sequence (one task; sequences run in parallel through :mod:`vo_data.parallel`):

1. Read and check every text file and the calibration (:mod:`vo_data.datasets.readers`), and
   every PNG's header size against the calibration's resolution, before writing anything; any
   problem is one :class:`UserError` line naming the file (and line).
2. ``begin_trajectory`` (drops an interrupted run's leftovers), write stamps, IMU and ground truth
   (small: a few MB per hour of IMU), then stream the images in whole chunks, decoding one block
   while a writer thread writes the previous one (memory: two blocks whatever the length).
3. Record the stage and mark the group complete, as the very last write.

A sequence complete with the same config is skipped; rerunning after a crash redoes only the
unfinished ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import zarr

from vo_data import __version__, store
from vo_data.config import check_choice, check_range, config_to_dict
from vo_data.datasets.readers import discover_sequences, read_sequence, sequence_key
from vo_data.datasets.sequence import FORMATS, Sequence
from vo_data.errors import UserError
from vo_data.stages.runner import (FAILED, SKIPPED, Outcome, StageReport, finished_frames, resolve_url,
                                   run_stage, stream_blocks)
from vo_data.tartanair import png_size, read_png_raw

STAGE = "convert"
DONE = "converted"


@dataclass(frozen=True)
class RealConvertConfig:
    """What determines a converted sequence's bytes (recorded in its ``stages`` attr).

    Attributes:
        format: ``euroc``, ``tumvi``, ``uzhfpv``, or None to detect it per folder.
        calib: a calibration file to use instead of the sequence's own (Kalibr or ASL yaml).
        camera: camera id (``cam0``).
        chunk_frames: frames per chunk of ``images/nominal`` (and per streamed block).
    """

    format: str | None = None
    calib: str | None = None
    camera: str = "cam0"
    chunk_frames: int = store.DEFAULT_CHUNK_FRAMES

    def __post_init__(self) -> None:
        if self.format is not None:
            check_choice("--format", self.format, FORMATS)
        check_range("chunk_frames", self.chunk_frames, 1, 4096)
        if self.calib is not None and not Path(self.calib).is_file():
            raise UserError(f"--calib {self.calib}: file not found; expected a Kalibr camchain or an "
                            "ASL sensor.yaml")


@dataclass(frozen=True)
class RealConvertTask:
    """One sequence to convert (picklable)."""

    fmt: str
    path: Path
    store_url: str
    config: RealConvertConfig


def stage_config(cfg: RealConvertConfig, fmt: str) -> dict:
    """The JSON config recorded in ``stages`` (the detected format included)."""
    return {**config_to_dict(cfg), "format": fmt,
            "calib": str(Path(cfg.calib).resolve()) if cfg.calib else None}


def read_grey(path: Path, hw: tuple[int, int], out: np.ndarray) -> np.ndarray:
    """A frame as (H,W) uint8 grey into ``out``: 8-bit as is, 16-bit >> 8, colour -> grey.

    Raises:
        UserError: not a decodable PNG, another size, or a dtype other than uint8/uint16.
    """
    img = read_png_raw(path)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise UserError(f"{path}: image of {img.dtype}; expected 8- or 16-bit grey or colour")
    if img.ndim == 3:
        code = {3: cv2.COLOR_BGR2GRAY, 4: cv2.COLOR_BGRA2GRAY}.get(img.shape[2])
        if code is None:
            raise UserError(f"{path}: image with {img.shape[2]} channels; expected 1, 3 or 4")
        img = cv2.cvtColor(img, code)
    if img.shape != hw:
        raise UserError(f"{path}: image is {img.shape[1]}x{img.shape[0]} pixels; expected "
                        f"{hw[1]}x{hw[0]} (the calibration's resolution)")
    out[...] = img
    return out


def _check_overlap(seq: Sequence) -> None:
    t0, t1 = int(seq.stamp_ns[0]), int(seq.stamp_ns[-1])
    for what, st, src in (("IMU", seq.imu_stamp_ns, seq.sources["imu"]),
                          ("ground truth", seq.gt_stamp_ns, seq.sources["ground_truth"])):
        if int(st[-1]) < t0 or int(st[0]) > t1:
            raise UserError(f"{src}: {what} stamps {int(st[0])}..{int(st[-1])} ns do not overlap the images' "
                            f"{t0}..{t1} ns; expected the same clock")


def _attrs(seq: Sequence) -> dict:
    cam = seq.camera
    return {
        "rate_hz": seq.rate_hz, "width": cam.width, "height": cam.height, "K": cam.K.tolist(),
        "camera": seq.camera_id, "world_frame": store.DATASET_WORLD_FRAME, "camera_axes": store.CAMERA_AXES,
        "source": str(Path(seq.path).resolve()), "kind": store.KIND_CAMERA_IMU, "dataset": seq.dataset,
        "camera_model": cam.to_attrs(), "imu": seq.imu_noise.to_attrs(),
        "imu_rate_hz": float(1e9 / np.median(np.diff(seq.imu_stamp_ns))) if len(seq.imu_stamp_ns) > 1 else 0.0,
        "sources": dict(seq.sources),
    }


def write_sequence(root: zarr.Group, seq: Sequence, cfg: RealConvertConfig, config: dict,
                   progress: Callable[[int], None] | None) -> int:
    """Write one read sequence into its group of ``root``; returns T."""
    t = seq.frames
    if t < 2:
        raise UserError(f"{seq.sources['images']}: {t} image(s); expected at least 2")
    hw = (seq.camera.height, seq.camera.width)
    for p in seq.image_paths:
        got = png_size(p)
        if got != hw:
            raise UserError(f"{p}: image is {got[1]}x{got[0]} pixels; expected {hw[1]}x{hw[0]} (the "
                            f"calibration's resolution, {seq.sources['calibration']})")
    _check_overlap(seq)
    extras = sorted(seq.gt_extra)
    arrays = store.camera_imu_arrays(t, hw[0], hw[1], len(seq.imu_stamp_ns), len(seq.gt_stamp_ns), extras)
    group = store.begin_trajectory(root, seq.key, _attrs(seq), arrays, cfg.chunk_frames)
    out = {name: group[name] for name in arrays}
    store.write_frames(out["stamp_ns"], 0, seq.stamp_ns.astype(np.int64))
    store.write_frames(out["stamp_s"], 0, seq.stamp_ns.astype(np.float64) / 1e9)
    store.write_frames(out["imu/stamp_ns"], 0, seq.imu_stamp_ns.astype(np.int64))
    store.write_frames(out["imu/gyro_rad_s"], 0, seq.gyro_rad_s.astype(np.float64))
    store.write_frames(out["imu/accel_m_s2"], 0, seq.accel_m_s2.astype(np.float64))
    store.write_frames(out["gt/stamp_ns"], 0, seq.gt_stamp_ns.astype(np.int64))
    store.write_frames(out["gt/T_world_body"], 0, seq.T_world_body.astype(np.float64))
    for name in extras:
        store.write_frames(out[f"gt/{name}"], 0, seq.gt_extra[name].astype(np.float64))

    c = cfg.chunk_frames
    buffers = [np.empty((c,) + hw, np.uint8) for _ in range(min(2, -(-t // c)))]
    images = out["images/nominal"]

    def fill(b: int, start: int, stop: int) -> None:
        for j, i in enumerate(range(start, stop)):
            read_grey(seq.image_paths[i], hw, buffers[b][j])

    def write(b: int, start: int, stop: int) -> int:
        store.write_frames(images, start, buffers[b][:stop - start])
        return stop - start

    stream_blocks(t, c, len(buffers), fill, write, progress)
    store.append_stage(group, STAGE, config, __version__)
    store.mark_complete(group)
    return t


def convert_sequence(task: RealConvertTask, progress: Callable[[int], None] | None = None) -> Outcome:
    """Convert one sequence (a task for :func:`vo_data.parallel.run_tasks`); a UserError becomes
    a failed outcome so the other sequences carry on."""
    import cv2.utils.logging

    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    cfg = task.config
    key = sequence_key(task.fmt, task.path, cfg.camera)
    try:
        root = store.open_store(task.store_url, "r+")
        config = stage_config(cfg, task.fmt)
        t = finished_frames(root, key, STAGE, config, f"{task.store_url}/{key}", DONE,
                            "use a new store to convert differently")
        if t is not None:
            return Outcome(key, SKIPPED, t)
        seq = read_sequence(task.path, task.fmt, Path(cfg.calib) if cfg.calib else None, cfg.camera)
        return Outcome(key, DONE, write_sequence(root, seq, cfg, config, progress))
    except UserError as e:
        return Outcome(key, FAILED, 0, str(e))


def convert_real(raw: str | Path, store_url: str | Path, config: RealConvertConfig = RealConvertConfig(), *,
                 workers: int = 1, scheduler: str | None = None, show_progress: bool = True) -> StageReport:
    """Convert every EuRoC / TUM-VI / UZH-FPV sequence at or below ``raw`` into ``store_url``.

    Raises:
        UserError: no sequence found, or ``store_url`` is not a usable store.
    """
    url = resolve_url(str(store_url), workers, scheduler)
    found = discover_sequences(Path(raw), config.format)
    tasks = [RealConvertTask(fmt, path, url, config) for fmt, path in found]
    keys = [sequence_key(t.fmt, t.path, config.camera) for t in tasks]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise UserError(f"{raw}: two sequences map to the store key {dup[0]!r}; expected distinct "
                        "sequence folder names")
    with store.writer_lock(url):  # one writer per store, held until the last write
        root = store.create_store(url)
        for t, key in zip(tasks, keys):  # a clash with what the store holds is refused before any write
            finished_frames(root, key, STAGE, stage_config(config, t.fmt), f"{url}/{key}", DONE,
                            "use a new store to convert differently")
        store.require_parents(root, keys)
        totals = [image_count(t.fmt, t.path) for t in tasks]
        return run_stage(convert_sequence, tasks, totals, stage=STAGE, done=DONE, store_url=url,
                         workers=workers, scheduler=scheduler, show_progress=show_progress)


def image_count(fmt: str, path: Path) -> int:
    """PNGs in a sequence's image folder (the progress bar's total; 0 when absent)."""
    from vo_data.datasets.readers import asl_root

    folder = Path(path) / "img" if fmt == "uzhfpv" else asl_root(Path(path)) / "cam0" / "data"
    pattern = "image_0_*.png" if fmt == "uzhfpv" else "*.png"
    return sum(1 for _ in folder.glob(pattern)) if folder.is_dir() else 0
