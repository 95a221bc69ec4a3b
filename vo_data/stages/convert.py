"""Ingest: raw TartanAirV2 trajectories -> one chunked Zarr v3 store (the layout of vo_data.store).

Per trajectory (one task, run in parallel over trajectories by :mod:`vo_data.parallel`):

1. Validate before writing anything: modality folders, file counts (depth T, flow T-1), every
   PNG's header size against frame 0's, the pose file (7 columns, finite, unit quaternions, one
   row per frame). Any problem is a :class:`UserError` naming the file.
2. ``begin_trajectory`` (re-creates a group an interrupted run left incomplete), write the poses
   converted once from the NED body to OpenCV camera axes and ``stamp_s = i / rate_hz``.
3. Stream the frames: decode ``chunk_frames`` frames of every modality straight into a block's
   buffers, check them (CRCs, channels, size, finite), write them as whole chunks; a writer thread
   writes (compresses) one block while the next one is decoded. Memory holds two blocks,
   whatever T is.
4. Record the stage and mark the group complete, as the very last write.

A complete trajectory converted with the same config is skipped, so a rerun after a crash or a
SIGKILL redoes only the unfinished ones and the store ends up byte for byte as an uninterrupted run
would have left it. A trajectory that fails (bad file) is reported with the file and the problem;
the other trajectories are still converted (their tasks are independent), the failed one stays
incomplete, and the run exits non-zero. Fix the file and rerun: only the failed ones are redone.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import zarr

from vo_data import __version__, store
from vo_data.config import check_range, config_to_dict
from vo_data.errors import UserError
from vo_data.geometry import intrinsics_from_values, intrinsics_matrix, ned_body_to_opencv
from vo_data.stages.runner import (FAILED, SKIPPED, BlockWriter, Outcome, StageReport, finished_frames,
                                   resolve_url, run_stage)
from vo_data.tartanair import (
    DEFAULT_CAMERA,
    RawTrajectory,
    discover_trajectories,
    png_size,
    read_depth,
    read_flow,
    read_poses,
    read_rgb,
)

STAGE = "convert"
DONE = "converted"


@dataclass(frozen=True)
class ConvertConfig:
    """What determines a converted trajectory's bytes (recorded in its ``stages`` attr).

    Attributes:
        rate_hz: frame rate of the raw data, Hz (TartanAirV2: 10).
        intrinsics: (fx, fy, cx, cy) in pixels, or None for the 90-degree TartanAir pinhole
            (fx = fy = W/2, cx = (W-1)/2, cy = (H-1)/2).
        chunk_frames: frames per chunk of the image arrays (and per streamed block).
        camera: raw camera id whose folders are read.
    """

    rate_hz: float = 10.0
    intrinsics: tuple[float, float, float, float] | None = None
    chunk_frames: int = store.DEFAULT_CHUNK_FRAMES
    camera: str = DEFAULT_CAMERA

    def __post_init__(self) -> None:
        check_range("rate_hz", self.rate_hz, 0.0, None, lo_open=True)
        check_range("chunk_frames", self.chunk_frames, 1, 4096)
        if self.intrinsics is not None:
            if len(self.intrinsics) != 4:
                raise UserError(f"intrinsics = {self.intrinsics!r}: expected 4 values fx,fy,cx,cy")
            fx, fy, cx, cy = self.intrinsics
            check_range("intrinsics fx", fx, 0.0, None, lo_open=True)
            check_range("intrinsics fy", fy, 0.0, None, lo_open=True)
            check_range("intrinsics cx", cx)
            check_range("intrinsics cy", cy)


@dataclass(frozen=True)
class ConvertTask:
    """One trajectory to convert (picklable: travels to dask workers)."""

    trajectory: RawTrajectory
    store_url: str
    config: ConvertConfig


def stage_config(config: ConvertConfig) -> dict:
    """The JSON config recorded in the ``stages`` attr (everything that affects the bytes)."""
    return config_to_dict(config)


def _intrinsics(config: ConvertConfig, width: int, height: int) -> np.ndarray:
    if config.intrinsics is None:
        return intrinsics_matrix(width, height)
    return intrinsics_from_values(*config.intrinsics)


def _check_headers(paths: list[Path], hw: tuple[int, int], what: str) -> None:
    """Every PNG's IHDR size equals frame 0's (cheap: 24 bytes per file, no decoding)."""
    for p in paths:
        if p.suffix != ".png":
            continue
        got = png_size(p)
        if got != hw:
            raise UserError(f"{p}: {what} is {got[1]}x{got[0]} pixels; expected {hw[1]}x{hw[0]} like "
                            "frame 0's RGB image")


def _quiet_opencv() -> None:
    """OpenCV logs decoder warnings straight to stderr; a bad PNG must give one line, ours."""
    import cv2.utils.logging

    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)


class _Block:
    """Buffers for ``chunk_frames`` frames of every modality (reused block after block)."""

    def __init__(self, c: int, h: int, w: int) -> None:
        self.rgb = np.empty((c, h, w, 3), np.uint8)
        self.depth = np.empty((c, h, w), np.float32)
        self.flow = np.empty((c, h, w, 2), np.float32)
        self.mask = np.empty((c, h, w), np.uint8)

    def write(self, out: dict, start: int, n: int, nf: int) -> int:
        """Write the first ``n`` frames (``nf`` flows) at frame ``start``; returns ``n``."""
        if nf > 0:
            store.write_frames(out["flow_px"], start, self.flow[:nf])
            store.write_frames(out["flow_mask"], start, self.mask[:nf])
        store.write_frames(out["rgb"], start, self.rgb[:n])
        store.write_frames(out["depth_m"], start, self.depth[:n])
        return n


def convert_trajectory(task: ConvertTask, progress: Callable[[int], None] | None = None) -> Outcome:
    """Convert one raw trajectory into its group of the store (a task for :func:`run_tasks`).

    Returns a failed outcome (with the one-line message) for a UserError instead of raising, so
    the other trajectories of the run carry on.
    """
    traj, cfg = task.trajectory, task.config
    _quiet_opencv()
    try:
        root = store.open_store(task.store_url, "r+")
        t = finished_frames(root, traj.key, STAGE, stage_config(cfg), f"{task.store_url}/{traj.key}",
                            DONE, "use a new store to convert differently")
        if t is not None:
            return Outcome(traj.key, SKIPPED, t)
        return Outcome(traj.key, DONE, _write_trajectory(root, traj, cfg, progress))
    except UserError as e:
        return Outcome(traj.key, FAILED, 0, str(e))


def _write_trajectory(root: zarr.Group, traj: RawTrajectory, cfg: ConvertConfig,
                      progress: Callable[[int], None] | None) -> int:
    t = traj.validate()
    if t < 2:
        raise UserError(f"{traj.path}: {t} frame(s); expected at least 2 (flow needs a pair)")
    rgb_paths, depth_paths, flow_paths = traj.rgb_paths(), traj.depth_paths(), traj.flow_paths()
    hw = png_size(rgb_paths[0])
    _check_headers(rgb_paths, hw, "RGB image")
    _check_headers(depth_paths, hw, "depth image")
    _check_headers(flow_paths, hw, "flow image")
    T_world_body = read_poses(traj.pose_path(), expected_frames=t)
    h, w = hw
    K = _intrinsics(cfg, w, h)
    attrs = {
        "rate_hz": float(cfg.rate_hz), "width": w, "height": h, "K": K.tolist(), "camera": traj.camera,
        "world_frame": store.WORLD_FRAME, "camera_axes": store.CAMERA_AXES,
        "source": str(Path(traj.path).resolve()),
    }
    group = store.begin_trajectory(root, traj.key, attrs, store.base_arrays(t, h, w), cfg.chunk_frames)
    out = {name: group[name] for name in store.base_arrays(0, 1, 1)}
    store.write_frames(out["T_world_cam"], 0, ned_body_to_opencv(T_world_body))
    store.write_frames(out["stamp_s"], 0, np.arange(t, dtype=np.float64) / float(cfg.rate_hz))

    # Two sets of block buffers, used in turn: while a writer thread hands block k to Zarr
    # (compression runs in Zarr's threads), this thread decodes block k+1 into the other set
    # (cv2.imdecode releases the GIL). Memory stays two blocks whatever T is, each buffer is
    # reused (no page faults on fresh ones), and each block's write ends before its buffers are
    # refilled and before the group is marked complete, so the bytes are those of a serial run.
    c = cfg.chunk_frames
    blocks = [_Block(c, h, w) for _ in range(min(2, -(-t // c)))]
    with BlockWriter("convert-write", progress) as writer:
        for k, (start, stop) in enumerate(store.iter_chunk_ranges(t, c)):
            b, n, nf = blocks[k % len(blocks)], stop - start, min(stop, t - 1) - start
            for j, i in enumerate(range(start, stop)):  # decoded straight into the block's frames
                read_rgb(rgb_paths[i], hw, out=b.rgb[j])
                read_depth(depth_paths[i], hw, out=b.depth[j], finite=True)
            for j, i in enumerate(range(start, start + nf)):
                read_flow(flow_paths[i], hw, out=(b.flow[j], b.mask[j]))
            writer.submit(b.write, out, start, n, nf)  # after block k-1's write: its buffers are free
    store.append_stage(group, STAGE, stage_config(cfg), __version__)
    store.mark_complete(group)
    return t


def convert(raw_root: str | Path, store_url: str | Path, config: ConvertConfig = ConvertConfig(), *,
            workers: int = 1, scheduler: str | None = None, show_progress: bool = True) -> StageReport:
    """Convert every trajectory under ``raw_root`` into the store at ``store_url``.

    ``raw_root`` may be a root of environments, one environment, one ``Data_*`` folder or one
    trajectory folder. Returns the per-trajectory outcomes; the caller decides how to report
    failures (the CLI prints one line each and exits 2).

    Raises:
        UserError: no trajectories under ``raw_root``, or ``store_url`` is not a usable store.
    """
    url = resolve_url(str(store_url), workers, scheduler)
    trajs = discover_trajectories(Path(raw_root), camera=config.camera, validate=False)
    with store.writer_lock(url):  # one writer per store, held until the last write
        root = store.create_store(url)  # also drops stale consolidated metadata before any worker writes
        for t in trajs:  # a clash with what the store holds is refused before anything is written
            finished_frames(root, t.key, STAGE, stage_config(config), f"{url}/{t.key}", DONE,
                            "use a new store to convert differently")
        store.require_parents(root, [t.key for t in trajs])
        tasks = [ConvertTask(t, url, config) for t in trajs]
        # Frame totals for the bar come from the RGB folders (missing folders count 0 and fail later).
        totals = []
        for t in trajs:
            try:
                totals.append(t.frame_count())
            except UserError:
                totals.append(0)
        return run_stage(convert_trajectory, tasks, totals, stage=STAGE, done=DONE, store_url=url,
                         workers=workers, scheduler=scheduler, show_progress=show_progress)
