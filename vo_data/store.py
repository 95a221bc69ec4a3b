"""The Zarr v3 store contract: the one module in vo-adapt that writes Zarr.

Every stage (convert, upsample, augment, embeddings) writes through these functions and every
reader (loader, info, validate) relies on the layout and the completion markers they maintain.

Layout (you may add groups, arrays and attrs; never rename)::

    STORE/                      zarr v3 group; attrs: format "vo-adapt", schema_version (int),
                                producer ("vo-adapt <version>")
      <env>/<difficulty>/<traj>/   e.g. Fixture/Data_easy/P000; attrs:
            rate_hz, width, height, K (3x3 nested list, pixels), camera, world_frame "ned",
            camera_axes "opencv" (x right, y down, z forward), source (where it came from),
            stages [{name, config, version}, ...] (every stage that wrote into the group, in order),
            complete (true only once every base array of the group is written)
        rgb           (T,H,W,3)   uint8     RGB order
        depth_m       (T,H,W)     float32   z-depth, metres
        flow_px       (T-1,H,W,2) float32   forward flow i -> i+1 at frame i's pixels (u, v), pixels
        flow_mask     (T-1,H,W)   uint8     TartanAir codes: 0 valid, 1/10 occluded, 100 out of view
        T_world_cam   (T,4,4)     float64   camera-to-world, OpenCV camera axes, NED world
        stamp_s       (T,)        float64   seconds, strictly increasing
        ...                                 later stages add arrays with :func:`add_array`, e.g.
                                            valid, source_index, images/<regime>, embed/<id>/<regime>;
                                            each carries its own ``complete`` attr

Rules the functions enforce:

- Arrays are chunked along time only, whole frames per chunk (``chunk_frames`` for per-frame
  images; a long chunk for small per-frame records like poses and stamps), and compressed with the
  named codecs of :data:`CODECS`, chosen by measurement (README, "Compression (measured)").
- A trajectory group is created (or re-created, dropping whatever an interrupted run left) by
  :func:`begin_trajectory` with ``complete = false``; :func:`mark_complete` is the last write.
  An added array likewise starts with ``complete = false`` until :func:`mark_array_complete`.
  Readers use only complete groups (:func:`list_trajectories`) and complete arrays.
- Data goes in with :func:`write_frames` in whole chunks, so a rerun writes the same bytes to the
  same keys and concurrent writers never share a chunk.
- Consolidated metadata (:func:`consolidate`) is a read-side cache: opening a store for writing
  drops it first, so a store that carries it is never stale; readers use it when present.

STORE is a local path or any URL zarr accepts (fsspec: ``s3://``, ``gs://``, ``memory://`` ...).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import zarr
import zarr.codecs as zc
import zarr.errors

from vo_data import __version__
from vo_data.errors import UserError

SCHEMA_VERSION = 1
STORE_FORMAT = "vo-adapt"
PRODUCER = f"vo-adapt {__version__}"

# The attrs every trajectory group carries (besides ``stages`` and ``complete``).
TRAJECTORY_ATTRS = ("rate_hz", "width", "height", "K", "camera", "world_frame", "camera_axes", "source")
WORLD_FRAME = "ned"
CAMERA_AXES = "opencv"

# Per-frame records (not images) get long time chunks: 1-D/2-D arrays such as stamps and
# embeddings, and these named ones.
RECORD_ARRAYS = frozenset({"T_world_cam"})
RECORD_CHUNK_FRAMES = 4096
DEFAULT_CHUNK_FRAMES = 8


def _blosc(cname: str, clevel: int, shuffle: str) -> zc.BloscCodec:
    return zc.BloscCodec(cname=cname, clevel=clevel, shuffle=shuffle)


# Named compressors per array, chosen by measurement on 640 px fixture scenes (README,
# "Compression (measured)"; `benchmarks/bench_convert.py --codecs`): the best ratio whose encode
# stays cheap next to PNG decoding (ingest must cost at most 1.5x the decode). Keys are array
# names, or the first path element of nested arrays ("images", "embed"); others fall back by dtype.
CODECS: dict[str, tuple[Any, ...]] = {
    "rgb": (zc.ZstdCodec(level=1),),  # 1.7x at ~460 MB/s; zstd-3 gains 15% at half the speed
    "depth_m": (_blosc("lz4", 5, "shuffle"),),  # 2.2x at ~1.4 GB/s; zstd variants 2.4x at 1/5
    "flow_px": (_blosc("lz4", 5, "bitshuffle"),),  # 5.0x at ~1.1 GB/s; zstd-1-bitshuffle 6.3x at 1/3
    "flow_mask": (zc.ZstdCodec(level=3),),  # mostly 0: ~500x at GB/s
    "T_world_cam": (zc.ZstdCodec(level=3),),
    "stamp_s": (zc.ZstdCodec(level=3),),
    "images": (zc.ZstdCodec(level=1),),  # 8-bit frames like rgb
    "embed": (_blosc("lz4", 5, "shuffle"),),
}
_FALLBACK_INT = (zc.ZstdCodec(level=3),)
_FALLBACK_FLOAT = (_blosc("lz4", 5, "shuffle"),)


def single_threaded_codecs() -> None:
    """Let Blosc compress on the calling thread only (process-wide; idempotent).

    The stages run in parallel over trajectories (one process each) and overlap compression with
    compute in a writer thread; Blosc's own helper threads then only add synchronisation: on two
    busy cores they doubled the CPU time of writing a 640 px flow chunk (9.0 -> 4.2 ms per frame
    with one thread; all arrays of an upsampled frame 15.9 -> 9.2 ms). Output bytes do not depend
    on Blosc's thread count.
    """
    import numcodecs.blosc

    numcodecs.blosc.set_nthreads(1)


def base_arrays(frames: int, height: int, width: int) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """The contract's base arrays of a trajectory with T = ``frames``: name -> (shape, dtype)."""
    t, h, w = int(frames), int(height), int(width)
    return {
        "rgb": ((t, h, w, 3), np.dtype(np.uint8)),
        "depth_m": ((t, h, w), np.dtype(np.float32)),
        "flow_px": ((max(t - 1, 0), h, w, 2), np.dtype(np.float32)),
        "flow_mask": ((max(t - 1, 0), h, w), np.dtype(np.uint8)),
        "T_world_cam": ((t, 4, 4), np.dtype(np.float64)),
        "stamp_s": ((t,), np.dtype(np.float64)),
    }


def codecs_for(name: str, dtype: np.dtype) -> tuple[Any, ...]:
    """The compressors an array called ``name`` (maybe nested, ``images/blur``) gets."""
    head = name.split("/")[0]
    if name in CODECS:
        return CODECS[name]
    if head in CODECS:
        return CODECS[head]
    return _FALLBACK_FLOAT if np.dtype(dtype).kind == "f" else _FALLBACK_INT


def time_chunk(name: str, shape: tuple[int, ...], chunk_frames: int) -> int:
    """Frames per chunk along time: ``chunk_frames`` for images (T,H,W[,C]), a long chunk for
    per-frame records ((T,), (T,D), :data:`RECORD_ARRAYS`); clipped to T, never 0."""
    record = len(shape) <= 2 or name in RECORD_ARRAYS
    n = max(chunk_frames, RECORD_CHUNK_FRAMES) if record else chunk_frames
    return max(1, min(n, shape[0]))


# ----------------------------------------------------------------------------- opening
def _open_group(url: str, mode: str, use_consolidated: bool | None) -> zarr.Group:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zarr warns that consolidated metadata is not in the v3 spec
        return zarr.open_group(url, mode=mode, use_consolidated=use_consolidated)


def _check_schema(root: zarr.Group, url: str) -> None:
    attrs = root.attrs.asdict()
    if attrs.get("format") != STORE_FORMAT or "schema_version" not in attrs:
        raise UserError(f"{url}: a zarr group but not a vo-adapt store (no format/schema_version attrs); "
                        f"expected a store written by `vo-data convert` (schema_version {SCHEMA_VERSION})")
    version = attrs["schema_version"]
    if version != SCHEMA_VERSION:
        raise UserError(f"{url}: store has schema_version {version!r} (producer "
                        f"{attrs.get('producer', '?')!r}); expected schema_version {SCHEMA_VERSION} "
                        f"({PRODUCER}); convert the raw data again with this version")


def _local_path(url: str) -> Path | None:
    """The filesystem path of a local store (plain path or file:// URL), else None."""
    if url.startswith("file://"):
        return Path(url[len("file://"):])
    return None if "://" in url else Path(url)


def _read_root(url: str, consolidated: bool | None = None) -> zarr.Group:
    try:
        return _open_group(url, "r", consolidated)
    except (FileNotFoundError, zarr.errors.NodeNotFoundError, zarr.errors.ContainsArrayError):
        # zarr's "no group here" errors subclass FileNotFoundError: tell the two cases apart
        local = _local_path(url)
        if local is not None and not local.exists():
            raise UserError(f"{url}: store not found; expected a vo-adapt zarr store") from None
        raise UserError(f"{url}: not a zarr group; expected a vo-adapt store written by "
                        "`vo-data convert`") from None


def open_store(url: str | Path, mode: str = "r", consolidated: bool | None = None) -> zarr.Group:
    """Open an existing store and check its schema.

    Args:
        url: local path or zarr/fsspec URL.
        mode: ``"r"`` to read (uses consolidated metadata when present) or ``"r+"`` to write
            (drops consolidated metadata first so it can never go stale).
        consolidated: for ``"r"``: None uses consolidated metadata when present, False reads
            every node's own metadata (what validation wants), True requires it.
    Raises:
        UserError: no store there, not a vo-adapt store, or another schema_version.
    """
    url = str(url)
    if mode not in ("r", "r+"):
        raise ValueError(f"mode must be 'r' or 'r+', got {mode!r}")
    root = _read_root(url, consolidated if mode == "r" else None)
    _check_schema(root, url)
    if mode == "r":
        return root
    consolidated = root.metadata.consolidated_metadata is not None
    root = _open_group(url, "r+", False)
    if consolidated:
        root.update_attributes({})  # rewrites the root zarr.json without the consolidated cache
    return root


def create_store(url: str | Path) -> zarr.Group:
    """Create a new, empty store, or reopen an existing vo-adapt store for writing (resume).

    Raises:
        UserError: ``url`` holds something that is not a vo-adapt store (another zarr group,
            a file, a non-empty folder) or a store of another schema_version.
    """
    url = str(url)
    try:
        existing = _open_group(url, "r", None)
    except (FileNotFoundError, zarr.errors.NodeNotFoundError, zarr.errors.ContainsArrayError):
        existing = None
        local = _local_path(url)
        if local is not None and local.is_file():
            raise UserError(f"{url}: is a file; expected a folder for a new zarr store") from None
        if local is not None and local.is_dir() and any(local.iterdir()):
            raise UserError(f"{url}: folder exists, is not empty and is not a zarr store; expected "
                            "a new path or an existing vo-adapt store") from None
    if existing is not None:
        _check_schema(existing, url)
        return open_store(url, "r+")
    try:
        root = _open_group(url, "w-", None)  # never "w": it would delete whatever is there
    except FileExistsError:
        raise UserError(f"{url}: holds data but no zarr group; expected a new location or an existing "
                        "vo-adapt store") from None
    root.update_attributes({"format": STORE_FORMAT, "schema_version": SCHEMA_VERSION, "producer": PRODUCER})
    return root


def consolidate(url: str | Path) -> None:
    """Write consolidated metadata (one read opens the whole store). Call after the last write."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        zarr.consolidate_metadata(str(url))


# ----------------------------------------------------------------------------- trajectories
def _split_key(key: str) -> tuple[str, str]:
    parts = key.split("/")
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"trajectory key must be 'env/difficulty/name', got {key!r}")
    return "/".join(parts[:2]), parts[2]


def list_trajectories(root: zarr.Group, complete_only: bool = True) -> list[str]:
    """Keys ``env/difficulty/name`` of the store's trajectory groups, sorted.

    A trajectory group is a group at depth 3 carrying a ``complete`` attr; with ``complete_only``
    only those whose ``complete`` is true.
    """
    keys = []
    for env_name, env in root.groups():
        for diff_name, diff in env.groups():
            for name, g in diff.groups():
                if "complete" in g.attrs and (not complete_only or is_complete(g)):
                    keys.append(f"{env_name}/{diff_name}/{name}")
    return sorted(keys)


def has_trajectory(root: zarr.Group, key: str) -> bool:
    """True when the store has a group at ``key`` (complete or not)."""
    try:
        node = root[key]
    except KeyError:
        return False
    return isinstance(node, zarr.Group)


def trajectory_group(root: zarr.Group, key: str) -> zarr.Group:
    """The trajectory group at ``key``; UserError naming the store when there is none."""
    try:
        node = root[key]
    except KeyError:
        node = None
    if not isinstance(node, zarr.Group) or "complete" not in node.attrs:
        have = list_trajectories(root, complete_only=False)
        shown = ", ".join(have[:5]) + (" ..." if len(have) > 5 else "")
        raise UserError(f"{root.store}: no trajectory {key!r}; expected one of [{shown}]")
    return node


def is_complete(group: zarr.Group) -> bool:
    """True once :func:`mark_complete` ran on the trajectory group."""
    return group.attrs.get("complete") is True


def mark_complete(group: zarr.Group) -> None:
    """Declare every base array of the trajectory group written. Call as the very last write."""
    group.update_attributes({"complete": True})


def _json_clean(value: Any) -> Any:
    """A JSON-native copy (tuples -> lists, numpy scalars -> Python), so attrs round-trip exactly."""
    return json.loads(json.dumps(value, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def _create_array(group: zarr.Group, name: str, shape: tuple[int, ...], dtype: Any, chunk_frames: int,
                  attrs: Mapping[str, Any] | None = None) -> zarr.Array:
    dtype = np.dtype(dtype)
    shape = tuple(int(s) for s in shape)
    parent = group
    *heads, leaf = name.split("/")
    for h in heads:
        parent = parent.require_group(h)
    chunks = (time_chunk(name, shape, chunk_frames),) + shape[1:]
    return parent.create_array(
        leaf, shape=shape, dtype=dtype, chunks=chunks, compressors=codecs_for(name, dtype),
        fill_value=0, attributes=_json_clean(dict(attrs or {})), overwrite=True,
    )


def require_parents(root: zarr.Group, keys: Iterable[str]) -> None:
    """Create the ``env/difficulty`` groups of ``keys`` up front, so parallel writers of sibling
    trajectories never race to create the same parent."""
    for parent in sorted({_split_key(k)[0] for k in keys}):
        root.require_group(parent)


def begin_trajectory(
    root: zarr.Group,
    key: str,
    attrs: Mapping[str, Any],
    arrays: Mapping[str, tuple[tuple[int, ...], Any]],
    chunk_frames: int = DEFAULT_CHUNK_FRAMES,
) -> zarr.Group:
    """Create (or re-create, dropping an interrupted run's leftovers) an incomplete trajectory group.

    Args:
        root: store opened for writing.
        key: ``env/difficulty/name``.
        attrs: the :data:`TRAJECTORY_ATTRS` (plus any extra); ``complete`` is set to false and
            ``stages`` defaults to [].
        arrays: name -> (shape, dtype) of the arrays to create (usually :func:`base_arrays`).
        chunk_frames: frames per chunk of per-frame images.
    Raises:
        ValueError: the group at ``key`` is complete (caller bug: check :func:`is_complete` first),
            or attrs lack a required key.
    """
    missing = [a for a in TRAJECTORY_ATTRS if a not in attrs]
    if missing:
        raise ValueError(f"trajectory attrs lack {missing}")
    if chunk_frames < 1:
        raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames}")
    parent_path, name = _split_key(key)
    if has_trajectory(root, key) and is_complete(root[key]):
        raise ValueError(f"{key}: refusing to re-create a complete trajectory group")
    parent = root.require_group(parent_path)
    full = {**_json_clean(dict(attrs)), "complete": False}
    full.setdefault("stages", [])
    group = parent.create_group(name, overwrite=True, attributes=full)
    for array_name, (shape, dtype) in arrays.items():
        _create_array(group, array_name, shape, dtype, chunk_frames)
    return group


def append_stage(group: zarr.Group, name: str, config: Mapping[str, Any], version: str = __version__) -> None:
    """Record that stage ``name`` (with its ``config`` and code ``version``) wrote into ``group``."""
    stages = list(group.attrs.get("stages", []))
    stages.append({"name": name, "config": _json_clean(dict(config)), "version": version})
    group.update_attributes({"stages": stages})


def stage_record(group: zarr.Group, name: str) -> dict[str, Any] | None:
    """The last ``stages`` entry called ``name``, or None."""
    for s in reversed(group.attrs.get("stages", [])):
        if s.get("name") == name:
            return s
    return None


# ----------------------------------------------------------------------------- arrays
def add_array(group: zarr.Group, name: str, shape: tuple[int, ...], dtype: Any,
              attrs: Mapping[str, Any] | None = None, chunk_frames: int = DEFAULT_CHUNK_FRAMES) -> zarr.Array:
    """Add (or re-create) an array written by a later stage, with ``complete = false``.

    ``name`` may be nested (``images/blur``, ``embed/<id>/nominal``); intermediate groups are
    created. An existing array of that name is replaced, chunks and all.
    """
    return _create_array(group, name, shape, dtype, chunk_frames, {**dict(attrs or {}), "complete": False})


def mark_array_complete(array: zarr.Array) -> None:
    """Declare an added array fully written (its last write)."""
    array.update_attributes({"complete": True})


def is_array_complete(group: zarr.Group, name: str) -> bool:
    """True when ``group`` has array ``name`` and it is complete.

    Base arrays (no ``complete`` attr of their own) follow the trajectory group's marker.
    """
    try:
        arr = group[name]
    except KeyError:
        return False
    if not isinstance(arr, zarr.Array):
        return False
    if "complete" in arr.attrs:
        return arr.attrs["complete"] is True
    return is_complete(group)


def write_frames(arr: zarr.Array, start: int, data: np.ndarray) -> None:
    """Write ``data`` into frames ``start .. start+len(data)`` of ``arr``, whole chunks only.

    ``arr`` is an array of a trajectory group (``group["rgb"]``; fetch it once, each lookup reads
    metadata). ``start`` must sit on a chunk boundary and the block must end on one or at the
    array's end, so every chunk is written whole, by one writer, with the same bytes on a rerun.
    The dtype must match exactly (no silent casts).
    """
    name = arr.path
    data = np.asarray(data)
    if data.dtype != arr.dtype:
        raise TypeError(f"{name}: got {data.dtype}, array is {arr.dtype}")
    if data.shape[1:] != arr.shape[1:]:
        raise ValueError(f"{name}: frame shape {data.shape[1:]} != array's {arr.shape[1:]}")
    stop = start + data.shape[0]
    n, c = arr.shape[0], arr.chunks[0]
    if start < 0 or stop > n:
        raise ValueError(f"{name}: frames {start}..{stop} outside 0..{n}")
    if start % c or (stop % c and stop != n):
        raise ValueError(f"{name}: frames {start}..{stop} do not cover whole chunks of {c} frames")
    if data.shape[0]:
        # every chunk is stored, even an all-zero one (the runtime config is not persisted, so
        # it is set here, on each write): a missing chunk then always means damage, and zarr skips
        # a full pass over each chunk comparing it to the fill value
        arr.with_config({"write_empty_chunks": True})[start:stop] = data


def iter_chunk_ranges(frames: int, chunk_frames: int) -> Iterable[tuple[int, int]]:
    """(start, stop) of consecutive blocks of ``chunk_frames`` frames covering 0..frames."""
    for s in range(0, frames, chunk_frames):
        yield s, min(s + chunk_frames, frames)
