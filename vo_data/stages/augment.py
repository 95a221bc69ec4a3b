"""Augment: add the three frame-aligned grayscale regime streams to every complete trajectory.

Per trajectory (one task, run in parallel over trajectories by :mod:`vo_data.parallel`), for each
requested regime (:class:`vo_data.regimes.Regime`), an array ``images/<regime>`` (T,H,W) uint8 with
the same T as ``rgb``:

- ``nominal``: OpenCV's RGB -> gray (``cv2.COLOR_RGB2GRAY``) of ``rgb``;
- ``blur``: the ``nominal`` frame motion-blurred along its own flow
  (:func:`vo_data.blur.exposure_motion` from the flows on both sides of the frame, then
  :func:`vo_data.blur.motion_blur_grey`, integrated in linear intensity, as the sensor would);
- ``blur_noise``: gamma-domain Gaussian noise (:func:`vo_data.noise.gamma_noise`) on the ``blur``
  gray frame, drawn from :func:`vo_data.noise.frame_rng` (seed, trajectory key, frame index).

With no motion ``blur`` equals ``nominal`` byte for byte. Blurring the grey frame rather than each
colour channel before the grey conversion (augment_version 1) costs a third and moves the PSNR
against a sub-frame rendered reference by under 0.2 dB (docs/augment.md).

Streaming: ``chunk_frames`` (the ``rgb`` chunk) frames at a time, plus one flow on each side, so
memory is bounded whatever T is; every block is written as whole chunks. A reader thread decodes
block k+1 and a writer thread compresses block k-1 while block k is computed
(:class:`vo_data.stages.runner.BlockWriter`), so memory holds three blocks; inside a block a
third thread computes frame i+1's exposure motion while frame i is blurred.

Resumable and idempotent, like convert: an array starts with ``complete = false`` and is marked
complete after its last chunk; the trajectory's ``stages`` attr then records the run. A rerun
skips streams that are complete with the same parameters (their attrs), rebuilds incomplete ones
from scratch (same bytes: nothing depends on worker count or order), and refuses a complete stream
made with other parameters unless ``force`` (rebuilding it would silently invalidate whatever was
computed from it, e.g. embeddings).
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from vo_data import __version__, store
from vo_data.blur import exposure_motion, motion_blur_grey
from vo_data.config import check_choice, check_range, config_to_dict
from vo_data.errors import UserError
from vo_data.noise import frame_rng, gamma_noise
from vo_data.regimes import Regime
from vo_data.stages.runner import (FAILED, SKIPPED, BlockWriter, Outcome, StageReport, complete_group,
                                   resolve_url, run_stage, single_threaded_libraries)

STAGE = "augment"
DONE = "augmented"
#: Bump when anything changes the bytes a stream gets for the same parameters.
#: 2: blur of the grey frame (was: of each RGB channel), exact 8-bit encode, compiled flow
#: inversion check, 2 fixed-point iterations (was 5), chamfer nearest fill, default bilinear taps.
#: 3: the noise's standard normals by inverse CDF from 16 raw bits of the frame's generator
#: (was numpy's ``standard_normal``; :mod:`vo_data.noise`): ``blur_noise`` bytes change, same
#: model and sigma; ``nominal`` and ``blur`` bytes are those of version 2.
AUGMENT_VERSION = 3
GRAY_CONVERSION = "cv2.COLOR_RGB2GRAY"
#: Tap interpolation name -> OpenCV flag.
INTERPOLATIONS = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC}


def parse_regimes(value: str) -> tuple[Regime, ...]:
    """``all`` or one regime name (``nominal``, ``blur``, ``blur_noise``) -> the regimes to build."""
    if value == "all":
        return tuple(Regime)
    try:
        return (Regime(value),)
    except ValueError:
        raise UserError(f"--regime {value!r} is not a regime; expected one of "
                        f"{['all'] + [r.value for r in Regime]}") from None


@dataclass(frozen=True)
class AugmentConfig:
    """What determines the regime streams' bytes (recorded in each array's attrs).

    Attributes:
        regimes: the streams to build.
        exposure_ms: simulated exposure, milliseconds, centred on each frame's stamp (>= 0;
            0 gives no blur). 12.5 ms is a 180-degree shutter at 40 Hz.
        noise_sigma: std of the additive noise on linear intensity in [0, 1] (>= 0).
        gamma: encoding gamma of the 8-bit images (> 0), for blur and noise.
        seed: noise seed (>= 0); a frame's noise depends on (seed, trajectory key, frame index).
        interpolation: how the blur's taps sample the frame: ``cubic`` (default) or ``linear``
            (bilinear, about half the stage's blur time). Bilinear look-ups at fractional positions
            also low-pass the image: against a sub-frame rendered reference (640 px fixture)
            bilinear taps score 41.6-42.4 dB at a 50 ms exposure (cubic 42.5-43.6) and 42.3-43.2 dB
            at 12.5 ms (cubic 45.9-47.4), about level with no blur at all, so cubic stays the
            default: accuracy first (docs/augment.md).
    """

    regimes: tuple[Regime, ...] = tuple(Regime)
    exposure_ms: float = 12.5
    noise_sigma: float = 0.0125
    gamma: float = 2.2
    seed: int = 0
    interpolation: str = "cubic"

    def __post_init__(self) -> None:
        if not self.regimes:
            raise UserError("regimes: empty; expected at least one of "
                            f"{[r.value for r in Regime]}")
        for r in self.regimes:
            if not isinstance(r, Regime):
                raise UserError(f"regimes: {r!r} is not a regime; expected one of {[m.value for m in Regime]}")
        check_range("exposure_ms", self.exposure_ms, 0.0, None)
        check_range("noise_sigma", self.noise_sigma, 0.0, None)
        check_range("gamma", self.gamma, 0.0, None, lo_open=True)
        check_range("seed", self.seed, 0, 2**63 - 1)
        check_choice("interpolation", self.interpolation, INTERPOLATIONS)

    @property
    def exposure_s(self) -> float:
        """Exposure time in seconds."""
        return self.exposure_ms / 1e3


def stream_params(regime: Regime, config: AugmentConfig) -> dict:
    """The attrs that determine ``images/<regime>``'s bytes (compared to skip or refuse a rebuild)."""
    params: dict = {"regime": regime.value, "gray": GRAY_CONVERSION, "augment_version": AUGMENT_VERSION}
    if regime.needs_blur:
        params.update(exposure_s=config.exposure_s, gamma=config.gamma, blur_space="linear gray",
                      interpolation=config.interpolation)
    if regime.needs_noise:
        params.update(noise_sigma=config.noise_sigma, seed=config.seed, noise_space="linear gray")
    return params


@dataclass(frozen=True)
class AugmentTask:
    """One trajectory to augment (picklable: travels to dask workers)."""

    key: str
    store_url: str
    config: AugmentConfig
    force: bool = False


def augment_frames(rgb: np.ndarray, flows: np.ndarray, masks: np.ndarray, first_flow: int,
                   frames: range, total_frames: int, rate_hz: float, key: str,
                   config: AugmentConfig, motion_pool: Executor | None = None) -> dict[Regime, np.ndarray]:
    """The regime frames of a block (pure: arrays in, arrays out).

    Args:
        rgb: (len(frames),H,W,3) uint8 frames ``frames``.
        flows: (F,H,W,2) float32 flows ``first_flow .. first_flow+F-1`` (flow j is j -> j+1);
            must include ``i-1`` and ``i`` for every frame i of the block where they exist.
        masks: (F,H,W) uint8 masks of those flows.
        first_flow: index of ``flows[0]``.
        frames: the frame indices of ``rgb``.
        total_frames: T of the trajectory (the last frame has no forward flow).
        rate_hz: the trajectory's frame rate (the flows span 1/rate_hz s).
        key: trajectory key (noise seeding).
        config: the stage config.
        motion_pool: an executor (one thread) that computes the next frame's exposure motion
            while this one is blurred; None computes each in turn. Same result either way.

    Returns:
        regime -> (len(frames),H,W) uint8, for ``config.regimes``.
    """
    n, h, w = rgb.shape[:3]
    out = {r: np.empty((n, h, w), np.uint8) for r in config.regimes}
    need_blur = any(r.needs_blur for r in config.regimes)

    def flow_at(j: int):
        if j < 0 or j > total_frames - 2:
            return None, None
        return flows[j - first_flow], masks[j - first_flow]

    def motion_at(i: int) -> np.ndarray:
        (f_prev, m_prev), (f_next, m_next) = flow_at(i - 1), flow_at(i)
        if f_prev is None and f_next is None:  # a single-frame trajectory: nothing moves
            return np.zeros((h, w, 2), np.float32)
        return exposure_motion(f_prev, f_next, m_prev, m_next, config.exposure_s, rate_hz)

    # With a pool, frame b+1's exposure motion is computed while frame b is blurred (both release
    # the GIL); each frame's motion depends on its own flows only, so the bytes are the same.
    submit = motion_pool.submit if motion_pool is not None else lambda fn, *a: _done(fn(*a))
    ahead = submit(motion_at, frames[0]) if need_blur and n else None
    for b, i in enumerate(frames):
        grey = cv2.cvtColor(rgb[b], cv2.COLOR_RGB2GRAY)
        if Regime.NOMINAL in out:
            out[Regime.NOMINAL][b] = grey
        if not need_blur:
            continue
        motion = ahead.result()
        ahead = submit(motion_at, frames[b + 1]) if b + 1 < n else None
        blurred = motion_blur_grey(grey, motion, config.gamma, INTERPOLATIONS[config.interpolation])
        if Regime.BLUR in out:
            out[Regime.BLUR][b] = blurred
        if Regime.BLUR_NOISE in out:
            out[Regime.BLUR_NOISE][b] = gamma_noise(blurred, config.noise_sigma, config.gamma,
                                                    frame_rng(config.seed, key, i))
    return out


def _done(value) -> Future:
    """A future that already holds ``value`` (augment_frames without a pool)."""
    future: Future = Future()
    future.set_result(value)
    return future


def _plan(group, task: AugmentTask) -> list[Regime]:
    """The regimes of this task that need (re)building; UserError on a parameter clash."""
    todo = []
    for regime in task.config.regimes:
        params = stream_params(regime, task.config)
        path = regime.array_path
        if path in group:
            have = {k: v for k, v in group[path].attrs.asdict().items() if k != "complete"}
            complete = store.is_array_complete(group, path)
            if complete and have == params:
                continue
            if have != params and not task.force:  # an unfinished one too: never mix two runs' frames
                state = "already built" if complete else "partly built (an interrupted run)"
                raise UserError(f"{task.store_url}/{task.key}/{path}: {state} with {have}; expected "
                                f"{params}; pass --force to rebuild it")
        todo.append(regime)
    return todo


def augment_trajectory(task: AugmentTask, progress: Callable[[int], None] | None = None) -> Outcome:
    """Build the missing regime streams of one trajectory (a task for :func:`run_tasks`).

    Returns a failed outcome (with the one-line message) for a UserError instead of raising, so
    the other trajectories of the run carry on.
    """
    with single_threaded_libraries():
        return _augment_trajectory(task, progress)


def _augment_trajectory(task: AugmentTask, progress: Callable[[int], None] | None) -> Outcome:
    try:
        group = complete_group(task.store_url, task.key, "r+")
        t = int(group["rgb"].shape[0])
        todo = _plan(group, task)
        if not todo:
            return Outcome(task.key, SKIPPED, t)
        _build(group, task, todo, progress)
        return Outcome(task.key, DONE, t, built=tuple(r.value for r in todo))
    except UserError as e:
        return Outcome(task.key, FAILED, 0, str(e))


def _build(group, task: AugmentTask, todo: list[Regime], progress: Callable[[int], None] | None) -> None:
    cfg = task.config
    rgb_arr, flow_arr, mask_arr = group["rgb"], group["flow_px"], group["flow_mask"]
    t, h, w = rgb_arr.shape[:3]
    if flow_arr.shape[0] != max(t - 1, 0) or mask_arr.shape[0] != flow_arr.shape[0]:
        raise UserError(f"{task.store_url}/{task.key}: flow_px has {flow_arr.shape[0]} frames for "
                        f"{t} rgb frames; expected T-1 = {t - 1}")
    rate_hz = float(group.attrs["rate_hz"])
    chunk = int(rgb_arr.chunks[0])
    block_cfg = dataclasses.replace(cfg, regimes=tuple(todo))
    arrays = {r: store.add_array(group, r.array_path, (t, h, w), np.uint8, stream_params(r, cfg),
                                 chunk_frames=chunk) for r in todo}
    need_flow = any(r.needs_blur for r in todo)

    def read(start: int, stop: int, carry: tuple[np.ndarray, np.ndarray] | None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """The block's rgb and the flows i-1 and i of each of its frames (first flow index).

        ``carry``: flow ``start - 1`` and its mask, the previous block's last ones, so that the
        flow chunk they lie in is not decoded a second time (the blocks are the rgb chunks, so
        flow ``start - 1`` is in the chunk before: reading it again decoded each flow chunk twice).
        """
        f0, f1 = max(start - 1, 0), min(stop, t - 1)
        if need_flow and f1 > f0:
            if carry is not None and f0 == start - 1:
                flows = np.concatenate([carry[0][None], store.read_frames(flow_arr, start, f1)])
                masks = np.concatenate([carry[1][None], store.read_frames(mask_arr, start, f1)])
            else:
                flows, masks = store.read_frames(flow_arr, f0, f1), store.read_frames(mask_arr, f0, f1)
        else:
            flows, masks = np.zeros((0, h, w, 2), np.float32), np.zeros((0, h, w), np.uint8)
        return store.read_frames(rgb_arr, start, stop), flows, masks, f0

    def write(start: int, block: dict) -> int:
        for r in todo:
            store.write_frames(arrays[r], start, block[r])
        return len(block[todo[0]])

    ranges = list(store.iter_chunk_ranges(t, chunk))
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="augment-read") as reader, \
            ThreadPoolExecutor(max_workers=1, thread_name_prefix="augment-motion") as motion_pool, \
            BlockWriter("augment-write", progress) as writer:
        ahead = reader.submit(read, *ranges[0], None) if ranges else None
        for k, (start, stop) in enumerate(ranges):
            rgb, flows, masks, f0 = ahead.result()
            # the next block's frame `stop` needs flow stop - 1, the last one read here
            carry = (flows[-1], masks[-1]) if len(flows) and f0 + len(flows) == stop else None
            ahead = reader.submit(read, *ranges[k + 1], carry) if k + 1 < len(ranges) else None
            block = augment_frames(rgb, flows, masks, f0, range(start, stop), t, rate_hz, task.key, block_cfg,
                                   motion_pool)
            writer.submit(write, start, block)
    for r in todo:
        store.mark_array_complete(arrays[r])
    record = {**config_to_dict(block_cfg), "augment_version": AUGMENT_VERSION, "force": task.force}
    store.append_stage(group, STAGE, record, __version__)


def augment(store_url: str | Path, config: AugmentConfig = AugmentConfig(), *, force: bool = False,
            workers: int = 1, scheduler: str | None = None, show_progress: bool = True) -> StageReport:
    """Add the regime streams of ``config`` to every complete trajectory of the store.

    Returns the per-trajectory outcomes; the caller decides how to report failures (the CLI
    prints one line each and exits 2).

    Raises:
        UserError: ``store_url`` is not a store, or it has no complete trajectory.
    """
    url = resolve_url(str(store_url), workers, scheduler)
    store.open_store(url, "r")  # no store there: say so before creating a lock folder
    with store.writer_lock(url):  # one writer per store, held until the last write
        root = store.open_store(url, "r+")  # also drops stale consolidated metadata before any worker writes
        keys = store.list_trajectories(root)
        if not keys:
            raise UserError(f"{store_url}: no complete trajectory; expected a store written by "
                            "`vo-data convert` or `vo-data upsample`")
        tasks = [AugmentTask(k, url, config, force) for k in keys]
        for task in tasks:  # a parameter clash anywhere is refused before anything is written
            _plan(root[task.key], task)
        totals = [int(root[k]["rgb"].shape[0]) for k in keys]
        return run_stage(augment_trajectory, tasks, totals, stage=STAGE, done=DONE, store_url=url,
                         workers=workers, scheduler=scheduler, show_progress=show_progress)
