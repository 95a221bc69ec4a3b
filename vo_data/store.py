"""The Zarr v3 store contract: the one module in vo-adapt that writes Zarr.

Every stage (convert, upsample, augment, embeddings) writes through these functions and every
reader (loader, info, validate) relies on the layout and the completion markers they maintain.

The layout (groups, arrays, attrs, flow-mask codes) is written down once, in ``docs/store.md``;
:func:`base_arrays` and :data:`TRAJECTORY_ATTRS` are its base arrays and attrs in code. You may
add groups, arrays and attrs; never rename.

Rules the functions enforce:

- Arrays are chunked along time only, whole frames per chunk (``chunk_frames`` for per-frame
  images; a long chunk for small per-frame records like poses and stamps), and compressed with the
  named codecs of :data:`CODECS`, chosen by measurement (``docs/convert.md``, "Compression").
- A trajectory group is created (or re-created, dropping whatever an interrupted run left) by
  :func:`begin_trajectory` with ``complete = false``; :func:`mark_complete` is the last write.
  An added array likewise starts with ``complete = false`` until :func:`mark_array_complete`.
  Readers use only complete groups (:func:`list_trajectories`) and complete arrays.
- Data goes in with :func:`write_frames` in whole chunks, so a rerun writes the same bytes to the
  same keys and concurrent writers never share a chunk.
- Consolidated metadata (:func:`consolidate`) is a read-side cache: opening a store for writing
  drops it first, so a store that carries it is never stale; readers use it when present.
- Integrity (schema 2): every chunk ends in a crc32c checksum of its compressed bytes (zarr v3's
  ``crc32c`` codec after the compressor, :data:`CHECKSUM`), and every chunk of an array is stored,
  all-zero ones included. Readers go through :class:`ChunkReader` or :func:`read_frames`, which
  turn a missing chunk (never zeros) or one that fails to decode (checksum mismatch, corrupt
  compressed data) into an :class:`IntegrityError`: one line naming the store, the array and the
  chunk. Schema 1 stores (no checksums) still read; a rotten chunk there is caught only where its
  codec fails. ``vo-data validate`` decodes every chunk (docs/store.md).
- One writer per store: the stages hold :func:`writer_lock` (an OS-released ``flock`` on
  ``STORE/.vo-adapt.lock``, :mod:`vo_data.lock`) for the whole run; a second writer is refused
  with one line naming the holder. URL stores (``s3://`` ...) cannot be locked.

STORE is a local path or any URL zarr accepts (fsspec: ``s3://``, ``gs://``, ``memory://`` ...).
"""

from __future__ import annotations

import contextlib
import json
import os
import warnings
from concurrent.futures import Future, Executor
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

import numpy as np
import zarr
import zarr.codecs as zc
import zarr.errors
from zarr.core.sync import sync

from vo_data import __version__, lock
from vo_data.config import json_digest
from vo_data.errors import UserError

#: 2: every chunk carries a crc32c checksum (:data:`CHECKSUM`), and real camera + IMU sequences
#: may be stored (kind "camera_imu", int64 stamp_ns, imu/, gt/). 1: no checksums (still read).
SCHEMA_VERSION = 2
READABLE_SCHEMAS = (1, 2)
#: The checksum codec every array of a schema 2 store ends its codec chain with.
CHECKSUM = zc.Crc32cCodec()
STORE_FORMAT = "vo-adapt"
PRODUCER = f"vo-adapt {__version__}"

# The attrs every trajectory group carries (besides ``stages`` and ``complete``).
TRAJECTORY_ATTRS = ("rate_hz", "width", "height", "K", "camera", "world_frame", "camera_axes", "source")
WORLD_FRAME = "ned"
CAMERA_AXES = "opencv"
#: ``kind`` attr of a real camera + IMU sequence (groups without the attr are rendered ones).
KIND_CAMERA_IMU = "camera_imu"
#: ``world_frame`` of a camera + IMU sequence: the dataset's own ground-truth frame.
DATASET_WORLD_FRAME = "dataset"
#: Camera + IMU extras of the ground truth, each (M,3) float64.
GT_EXTRAS = ("v_world_m_s", "bias_gyro_rad_s", "bias_accel_m_s2")

# Per-frame records (not images) get long time chunks: 1-D/2-D arrays such as stamps and
# embeddings, and these named ones.
RECORD_ARRAYS = frozenset({"T_world_cam", "gt/T_world_body"})
RECORD_CHUNK_FRAMES = 4096
DEFAULT_CHUNK_FRAMES = 8


def _blosc(cname: str, clevel: int, shuffle: str) -> zc.BloscCodec:
    return zc.BloscCodec(cname=cname, clevel=clevel, shuffle=shuffle)


# Named compressors per array, chosen by measurement on 640 px fixture scenes (docs/convert.md,
# "Compression"; `benchmarks/bench_convert.py --codecs`): the best ratio whose encode
# stays cheap next to PNG decoding (ingest must cost at most 1.5x the decode), except ``flow_px``,
# which every training transition decodes once, so its decode speed counts more than its ratio.
# Keys are array names, or the first path element of nested arrays ("images", "embed"); others
# fall back by dtype.
CODECS: dict[str, tuple[Any, ...]] = {
    "rgb": (zc.ZstdCodec(level=1),),  # 1.7x at ~460 MB/s; zstd-3 gains 15% at half the speed
    "depth_m": (_blosc("lz4", 5, "shuffle"),),  # 2.2x at ~1.4 GB/s; zstd variants 2.4x at 1/5
    # byte shuffle: 3.0-3.3x on converted (PNG-quantised) flow, 1.3x on re-rendered 20/40 Hz flow,
    # decoded 2-3x faster than bit shuffle (4.6-5.1x and 1.5x); see docs/convert.md
    "flow_px": (_blosc("lz4", 5, "shuffle"),),
    "flow_mask": (zc.ZstdCodec(level=3),),  # mostly 0: ~500x at GB/s
    "T_world_cam": (zc.ZstdCodec(level=3),),
    "stamp_s": (zc.ZstdCodec(level=3),),
    "images": (zc.ZstdCodec(level=1),),  # 8-bit frames like rgb
    "embed": (_blosc("lz4", 5, "shuffle"),),
}
# Re-rendered stores (`vo-data upsample`) store ``flow_px`` without a compressor: rendered flow is
# full-precision float32, which byte-shuffled lz4 shrinks only 1.3x, while the training env reads a
# flow chunk per 8 transitions. An uncompressed chunk is read by mapping its file and checking its
# crc32c (1.8 ms per 8-frame 640 px chunk, against 6.4 ms to read, check and decode the lz4 one;
# docs/convert.md, "Compression"). Converted (PNG-quantised) flow keeps lz4: it shrinks 3x there.
RERENDERED_CODECS: dict[str, tuple[Any, ...]] = {"flow_px": ()}
_FALLBACK_INT = (zc.ZstdCodec(level=3),)
_FALLBACK_FLOAT = (_blosc("lz4", 5, "shuffle"),)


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


def camera_imu_arrays(frames: int, height: int, width: int, n_imu: int, n_gt: int,
                      gt_extras: Iterable[str] = ()) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """The base arrays of a camera + IMU sequence (kind ``camera_imu``): name -> (shape, dtype)."""
    t, h, w = int(frames), int(height), int(width)
    f8, i8 = np.dtype(np.float64), np.dtype(np.int64)
    out = {
        "images/nominal": ((t, h, w), np.dtype(np.uint8)),
        "stamp_ns": ((t,), i8),
        "stamp_s": ((t,), f8),
        "imu/stamp_ns": ((int(n_imu),), i8),
        "imu/gyro_rad_s": ((int(n_imu), 3), f8),
        "imu/accel_m_s2": ((int(n_imu), 3), f8),
        "gt/stamp_ns": ((int(n_gt),), i8),
        "gt/T_world_body": ((int(n_gt), 4, 4), f8),
    }
    for name in gt_extras:
        if name not in GT_EXTRAS:
            raise ValueError(f"unknown ground-truth extra {name!r}; expected one of {GT_EXTRAS}")
        out[f"gt/{name}"] = ((int(n_gt), 3), f8)
    return out


def is_camera_imu(group: zarr.Group) -> bool:
    """True for a real camera + IMU sequence group."""
    return group.attrs.get("kind") == KIND_CAMERA_IMU


def codecs_for(name: str, dtype: np.dtype,
               overrides: Mapping[str, tuple[Any, ...]] | None = None) -> tuple[Any, ...]:
    """The compressors an array called ``name`` (maybe nested, ``images/blur``) gets, followed by
    the :data:`CHECKSUM` codec (a crc32c of the compressed bytes, checked on every read).
    ``overrides`` (e.g. :data:`RERENDERED_CODECS`) replaces :data:`CODECS` for the names it has."""
    head = name.split("/")[0]
    if overrides and name in overrides:
        chain = overrides[name]
    elif name in CODECS:
        chain = CODECS[name]
    elif head in CODECS:
        chain = CODECS[head]
    else:
        chain = _FALLBACK_FLOAT if np.dtype(dtype).kind == "f" else _FALLBACK_INT
    return tuple(chain) + (CHECKSUM,)


def has_checksum(arr: zarr.Array) -> bool:
    """True when the array's codec chain ends in the crc32c checksum."""
    return any(isinstance(c, zc.Crc32cCodec) for c in arr.compressors)


def is_record(name: str, shape: tuple[int, ...]) -> bool:
    """Whether an array is a per-frame record ((T,), (T,D), :data:`RECORD_ARRAYS`), not images."""
    return len(shape) <= 2 or name in RECORD_ARRAYS


def time_chunk(name: str, shape: tuple[int, ...], chunk_frames: int) -> int:
    """Frames per chunk along time: ``chunk_frames`` for images (T,H,W[,C]), a long chunk for
    per-frame records (:func:`is_record`); clipped to T, never 0."""
    n = max(chunk_frames, RECORD_CHUNK_FRAMES) if is_record(name, shape) else chunk_frames
    return max(1, min(n, shape[0]))


# ----------------------------------------------------------------------------- opening
def _open_group(url: str, mode: str, use_consolidated: bool | None) -> zarr.Group:
    if url.startswith("file://"):  # zarr's LocalStore, like a plain path (fsspec's would not mkdir)
        url = url[len("file://"):]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zarr warns that consolidated metadata is not in the v3 spec
        return zarr.open_group(url, mode=mode, use_consolidated=use_consolidated)


def _check_schema(root: zarr.Group, url: str) -> None:
    attrs = root.attrs.asdict()
    if attrs.get("format") != STORE_FORMAT or "schema_version" not in attrs:
        raise UserError(f"{url}: a zarr group but not a vo-adapt store (no format/schema_version attrs); "
                        f"expected a store written by `vo-data convert` (schema_version {SCHEMA_VERSION})")
    version = attrs["schema_version"]
    if version not in READABLE_SCHEMAS:
        raise UserError(f"{url}: store has schema_version {version!r} (producer "
                        f"{attrs.get('producer', '?')!r}); expected schema_version "
                        f"{' or '.join(map(str, READABLE_SCHEMAS))} ({PRODUCER}); convert the raw data "
                        "again with this version")


def schema_version(root: zarr.Group) -> int:
    """The store's schema_version attr (1: no checksums, 2: crc32c on every chunk)."""
    return int(root.attrs.get("schema_version", 0))


_local_path = lock.local_path
# the lock file inside a store folder is not a zarr node: zarr's listings warn about it otherwise
_LOCK_WARNING = r"Object at \.vo-adapt\.lock is not recognized"
warnings.filterwarnings("ignore", message=_LOCK_WARNING)


def _check_url(url: str) -> None:
    """One line for a URL zarr cannot open: an unknown scheme, or a bad file:// URL."""
    if url.startswith("file://") and not url.startswith("file:///"):
        raise UserError(f"{url}: a file:// URL needs an absolute path (file:///abs/path.zarr); "
                        "expected file:///..., or a plain path")
    if "://" in url and not url.startswith("file://"):
        import fsspec

        scheme = url.split("://", 1)[0]
        if scheme not in fsspec.available_protocols():
            raise UserError(f"{url}: unknown URL scheme {scheme!r}; expected a local path or one of "
                            "file://, memory://, s3://, gs://, ... (an fsspec protocol)")
        try:
            fsspec.get_filesystem_class(scheme)
        except (ImportError, ValueError) as e:
            raise UserError(f"{url}: the {scheme}:// file system is not usable here "
                            f"({' '.join(str(e).split())[:120]}); expected a local path or an "
                            "installed fsspec protocol") from None


@contextlib.contextmanager
def writer_lock(url: str | Path) -> Iterator[lock.Holder]:
    """The exclusive writer lock of the store at ``url`` (see :mod:`vo_data.lock`), held for the
    ``with`` block: every stage that writes a store takes it before its first write. A local
    store's folder is created; URL stores other than file:// are not locked."""
    url = str(url)
    _check_url(url)
    with lock.writer_lock(url, "store") as holder:
        yield holder


def canonical_url(url: str | Path) -> str:
    """A store location every process can open and two spellings of compare equal: local paths
    absolute and resolved, URLs (``scheme://...``) as given."""
    url = str(url)
    return url if "://" in url else str(Path(url).resolve())


def canonical_urls(urls: Iterable[str | Path], what: str = "--data") -> list[str]:
    """:func:`canonical_url` of each store; UserError if one store is given twice."""
    seen: dict[str, str] = {}
    out = []
    for u in urls:
        c = canonical_url(u)
        if c in seen:
            raise UserError(f"{what} {u}: the same store as {seen[c]!r}; expected each store once")
        seen[c] = str(u)
        out.append(c)
    return out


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
    _check_url(url)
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
    _check_url(url)
    local = _local_path(url)
    if local is not None:
        lock.check_output_dir(local, "store", create=False)
    try:
        existing = _open_group(url, "r", None)
    except (FileNotFoundError, zarr.errors.NodeNotFoundError, zarr.errors.ContainsArrayError):
        existing = None
        if local is not None and local.is_file():
            raise UserError(f"{url}: is a file; expected a folder for a new zarr store") from None
        if local is not None and local.is_dir() and any(p.name != lock.LOCK_NAME for p in local.iterdir()):
            raise UserError(f"{url}: folder exists, is not empty and is not a zarr store; expected "
                            "a new path or an existing vo-adapt store") from None
    except PermissionError as e:
        raise UserError(f"{url}: cannot read ({e.strerror}); expected a readable store folder") from None
    if existing is not None:
        _check_schema(existing, url)
        return open_store(url, "r+")
    # the folder is new or holds only the writer lock (taken before creating the store): "a"
    # creates the group there; never "w", which would delete whatever is there
    mode = "a" if local is not None and local.is_dir() else "w-"
    try:
        root = _open_group(url, mode, None)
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
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_LOCK_WARNING)
        envs = list(root.groups())
    for env_name, env in envs:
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
                  attrs: Mapping[str, Any] | None = None,
                  codecs: Mapping[str, tuple[Any, ...]] | None = None) -> zarr.Array:
    dtype = np.dtype(dtype)
    shape = tuple(int(s) for s in shape)
    parent = group
    *heads, leaf = name.split("/")
    for h in heads:
        parent = parent.require_group(h)
    chunks = (time_chunk(name, shape, chunk_frames),) + shape[1:]
    return parent.create_array(
        leaf, shape=shape, dtype=dtype, chunks=chunks, compressors=codecs_for(name, dtype, codecs),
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
    array_attrs: Mapping[str, Mapping[str, Any]] | None = None,
    codecs: Mapping[str, tuple[Any, ...]] | None = None,
) -> zarr.Group:
    """Create (or re-create, dropping an interrupted run's leftovers) an incomplete trajectory group.

    Args:
        root: store opened for writing.
        key: ``env/difficulty/name``.
        attrs: the :data:`TRAJECTORY_ATTRS` (plus any extra); ``complete`` is set to false and
            ``stages`` defaults to [].
        arrays: name -> (shape, dtype) of the arrays to create (usually :func:`base_arrays`).
        chunk_frames: frames per chunk of per-frame images.
        array_attrs: name -> attrs of those arrays that carry some (default: none do).
        codecs: name -> compressors for arrays that differ from :data:`CODECS`
            (:func:`codecs_for`'s ``overrides``).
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
        _create_array(group, array_name, shape, dtype, chunk_frames, (array_attrs or {}).get(array_name),
                      codecs)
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


def arrays(group: zarr.Group) -> list[tuple[str, zarr.Array]]:
    """Every array under a trajectory group as (name, array), nested ones as ``images/blur``,
    sorted by name."""
    found = [(name, node) for name, node in group.members(max_depth=None) if isinstance(node, zarr.Array)]
    return sorted(found, key=lambda x: x[0])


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


def array_fingerprint(group: zarr.Group, name: str) -> str | None:
    """SHA-256 of what determines array ``name``'s bytes: its attrs (stage parameters, seeds),
    without the ``complete`` flag; None when the array is absent.

    Caches derived from an array (embeddings, evaluation records, PSO results) record this and
    are stale when it changes: a stream rebuilt with other parameters has other attrs, and a
    rebuilt trajectory group starts without derived arrays.
    """
    try:
        arr = group[name]
    except KeyError:
        return None
    attrs = {k: v for k, v in arr.attrs.asdict().items() if k != "complete"}
    return json_digest(attrs)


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


# ----------------------------------------------------------------------------- checked reads
class IntegrityError(UserError):
    """A chunk of a store is missing or does not decode: one line naming store, array and chunk.

    ``detail`` is the chunk's part of the message (``chunk 3 (<key>) is missing``).
    """

    def __init__(self, message: str, detail: str = "") -> None:
        super().__init__(message)
        self.detail = detail or message

    def __reduce__(self):  # survives pickling (pool workers)
        return (type(self), (str(self), self.detail))


def store_name(arr: zarr.Array) -> str:
    """The store an array lives in, for messages (``file:///data/s.zarr``, ``s3://b/s.zarr``)."""
    return str(arr.store)


def chunk_key(arr: zarr.Array, k: int) -> str:
    """The store key of chunk ``k`` along time of ``arr`` (``<array path>/c/k/0/0``)."""
    coords = (int(k),) + (0,) * (arr.ndim - 1)
    return f"{arr.path}/{arr.metadata.encode_chunk_key(coords)}"


def chunk_present(arr: zarr.Array, k: int) -> bool:
    """True when chunk ``k`` of ``arr`` is stored (one existence check, no read)."""
    return bool(sync(arr.store.exists(chunk_key(arr, k))))


def _short(e: BaseException) -> str:
    text = " ".join(str(e).split())
    if "checksum do not match" in text:
        text = "crc32c checksum mismatch"
    return f"{type(e).__name__}: {text[:140]}" if text else type(e).__name__


_DAMAGED = ("(the store is damaged: run `vo-data validate` and rebuild it with the stage that wrote "
            "this array)")


def missing_chunk_error(arr: zarr.Array, k: int) -> IntegrityError:
    """The error for chunk ``k`` of ``arr`` not stored."""
    detail = f"chunk {k} ({chunk_key(arr, k)}) is missing; expected every chunk stored"
    return IntegrityError(f"{store_name(arr)}: array {arr.path}: {detail} {_DAMAGED}", detail)


def decode_error(arr: zarr.Array, k: int, e: BaseException) -> IntegrityError:
    """The error for chunk ``k`` of ``arr`` failing to decode with ``e``."""
    detail = f"chunk {k} ({chunk_key(arr, k)}) cannot be decoded ({_short(e)}); expected an intact chunk"
    return IntegrityError(f"{store_name(arr)}: array {arr.path}: {detail} {_DAMAGED}", detail)


def _local_chunk_file(arr: zarr.Array) -> tuple[Path, Any] | None:
    """(store folder, numcodecs decoder or None) when :func:`read_chunk` may read ``arr``'s chunks
    itself: a local store and this module's own layout, one chunk per time block (``chunks[1:] ==
    shape[1:]``) and the codec chain ``bytes`` (little-endian) + blosc or zstd + ``crc32c``, or
    ``bytes`` + ``crc32c`` (uncompressed: decoder None); else None (zarr reads it)."""
    import numcodecs

    store_ = arr.store
    if not isinstance(store_, zarr.storage.LocalStore) or arr.metadata.zarr_format != 3:
        return None
    if tuple(arr.chunks[1:]) != tuple(arr.shape[1:]):
        return None
    codecs = tuple(arr.metadata.codecs)
    if len(codecs) not in (2, 3) or not isinstance(codecs[0], zc.BytesCodec) \
            or not isinstance(codecs[-1], zc.Crc32cCodec):
        return None
    if codecs[0].endian not in (None, zc.Endian.little):
        return None
    if len(codecs) == 2:
        decoder = None
    elif isinstance(codecs[1], zc.BloscCodec):
        decoder = numcodecs.Blosc()  # blosc frames describe their own type size and shuffle
    elif isinstance(codecs[1], zc.ZstdCodec):
        decoder = numcodecs.Zstd()
    else:
        return None
    return Path(store_.root), decoder


def _chunk_dtype(arr: zarr.Array) -> np.dtype:
    return arr.dtype.newbyteorder("<") if arr.dtype.itemsize > 1 else arr.dtype


def _check_crc32c(arr: zarr.Array, k: int, body: Any, stored: bytes) -> None:
    """Raise the :func:`decode_error` of chunk ``k`` unless ``body``'s crc32c equals ``stored`` (4
    bytes, little-endian, as zarr's ``crc32c`` codec writes it after the chunk's bytes)."""
    import google_crc32c

    if len(stored) != 4 or google_crc32c.value(body) != int.from_bytes(stored, "little"):
        raise decode_error(arr, k, ValueError("Stored and computed checksum do not match"))


def _map_raw_chunk(arr: zarr.Array, k: int, path: Path) -> np.ndarray:
    """Chunk ``k`` of an uncompressed array (codecs ``bytes`` + ``crc32c``) as a read-only view of
    its file mapped into memory, after checking its size and crc32c. The mapping is of the file's
    inode: zarr replaces a chunk by writing a new file and renaming it over the old one, so a
    rewrite under a reader leaves the reader's view as it was."""
    import mmap

    dtype = _chunk_dtype(arr)
    nbytes = int(np.prod(arr.chunks)) * dtype.itemsize
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size != nbytes + 4:
                raise decode_error(arr, k, ValueError(
                    f"the file has {size} bytes; expected {nbytes + 4} (an uncompressed chunk and its checksum)"))
            mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except FileNotFoundError:
        raise missing_chunk_error(arr, k) from None
    except OSError as e:
        raise decode_error(arr, k, e) from None
    body = memoryview(mapped)[:nbytes]
    _check_crc32c(arr, k, body, mapped[nbytes:])
    return np.frombuffer(body, dtype=dtype).reshape(arr.chunks)


def _read_local_chunk(arr: zarr.Array, k: int, rows: int, where: tuple[Path, Any]) -> np.ndarray:
    """The first ``rows`` frames of chunk ``k`` of a :func:`_local_chunk_file` array: the file
    (:func:`chunk_key`), its crc32c (4 bytes, little-endian, after the compressed bytes, as
    zarr's ``crc32c`` codec writes it) and one decode into a new array; an uncompressed chunk is
    mapped, not read (:func:`_map_raw_chunk`; the array is read-only). Written here because
    zarr's read path costs more than the decode itself for these chunks (its event-loop thread,
    codec thread pool and output copy: about 1 ms per 640 px training step), and the training
    env's loader reads a chunk of every array per 8 frames."""
    root, decoder = where
    path = root / chunk_key(arr, k)
    if decoder is None:
        out = _map_raw_chunk(arr, k, path)
        return out if rows == out.shape[0] else out[:rows]
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise missing_chunk_error(arr, k) from None
    except OSError as e:
        raise decode_error(arr, k, e) from None
    body = memoryview(data)[:-4]
    _check_crc32c(arr, k, body, data[-4:])
    out = np.empty(arr.chunks, dtype=_chunk_dtype(arr))
    try:
        decoder.decode(body, out=out)
    except MemoryError:
        raise
    except Exception as e:
        raise decode_error(arr, k, e) from None
    return out if rows == out.shape[0] else out[:rows]


def read_chunk(arr: zarr.Array, k: int) -> np.ndarray:
    """Chunk ``k`` along time of ``arr`` as an array (frames ``k*c .. min((k+1)*c, T)``).

    Arrays of a local store in this module's layout are read by :func:`_read_local_chunk`
    (the same bytes, checksum and decoder as zarr's, without zarr's machinery); others by zarr.

    Raises:
        IntegrityError: the chunk is missing or fails to decode (checksum, codec or read error).
    """
    c, n = int(arr.chunks[0]), int(arr.shape[0])
    lo = int(k) * c
    if not 0 <= lo < max(n, 1):
        raise IndexError(f"{arr.path}: chunk {k} out of range")
    if n == 0:
        return np.asarray(arr[0:0])
    local = _local_chunk_file(arr)
    if local is not None:
        return _read_local_chunk(arr, k, min(lo + c, n) - lo, local)
    if not chunk_present(arr, k):
        raise missing_chunk_error(arr, k)
    try:
        return np.asarray(arr[lo:min(lo + c, n)])
    except MemoryError:
        raise
    except Exception as e:
        raise decode_error(arr, k, e) from None


def read_frames(arr: zarr.Array, start: int = 0, stop: int | None = None) -> np.ndarray:
    """Frames ``start .. stop`` (default: all) of ``arr``, every chunk they touch checked.

    Use for small per-frame records (stamps, poses) and blocks; :class:`ChunkReader` for frame by
    frame access. Raises :class:`IntegrityError` as :func:`read_chunk` does.
    """
    n = int(arr.shape[0]) if arr.ndim else 0
    if arr.ndim == 0:
        return np.asarray(arr[()])
    stop = n if stop is None else min(int(stop), n)
    start = max(int(start), 0)
    if stop <= start:
        return np.asarray(arr[start:start])
    c = int(arr.chunks[0])
    for k in range(start // c, (stop - 1) // c + 1):
        if not chunk_present(arr, k):
            raise missing_chunk_error(arr, k)
    try:
        return np.asarray(arr[start:stop])
    except MemoryError:
        raise
    except Exception as e:  # find the chunk that failed (the error path only)
        for k in range(start // c, (stop - 1) // c + 1):
            read_chunk(arr, k)
        raise decode_error(arr, start // c, e) from None


class ChunkReader:
    """Row access along axis 0 (time) of one zarr array, a whole chunk at a time, with prefetch
    and integrity checks (every chunk read through :func:`read_chunk`).

    Keeps at most the current chunk and the ones requested ahead; rows are views of the chunk.
    ``request(k)`` starts reading chunk ``k`` on ``executor`` (a ``concurrent.futures``
    executor; None: no prefetch, reads happen in ``row``). A missing or undecodable chunk raises
    :class:`IntegrityError` from ``row`` (also when it was prefetched).
    """

    def __init__(self, array: Any, executor: Executor | None = None) -> None:
        self._array = array
        self._executor = executor
        self.n_rows = int(array.shape[0])
        self.chunk_len = int(array.chunks[0])
        self.n_chunks = -(-self.n_rows // self.chunk_len)
        self._chunks: dict[int, np.ndarray | Future] = {}

    def _load(self, k: int) -> np.ndarray:
        return read_chunk(self._array, k)

    def chunk_of(self, row: int) -> int:
        """The chunk holding row ``row``."""
        return row // self.chunk_len

    def request(self, k: int) -> None:
        """Start reading chunk k in the background (no-op if cached, out of range or no executor)."""
        if self._executor is not None and 0 <= k < self.n_chunks and k not in self._chunks:
            self._chunks[k] = self._executor.submit(self._load, k)

    def row(self, i: int) -> np.ndarray:
        """Row i (a view of its chunk); drops chunks before i's."""
        if not 0 <= i < self.n_rows:
            raise IndexError(f"row {i} out of range [0, {self.n_rows})")
        k = i // self.chunk_len
        for old in [c for c in self._chunks if c < k]:
            del self._chunks[old]
        chunk = self._chunks.get(k)
        if chunk is None:
            chunk = self._load(k)
        elif isinstance(chunk, Future):
            chunk = chunk.result()
        self._chunks[k] = chunk
        return chunk[i - k * self.chunk_len]

    def __call__(self, i: int) -> np.ndarray:
        """``row(i)``: a reader is a frame function ``i -> frame``."""
        return self.row(i)

    def cached_chunks(self) -> list[int]:
        """Indices of chunks held or in flight (for tests)."""
        return sorted(self._chunks)
