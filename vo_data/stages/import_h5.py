"""Import: an HDF5 file in the layout of :mod:`vo_data.hdf5` -> a store (`vo-data convert FILE.h5 STORE`).

Reads what `vo-data export` writes, and any file written by other code in that layout (plain h5py
will do: docs/hdf5.md). Per trajectory group (one task, through the shared runner, in parallel
over trajectories like convert):

1. Check the layout before writing anything: the trajectory attrs of the store contract, every
   base array present with its dtype and shape, T (from ``stamp_s``) the same for every array, the
   known added arrays (``valid``, ``source_index``, ``images/<regime>``, ``embed/<id>/<regime>``)
   with their dtype and shape. Any problem is one :class:`UserError` line naming file, group and
   array.
2. ``begin_trajectory`` (incomplete), stream every dataset block by block (``chunk_frames``
   frames) into the store's arrays: memory holds one block whatever T is.
3. Check the values as ``vo-data validate`` does (finite, rigid poses, increasing stamps, mask
   codes, K) on what was written; only then record the stage and mark the group complete.

The store's arrays equal the file's datasets element for element, and its attrs equal the file's
(decoded) attrs plus this stage in ``stages``; so store -> export -> import gives back every array
unchanged. Resumable and idempotent like convert: complete groups imported with the same config are
skipped, unfinished ones re-created.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from vo_data import __version__, hdf5, store
from vo_data.config import check_range, config_to_dict
from vo_data.errors import UserError
from vo_data.regimes import IMAGES_GROUP, Regime
from vo_data.stages.runner import (FAILED, SKIPPED, Outcome, StageReport, finished_frames, resolve_url,
                                   run_stage)
from vo_data.stages.upsample import STAGE as UPSAMPLE_STAGE

STAGE = "import_h5"
DONE = "imported"


@dataclass(frozen=True)
class ImportConfig:
    """What determines an imported trajectory's bytes (recorded in its ``stages`` attr).

    Attributes:
        chunk_frames: frames per chunk of the store's image arrays (and per streamed block).
    """

    chunk_frames: int = store.DEFAULT_CHUNK_FRAMES

    def __post_init__(self) -> None:
        check_range("chunk_frames", self.chunk_frames, 1, 4096)


def stage_config(config: ImportConfig) -> dict:
    """The JSON config recorded in the ``stages`` attr."""
    return config_to_dict(config)


@dataclass(frozen=True)
class ImportTask:
    """One HDF5 trajectory group to import (picklable: travels to dask workers)."""

    key: str
    h5_path: str
    store_url: str
    config: ImportConfig


def _added_spec(name: str, t: int, h: int, w: int) -> tuple[tuple[int, ...] | None, np.dtype | None]:
    """Expected (shape, dtype) of an added array the contract knows; (None, None) for others
    (only T is checked). An ``embed`` shape is (T, D) for any D: its shape is None there."""
    parts = name.split("/")
    if name == "valid":
        return (t, h, w), np.dtype(bool)
    if name == "source_index":
        return (t,), np.dtype(np.float64)
    if parts[0] == IMAGES_GROUP:
        return (t, h, w), np.dtype(np.uint8)
    if parts[0] == "embed":
        return None, np.dtype(np.float32)
    return None, None


def _same_dtype(got: np.dtype, expected: np.dtype) -> bool:
    """Equal up to byte order (a big-endian float32 holds the same values)."""
    return got == expected or (got.kind == expected.kind and got.itemsize == expected.itemsize
                               and got.newbyteorder("=") == expected.newbyteorder("="))


def check_layout(src, attrs: dict[str, Any], where: str) -> tuple[int, int, int, dict[str, Any]]:
    """Check an HDF5 trajectory group against the store contract; return (T, H, W, datasets).

    Raises:
        UserError: a missing attr or array, a wrong dtype or shape, or arrays of different T.
    """
    missing = [a for a in store.TRAJECTORY_ATTRS if a not in attrs]
    if missing:
        raise UserError(f"{where}: attrs lack {missing}; expected the trajectory attrs "
                        f"{list(store.TRAJECTORY_ATTRS)} (docs/hdf5.md)")
    h, w = attrs["height"], attrs["width"]
    if not (isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0):
        raise UserError(f"{where}: width/height attrs are {w!r}/{h!r}; expected positive integers")
    data = dict(hdf5.datasets(src))
    if "stamp_s" not in data:
        raise UserError(f"{where}/stamp_s: missing; expected (T,) float64 stamps in seconds")
    t = int(data["stamp_s"].shape[0]) if data["stamp_s"].ndim == 1 else -1
    if t < 2:
        raise UserError(f"{where}/stamp_s: shape {data['stamp_s'].shape}; expected (T,) with T >= 2")
    for name, (shape, dtype) in store.base_arrays(t, h, w).items():
        ds = data.get(name)
        if ds is None:
            raise UserError(f"{where}/{name}: missing; expected {shape} {dtype}")
        if not _same_dtype(ds.dtype, dtype):
            raise UserError(f"{where}/{name}: dtype {ds.dtype}; expected {dtype}")
        if tuple(ds.shape) != shape:
            if ds.shape[1:] == shape[1:]:
                raise UserError(f"{where}/{name}: {ds.shape[0]} frames, but stamp_s has T = {t}; "
                                f"expected {shape[0]} ({shape} {dtype})")
            raise UserError(f"{where}/{name}: shape {tuple(ds.shape)}; expected {shape} {dtype} "
                            f"(width/height attrs {w}x{h})")
    for name, ds in data.items():
        if name in store.base_arrays(0, 1, 1):
            continue
        shape, dtype = _added_spec(name, t, h, w)
        if ds.ndim == 0 or ds.shape[0] != t:
            raise UserError(f"{where}/{name}: {ds.shape[0] if ds.ndim else 0} frames, but stamp_s "
                            f"has T = {t}; expected every added array to have T frames")
        if name.startswith(IMAGES_GROUP + "/"):
            regime = name.split("/", 1)[1]
            if regime not in {r.value for r in Regime}:
                raise UserError(f"{where}/{name}: unknown regime {regime!r}; expected one of "
                                f"{[r.value for r in Regime]}")
        if dtype is not None and not _same_dtype(ds.dtype, dtype):
            raise UserError(f"{where}/{name}: dtype {ds.dtype}; expected {dtype}")
        if shape is not None and tuple(ds.shape) != shape:
            raise UserError(f"{where}/{name}: shape {tuple(ds.shape)}; expected {shape}")
        if name.startswith("embed/") and ds.ndim != 2:
            raise UserError(f"{where}/{name}: shape {tuple(ds.shape)}; expected (T, D) embeddings")
    return t, h, w, data


def _copy(root, task: ImportTask, attrs: dict, t: int, h: int, w: int, data: dict,
          progress: Callable[[int], None] | None) -> int:
    from vo_data.report import validate_trajectory

    cfg = task.config
    where = f"{task.h5_path}/{task.key}"
    arr_attrs = {n: hdf5.decode_attrs(ds.attrs, f"{where}/{n}") for n, ds in data.items()}
    # arrays with their own completion marker were added by a later stage (add_array); the others
    # are created with the group and follow its marker, as in the source store
    added = [n for n in data if hdf5.COMPLETE in arr_attrs[n]]
    with_group = {n: (tuple(ds.shape), ds.dtype.newbyteorder("=")) for n, ds in data.items() if n not in added}
    # a re-rendered trajectory gets the codecs `vo-data upsample` gives it (uncompressed flow)
    rerendered = any(isinstance(s, dict) and s.get("name") == UPSAMPLE_STAGE for s in attrs.get("stages", []))
    group = store.begin_trajectory(root, task.key, attrs, with_group, cfg.chunk_frames,
                                   {n: arr_attrs[n] for n in with_group},
                                   codecs=store.RERENDERED_CODECS if rerendered else None)
    out = {n: group[n] for n in with_group}
    for n in added:
        extra = {k: v for k, v in arr_attrs[n].items() if k != hdf5.COMPLETE}
        out[n] = store.add_array(group, n, tuple(data[n].shape), data[n].dtype.newbyteorder("="),
                                 attrs=extra, chunk_frames=cfg.chunk_frames)

    def copy_block(n: str, s: int, e: int) -> None:
        store.write_frames(out[n], s, np.asarray(data[n][s:e], dtype=out[n].dtype))

    records = [n for n in data if store.is_record(n, tuple(data[n].shape))]
    images = [n for n in data if n not in records]
    for n in records:
        for s, e in store.iter_chunk_ranges(int(data[n].shape[0]), int(out[n].chunks[0])):
            copy_block(n, s, e)
    for s, e in store.iter_chunk_ranges(t, int(out["rgb"].chunks[0])):
        for n in images:  # one block of each array in memory; flow arrays end one frame early
            stop = min(e, int(data[n].shape[0]))
            if stop > s:
                copy_block(n, s, stop)
        if progress is not None:
            progress(e - s)
    for n in added:
        store.mark_array_complete(out[n])
    faults = validate_trajectory(task.h5_path, task.key, group, expect_complete=False)
    if faults:
        more = f" (and {len(faults) - 1} more fault(s))" if len(faults) > 1 else ""
        raise UserError(faults[0] + more)
    store.append_stage(group, STAGE, stage_config(cfg), __version__)
    store.mark_complete(group)
    return t


def import_trajectory(task: ImportTask, progress: Callable[[int], None] | None = None) -> Outcome:
    """Import one HDF5 trajectory group into the store (a task for :func:`run_tasks`).

    Returns a failed outcome (with the one-line message) for a UserError instead of raising, so
    the other trajectories of the run carry on.
    """
    try:
        with hdf5.open_file(task.h5_path) as f:
            where = f"{task.h5_path}/{task.key}"
            attrs = {k: v for k, v in hdf5.decode_attrs(f[task.key].attrs, where).items()
                     if k != hdf5.COMPLETE}
            if not isinstance(attrs.get("stages", []), list):
                raise UserError(f"{where}: attr stages is {attrs['stages']!r}; expected a list of "
                                "{name, config, version} records (or none)")
            t, h, w, data = check_layout(f[task.key], attrs, where)
            root = store.open_store(task.store_url, "r+")
            done = finished_frames(root, task.key, STAGE, stage_config(task.config),
                                   f"{task.store_url}/{task.key}", DONE, "use a new store to import differently")
            if done is not None:
                return Outcome(task.key, SKIPPED, done)
            return Outcome(task.key, DONE, _copy(root, task, attrs, t, h, w, data, progress))
    except UserError as e:
        return Outcome(task.key, FAILED, 0, str(e))


def _check_root(f, path: str) -> None:
    fmt = hdf5.decode_attrs({k: f.attrs[k] for k in ("format", "schema_version") if k in f.attrs}, path)
    if "format" in fmt and fmt["format"] != store.STORE_FORMAT:
        raise UserError(f"{path}: format attr is {fmt['format']!r}; expected {store.STORE_FORMAT!r} "
                        "(or none, for a file written by other code in the layout of docs/hdf5.md)")
    if "schema_version" in fmt and fmt["schema_version"] != store.SCHEMA_VERSION:
        raise UserError(f"{path}: schema_version {fmt['schema_version']!r}; expected "
                        f"{store.SCHEMA_VERSION} ({store.PRODUCER})")


def import_h5(h5_path: str | Path, store_url: str | Path, config: ImportConfig = ImportConfig(), *,
              workers: int = 1, scheduler: str | None = None, show_progress: bool = True) -> StageReport:
    """Import every trajectory group of the HDF5 file ``h5_path`` into the store at ``store_url``.

    Returns the per-trajectory outcomes; the caller reports failures (the CLI prints one line each
    and exits 2).
    Raises:
        UserError: not an HDF5 file, another format or schema, no trajectory group, or the store
            is not usable.
    """
    path = str(Path(h5_path).resolve())
    url = resolve_url(str(store_url), workers, scheduler)
    with hdf5.open_file(path) as f:
        _check_root(f, path)
        keys = hdf5.trajectory_keys(f)
        if not keys:
            raise UserError(f"{path}: no <env>/<difficulty>/<traj> group; expected trajectory groups "
                            "as `vo-data export` writes them (docs/hdf5.md)")
        totals = []
        for k in keys:
            st = f[k].get("stamp_s")
            totals.append(int(st.shape[0]) if st is not None and st.ndim == 1 else 0)
    with store.writer_lock(url):  # one writer per store, held until the last write
        root = store.create_store(url)  # also drops stale consolidated metadata before any worker writes
        store.require_parents(root, keys)
        tasks = [ImportTask(k, path, url, config) for k in keys]
        return run_stage(import_trajectory, tasks, totals, stage=STAGE, done=DONE, store_url=url,
                         workers=workers, scheduler=scheduler, show_progress=show_progress)
