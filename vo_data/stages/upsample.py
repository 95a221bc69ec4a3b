"""Upsample: re-render every complete trajectory of a store at a higher frame rate, store to store.

Per trajectory (one task, run in parallel over trajectories by :mod:`vo_data.parallel`), the
output group has the input's key and layout at ``rate_hz`` (see :mod:`vo_data.render` for what
each frame is), plus ``valid`` (T,H,W) bool (False at filled holes) and ``source_index`` (T,)
float64 (the fractional source frame of each output frame). Its attrs record ``rate_hz``, the
source store and trajectory (``source``, ``source_store``, ``source_trajectory``,
``source_rate_hz``), and ``stages`` = the source's stages followed by this one with its config.

Streaming: the renderer holds two source frames; the reader keeps at most two source chunks
decoded and the writer two output blocks (one filling, one being compressed and written by a
writer thread while the next renders), so memory is bounded whatever T is. Output blocks are
written as whole chunks (the source's chunk length).

Resumable and idempotent, like convert: a group is created incomplete, written front to back and
marked complete last. A rerun skips groups complete with the same config, re-creates incomplete
ones (an interrupted run's leftovers) and produces the same bytes, since nothing depends on the
worker count or order. A group complete with another config is refused: use another OUT store.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from vo_data import __version__, store
from vo_data.config import check_range, config_to_dict
from vo_data.errors import UserError
from vo_data.render import RenderConfig
from vo_data.stages.runner import (FAILED, SKIPPED, BlockWriter, Outcome, StageReport, complete_group,
                                   finished_frames, resolve_url, run_stage, single_threaded_libraries)

STAGE = "upsample"
DONE = "upsampled"
#: Bump when anything changes the bytes a trajectory gets for the same config.
UPSAMPLE_VERSION = 1
#: Relative slack when comparing the requested rate with the source rate.
RATE_RTOL = 1e-9


@dataclass(frozen=True)
class UpsampleConfig:
    """What determines an upsampled trajectory's bytes (recorded in its ``stages`` attr).

    Attributes:
        rate_hz: output frame rate, Hz (> 0 and at least the source rate; equal reproduces it).
        render: renderer tolerances.
    """

    rate_hz: float = 40.0
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        check_range("rate_hz", self.rate_hz, 0.0, None, lo_open=True)


def stage_config(config: UpsampleConfig) -> dict:
    """The JSON config recorded in the ``stages`` attr (everything that affects the bytes)."""
    return {**config_to_dict(config), "upsample_version": UPSAMPLE_VERSION}


@dataclass(frozen=True)
class UpsampleTask:
    """One trajectory to re-render (picklable: travels to dask workers)."""

    key: str
    in_url: str
    out_url: str
    config: UpsampleConfig


class _ChunkReader:
    """Frame-by-frame reads of a zarr array that decode each chunk once (two chunks kept)."""

    def __init__(self, arr) -> None:
        self.arr = arr
        self.chunk = int(arr.chunks[0])
        self.blocks: dict[int, np.ndarray] = {}

    def __call__(self, i: int) -> np.ndarray:
        c = i // self.chunk
        if c not in self.blocks:
            for old in [b for b in self.blocks if b < c - 1]:
                del self.blocks[old]
            self.blocks[c] = store.read_chunk(self.arr, c)
        return self.blocks[c][i - c * self.chunk]


class _BlockBuffers:
    """Output buffers of one block of ``chunk`` frames: the frame arrays' chunk j and the flow
    arrays' chunk j (flow k, k -> k+1, is known once frame k+1 is rendered)."""

    FRAME_ARRAYS = ("rgb", "depth_m", "valid")
    FLOW_ARRAYS = ("flow_px", "flow_mask")

    def __init__(self, group, chunk: int) -> None:
        self.bufs = {name: np.empty((chunk,) + tuple(group[name].shape[1:]), group[name].dtype)
                     for name in self.FRAME_ARRAYS + self.FLOW_ARRAYS}

    def write(self, out: dict, start: int, frames: int, flows: int) -> int:
        """Write the first ``frames`` frames and ``flows`` flows at ``start``; returns ``frames``."""
        for name in self.FRAME_ARRAYS:
            store.write_frames(out[name], start, self.bufs[name][:frames])
        if flows > 0:
            for name in self.FLOW_ARRAYS:
                store.write_frames(out[name], start, self.bufs[name][:flows])
        return frames


def source_rate(group, where: str) -> float:
    """The ``rate_hz`` attr of a source trajectory group (UserError when missing or not > 0)."""
    rate = group.attrs.get("rate_hz")
    if not isinstance(rate, (int, float)) or not rate > 0:
        raise UserError(f"{where}: rate_hz attr is {rate!r}; expected a positive frame rate")
    return float(rate)


def check_rate(rate_hz: float, src_rate_hz: float, where: str) -> None:
    """UserError unless the output rate is at least the source rate."""
    if rate_hz < src_rate_hz * (1.0 - RATE_RTOL):
        raise UserError(f"--rate-hz {rate_hz:g} is below the source rate {src_rate_hz:g} Hz of "
                        f"{where}; expected a rate >= {src_rate_hz:g} Hz (upsampling only)")


def upsample_trajectory(task: UpsampleTask, progress: Callable[[int], None] | None = None) -> Outcome:
    """Re-render one trajectory into the output store (a task for :func:`run_tasks`).

    Returns a failed outcome (with the one-line message) for a UserError instead of raising, so
    the other trajectories of the run carry on.
    """
    with single_threaded_libraries():
        return _upsample_trajectory(task, progress)


def _upsample_trajectory(task: UpsampleTask, progress: Callable[[int], None] | None) -> Outcome:
    try:
        src = complete_group(task.in_url, task.key, "r", what="source trajectory")
        where = f"{task.in_url}/{task.key}"
        check_rate(task.config.rate_hz, source_rate(src, where), where)
        out_root = store.open_store(task.out_url, "r+")
        t = finished_frames(out_root, task.key, STAGE, stage_config(task.config),
                            f"{task.out_url}/{task.key}", DONE, "use a new OUT store")
        if t is not None:
            return Outcome(task.key, SKIPPED, t)
        return Outcome(task.key, DONE, _write(src, out_root, task, progress))
    except UserError as e:
        return Outcome(task.key, FAILED, 0, str(e))


def _write(src, out_root, task: UpsampleTask, progress: Callable[[int], None] | None) -> int:
    from vo_data.render import interpolate_poses, output_timeline, render_sequence

    where = f"{task.in_url}/{task.key}"
    cfg = task.config
    t_src, h, w = (int(s) for s in src["rgb"].shape[:3])
    stamp_src = np.asarray(store.read_frames(src["stamp_s"]), dtype=np.float64)
    T_src = np.asarray(store.read_frames(src["T_world_cam"]), dtype=np.float64)
    K = np.asarray(src.attrs["K"], dtype=np.float64)
    try:
        stamp_out, source_index = output_timeline(stamp_src, cfg.rate_hz)
    except ValueError as e:
        raise UserError(f"{where}/stamp_s: {e}; expected strictly increasing stamps") from None
    t = len(stamp_out)
    attrs = {k: src.attrs[k] for k in store.TRAJECTORY_ATTRS}
    attrs.update(rate_hz=float(cfg.rate_hz), source=f"{task.in_url}/{task.key}", source_store=task.in_url,
                 source_trajectory=task.key, source_rate_hz=source_rate(src, where),
                 stages=list(src.attrs.get("stages", [])))
    arrays = {**store.base_arrays(t, h, w), "valid": ((t, h, w), np.dtype(bool)),
              "source_index": ((t,), np.dtype(np.float64))}
    group = store.begin_trajectory(out_root, task.key, attrs, arrays, int(src["rgb"].chunks[0]),
                                   codecs=store.RERENDERED_CODECS)
    store.write_frames(group["stamp_s"], 0, stamp_out)
    store.write_frames(group["source_index"], 0, source_index)
    store.write_frames(group["T_world_cam"], 0, interpolate_poses(T_src, stamp_src, stamp_out, source_index))

    rgb_in, depth_in = _ChunkReader(src["rgb"]), _ChunkReader(src["depth_m"])
    flow_in, mask_in = _ChunkReader(src["flow_px"]), _ChunkReader(src["flow_mask"])
    out = {name: group[name] for name in _BlockBuffers.FRAME_ARRAYS + _BlockBuffers.FLOW_ARRAYS}
    frames = render_sequence(lambda i: (rgb_in(i), depth_in(i)), lambda i: (flow_in(i), mask_in(i)),
                             stamp_src, T_src, K, cfg.rate_hz, cfg.render)
    # Block j (frames and flows j*c .. j*c+c-1) is complete when frame (j+1)*c arrives with the
    # flow into it; a writer thread then compresses it while the next block renders. Two sets of
    # buffers in turn: BlockWriter.submit waits for block j-1's write, whose buffers block j+1 fills.
    c = int(group["rgb"].chunks[0])
    sets = [_BlockBuffers(group, c) for _ in range(min(2, -(-t // c)))]
    with BlockWriter("upsample-write", progress) as writer:
        for f in frames:
            k = f.index
            if f.flow_px is not None:
                b = sets[((k - 1) // c) % len(sets)].bufs
                b["flow_px"][(k - 1) % c] = f.flow_px
                b["flow_mask"][(k - 1) % c] = f.flow_mask
            if k > 0 and k % c == 0:
                writer.submit(sets[(k // c - 1) % len(sets)].write, out, k - c, c, c)
            b = sets[(k // c) % len(sets)].bufs
            b["rgb"][k % c] = f.rgb
            b["depth_m"][k % c] = f.depth_m
            b["valid"][k % c] = f.valid
        if t > 0:
            start = (t - 1) // c * c
            writer.submit(sets[(start // c) % len(sets)].write, out, start, t - start, t - 1 - start)
    store.append_stage(group, STAGE, stage_config(cfg), __version__)
    store.mark_complete(group)
    return t


def upsample(in_url: str | Path, out_url: str | Path, config: UpsampleConfig = UpsampleConfig(), *,
             trajectories: list[str] | None = None, workers: int = 1, scheduler: str | None = None,
             show_progress: bool = True) -> StageReport:
    """Re-render trajectories of the store at ``in_url`` at ``config.rate_hz`` into ``out_url``.

    Args:
        trajectories: keys to re-render (default: every trajectory of IN; incomplete ones are
            reported as failed, the complete ones are still done).
    Returns the per-trajectory outcomes; the caller decides how to report failures (the CLI
    prints one line each and exits 2).
    Raises:
        UserError: IN is not a store (or another schema version), OUT is IN or not usable, no
            trajectory to do, a requested trajectory is missing, or the rate is below a source
            trajectory's rate (checked for all before anything is written).
    """
    src_url = resolve_url(str(in_url), workers, scheduler)
    dst_url = resolve_url(str(out_url), workers, scheduler)
    if src_url == dst_url:
        raise UserError(f"{out_url}: OUT_STORE is IN_STORE; expected a new store for the "
                        f"{config.rate_hz:g} Hz trajectories")
    src_root = store.open_store(src_url, "r")
    if trajectories:
        keys = list(dict.fromkeys(trajectories))
        for k in keys:
            store.trajectory_group(src_root, k)  # UserError naming the store when missing
    else:
        keys = store.list_trajectories(src_root, complete_only=False)
        if not keys:
            raise UserError(f"{in_url}: no trajectory; expected a store written by `vo-data convert`")
    for k in keys:
        g = src_root[k]
        if store.is_complete(g):
            check_rate(config.rate_hz, source_rate(g, f"{in_url}/{k}"), f"{in_url}/{k}")
    with store.writer_lock(dst_url):  # one writer per OUT store, held until the last write
        out_root = store.create_store(dst_url)  # also drops stale consolidated metadata first
        for k in keys:  # a clash with what OUT holds is refused before anything is written
            finished_frames(out_root, k, STAGE, stage_config(config), f"{dst_url}/{k}", DONE,
                            "use a new OUT store")
        # parallel workers of sibling trajectories must not race to create the same env/difficulty
        # group (with 2 workers one of them failed with ContainsGroupError, seen in CI)
        store.require_parents(out_root, keys)
        tasks = [UpsampleTask(k, src_url, dst_url, config) for k in keys]
        totals = []
        for k in keys:
            g = src_root[k]
            try:
                stamps = np.asarray(g["stamp_s"][:], dtype=np.float64)
                totals.append(int(np.floor((stamps[-1] - stamps[0]) * config.rate_hz + 1e-6)) + 1)
            except (KeyError, IndexError):
                totals.append(0)
        return run_stage(upsample_trajectory, tasks, totals, stage=STAGE, done=DONE, store_url=dst_url,
                         workers=workers, scheduler=scheduler, show_progress=show_progress)
