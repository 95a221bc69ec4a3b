"""Export: complete trajectories of a store -> one HDF5 file in the layout of :mod:`vo_data.hdf5`.

Per trajectory (one task, through the shared runner; serial, since one HDF5 file has one writer):
the trajectory group's attrs (with this stage appended to ``stages``) and every chosen complete
array, each chunked along time with whole frames per chunk and filtered as :data:`vo_data.hdf5.FILTERS`
says. Arrays are streamed block by block (the store's chunk length), so memory holds one block of
each array whatever T is.

The file is written under a temporary name next to OUT (:func:`vo_data.atomic.atomic_path`) and
renamed to OUT as the last step, so OUT exists only when whole, and two exports to the same OUT never mix (the last
to finish wins, both whole). A rerun with the same store contents and options finds OUT's export
record equal to what it would write and skips; anything else at OUT is refused unless
``overwrite``. An interrupted export starts again from scratch: HDF5 is not crash-safe (a file
killed mid-write may not open), so a partial file is never resumed; its temporary file is removed
by the next run once its writer has gone.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from vo_data import __version__, hdf5, store
from vo_data.atomic import atomic_path
from vo_data.config import check_range, config_to_dict
from vo_data.errors import UserError
from vo_data.stages.runner import (FAILED, SKIPPED, Outcome, StageReport, complete_group, resolve_url,
                                   run_stage)

STAGE = "export"
DONE = "exported"


@dataclass(frozen=True)
class ExportConfig:
    """What determines the exported file's bytes (recorded in its ``export`` attr and in each
    trajectory's ``stages``).

    Attributes:
        arrays: array names or group prefixes to export (``rgb``, ``images``, ``images/blur``);
            empty: every complete array.
        compression: ``auto`` (the measured per-array :data:`vo_data.hdf5.FILTERS`) or one filter
            spec for every array (``gzip-4``, ``shuffle+gzip-1``, ``lzf``, ``none``).
        chunk_frames: frames per HDF5 chunk of image datasets (records get long chunks).
    """

    arrays: tuple[str, ...] = ()
    compression: str = "auto"
    chunk_frames: int = hdf5.DEFAULT_CHUNK_FRAMES

    def __post_init__(self) -> None:
        check_range("chunk_frames", self.chunk_frames, 1, 4096)
        if self.compression != "auto":
            hdf5.parse_filter(self.compression)

    @property
    def filter_override(self) -> hdf5.Filter | None:
        return None if self.compression == "auto" else hdf5.parse_filter(self.compression)


def stage_config(config: ExportConfig) -> dict:
    """The JSON config recorded with the export (everything that affects the bytes)."""
    return config_to_dict(config)


@dataclass(frozen=True)
class ExportTask:
    """One trajectory to export into the (temporary) HDF5 file."""

    key: str
    store_url: str
    h5_path: str
    names: tuple[str, ...]
    config: ExportConfig
    threads: int = 1


def select_arrays(group, wanted: tuple[str, ...], where: str) -> list[str]:
    """Names of the complete arrays of ``group`` to export: all, or those matching ``wanted``
    (a name, or a group prefix such as ``images``), sorted.

    Raises:
        UserError: a wanted name matches no complete array.
    """
    names = [n for n, _ in store.arrays(group) if store.is_array_complete(group, n)]
    if not wanted:
        return names
    chosen: set[str] = set()
    for w in wanted:
        w = w.strip("/")
        hits = [n for n in names if n == w or n.startswith(w + "/")]
        if not hits:
            raise UserError(f"{where}: no complete array {w!r}; expected one of {names}")
        chosen.update(hits)
    return sorted(chosen)


def _write_group(f, group, task: ExportTask, progress: Callable[[int], None] | None) -> int:
    cfg = task.config
    attrs = group.attrs.asdict()
    attrs["stages"] = [*attrs.get("stages", []),
                       {"name": STAGE, "config": stage_config(cfg), "version": __version__}]
    out = f.create_group(task.key)
    out.attrs.update(hdf5.encode_attrs(attrs))
    src = {n: group[n] for n in task.names}
    dst = {}
    for n, arr in src.items():
        shape = tuple(int(s) for s in arr.shape)
        flt = hdf5.filter_for(n, arr.dtype, cfg.filter_override)
        ds = out.create_dataset(n, shape=shape, dtype=arr.dtype,
                                chunks=(store.time_chunk(n, shape, cfg.chunk_frames),) + shape[1:],
                                maxshape=(None,) + shape[1:] if shape[0] == 0 else None,
                                **flt.dataset_kwargs())
        ds.attrs.update(hdf5.encode_attrs(arr.attrs.asdict()))
        dst[n] = ds
    records = [n for n in src if store.is_record(n, src[n].shape)]
    images = [n for n in src if n not in records]
    for n in records:  # small: their own (long) chunks
        for s, e in store.iter_chunk_ranges(src[n].shape[0], int(src[n].chunks[0])):
            dst[n][s:e] = store.read_frames(src[n], s, e)
    t = int(group["stamp_s"].shape[0])
    _write_images(src, dst, images, t, cfg, task.threads, progress)
    return t


def _block_frames(src: dict, images: list[str], t: int, chunk_frames: int) -> int:
    """Frames per streamed block: the store's chunk length (rgb's, else the longest), rounded up to
    whole HDF5 chunks."""
    zc = int(src["rgb"].chunks[0]) if "rgb" in src else max([int(src[n].chunks[0]) for n in images] or [t])
    return max(1, -(-zc // chunk_frames) * chunk_frames)


def _write_images(src: dict, dst: dict, images: list[str], t: int, cfg: ExportConfig, threads: int,
                  progress: Callable[[int], None] | None) -> None:
    """Stream the image arrays block by block. Chunks of filters :func:`hdf5.encode_chunk` knows
    are compressed on ``threads`` threads while the next block is read, and written in order with
    ``write_direct_chunk`` (each chunk on its own: the bytes do not depend on the thread count);
    others (lzf) go through h5py's pipeline. Memory: two blocks of each array."""
    from concurrent.futures import ThreadPoolExecutor

    c = cfg.chunk_frames
    step = _block_frames(src, images, t, c)
    filters = {n: hdf5.filter_for(n, src[n].dtype, cfg.filter_override) for n in images}

    def read(s: int, e: int) -> dict[str, np.ndarray]:
        return {n: store.read_frames(src[n], s, e) for n in images if src[n].shape[0] > s}

    def submit(pool, s: int, block: dict[str, np.ndarray]) -> list:
        jobs = []
        for n, data in block.items():
            if not hdf5.can_encode(filters[n]):
                jobs.append((n, s, None, data))
                continue
            cn = int(dst[n].chunks[0])  # c, or T when shorter
            for j in range(0, len(data), cn):
                chunk = data[j:j + cn]
                if len(chunk) < cn:  # the last chunk is stored whole: pad it (readers ignore the rest)
                    chunk = np.concatenate([chunk, np.zeros((cn - len(chunk),) + chunk.shape[1:], chunk.dtype)])
                jobs.append((n, s + j, pool.submit(hdf5.encode_chunk, chunk, filters[n]), None))
        return jobs

    def write(jobs: list) -> None:
        for n, start, fut, data in jobs:
            if fut is None:
                dst[n][start:start + len(data)] = data
            else:
                dst[n].id.write_direct_chunk((start,) + (0,) * (dst[n].ndim - 1), fut.result())

    ranges = list(store.iter_chunk_ranges(t, step))
    with ThreadPoolExecutor(max_workers=max(1, threads), thread_name_prefix="export-encode") as pool:
        pending: tuple[list, int] | None = None
        for s, e in ranges:
            jobs = submit(pool, s, read(s, e))  # compressing while the previous block is written
            if pending is not None:
                write(pending[0])
                if progress is not None:
                    progress(pending[1])
            pending = (jobs, e - s)
        if pending is not None:
            write(pending[0])
            if progress is not None:
                progress(pending[1])


def export_trajectory(task: ExportTask, progress: Callable[[int], None] | None = None) -> Outcome:
    """Write one trajectory into the HDF5 file (a task for :func:`vo_data.parallel.run_tasks`)."""
    import h5py

    try:
        group = complete_group(task.store_url, task.key)
        with h5py.File(task.h5_path, "a") as f:
            t = _write_group(f, group, task, progress)
        return Outcome(task.key, DONE, t, built=task.names)
    except UserError as e:
        return Outcome(task.key, FAILED, 0, str(e))


def read_export_record(path: Path) -> dict | None:
    """The ``export`` record of an HDF5 file written by this stage, else None."""
    import h5py

    try:
        if not h5py.is_hdf5(path):
            return None
        with h5py.File(path, "r") as f:
            raw = f.attrs.get(hdf5.EXPORT_ATTR)
    except OSError:
        return None
    try:
        return json.loads(raw) if isinstance(raw, str) else None
    except ValueError:
        return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale_temporaries(out: Path) -> None:
    """Delete temporary files an export killed before its rename left next to ``out``."""
    prefix, suffix = f".{out.stem}.", f".tmp{out.suffix}"  # vo_data.atomic's temporary names
    for p in out.parent.glob(f"{prefix}*{suffix}"):
        pid = p.name[len(prefix):-len(suffix)]
        if pid.isdigit() and not _pid_alive(int(pid)):
            p.unlink(missing_ok=True)


def export(store_url: str | Path, out_path: str | Path, config: ExportConfig = ExportConfig(), *,
           trajectories: list[str] | None = None, overwrite: bool = False, threads: int = 0,
           show_progress: bool = True) -> StageReport:
    """Export complete trajectories of the store at ``store_url`` to the HDF5 file ``out_path``.

    Args:
        trajectories: keys to export (default: every complete trajectory).
        overwrite: replace an existing OUT that is not this very export.
        threads: compression threads (0: one per core this process may use). The file's bytes do
            not depend on it.
    Returns the per-trajectory outcomes (all ``skipped`` when OUT already holds this export).
    Raises:
        UserError: not a store, no (or an incomplete, or a missing) trajectory, a requested array
            missing, OUT unusable; all checked before anything is written.
    """
    if threads < 0:
        raise UserError(f"--threads {threads}: expected 0 (one per core) or more")
    threads = threads or len(os.sched_getaffinity(0))
    url = resolve_url(str(store_url), 1, None)
    out = Path(out_path)
    root = store.open_store(url)
    if trajectories:
        keys = list(dict.fromkeys(trajectories))
    else:
        keys = store.list_trajectories(root)
        if not keys:
            raise UserError(f"{store_url}: no complete trajectory; expected a store written by "
                            "`vo-data convert`")
    groups = {k: complete_group(url, k) for k in keys}
    names = {k: select_arrays(g, config.arrays, f"{store_url}/{k}") for k, g in groups.items()}
    record = json.loads(json.dumps({  # compared with the record read back from OUT
        "source_store": url, "config": stage_config(config), "version": __version__,
        "trajectories": {k: {"stages": g.attrs.get("stages", []),
                             "arrays": {n: g[n].attrs.asdict() for n in names[k]}}
                         for k, g in groups.items()},
    }))
    frames = {k: int(g["stamp_s"].shape[0]) for k, g in groups.items()}
    if out.is_dir():
        raise UserError(f"{out}: is a folder; expected the path of an HDF5 file to write")
    if out.exists():
        if read_export_record(out) == record:
            return StageReport(DONE, [Outcome(k, SKIPPED, frames[k]) for k in keys])
        if not overwrite:
            raise UserError(f"{out}: exists and is not this export (another store, other trajectories "
                            "or options, or not an export); expected a new path, or --overwrite to replace it")
    _remove_stale_temporaries(out)
    try:
        report = _write_file(out, root, record, keys, names, frames, url, config, threads, show_progress)
    except _Failed as failed:  # the temporary file is gone, OUT untouched
        return failed.report
    return report


class _Failed(Exception):
    """A trajectory failed: abandon the file (raised inside atomic_path, so nothing is renamed)."""

    def __init__(self, report: StageReport) -> None:
        super().__init__("export failed")
        self.report = report


def _write_file(out: Path, root, record: dict, keys: list[str], names: dict, frames: dict, url: str,
                config: ExportConfig, threads: int, show_progress: bool) -> StageReport:
    import h5py

    with atomic_path(out) as tmp:
        with h5py.File(tmp, "w") as f:
            root_attrs = {k: v for k, v in root.attrs.asdict().items()
                          if k not in ("format", "schema_version", "producer")}
            f.attrs.update(hdf5.encode_attrs(root_attrs))
            f.attrs.update({"format": store.STORE_FORMAT, "schema_version": store.SCHEMA_VERSION,
                            "producer": store.PRODUCER, hdf5.EXPORT_ATTR: json.dumps(record)})
        tasks = [ExportTask(k, url, str(tmp), tuple(names[k]), config, threads) for k in keys]
        report = run_stage(export_trajectory, tasks, [frames[k] for k in keys], stage=STAGE, done=DONE,
                           store_url=None, show_progress=show_progress)
        if report.failures:
            raise _Failed(report)
    return report

