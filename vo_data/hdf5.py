"""The HDF5 form of a store (`vo-data export` writes it, `vo-data convert FILE.h5` reads it back):
layout, filters and attribute encoding. The one module in vo-adapt that knows HDF5's rules.

Layout (mirrors :mod:`vo_data.store`; docs/hdf5.md)::

    FILE.h5                     attrs: format "vo-adapt", schema_version, producer, plus the
                                export record ``export`` (JSON: source store, config, manifest)
      <env>/<difficulty>/<traj>/   the trajectory group's attrs (rate_hz, width, height, K, camera,
                                   world_frame, camera_axes, source, stages, ...) as HDF5 attrs
        rgb, depth_m, flow_px, flow_mask, T_world_cam, stamp_s, valid, source_index,
        images/<regime>, embed/<id>/<regime>, ...   the store's arrays, same names, shapes, dtypes

Attribute values become native HDF5 attrs where HDF5 has a type for them: strings, numbers,
booleans, and rectangular lists of one numeric type (``K`` is a 3x3 float64 attr). Everything else
(``stages``, lists of strings, mappings, None) is stored as a JSON string, and its name is listed
in the group's ``json_attrs`` attr, so :func:`decode_attrs` gives back exactly what the store held.
``complete`` markers go along as they are (only complete groups and arrays are exported, and the
file exists under its name only once it is whole); an array with its own marker was added by a
later stage, one without follows its group's.

Datasets are chunked along time with whole frames per chunk (:func:`vo_data.store.time_chunk`:
``chunk_frames`` frames for images, long chunks for per-frame records) and compressed with filters
that ship with every h5py build (gzip, lzf, shuffle), chosen per array by measurement
(:data:`FILTERS`; docs/hdf5.md, "Compression (measured)").
"""

from __future__ import annotations

import json
import numbers
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from vo_data.errors import UserError

#: Group attr listing the attrs stored as JSON strings.
JSON_ATTRS = "json_attrs"
#: Attrs that are always JSON when they are strings (a plain-h5py writer may not list them).
ALWAYS_JSON = frozenset({"stages"})
#: The completion marker attr of groups and added arrays (vo_data.store).
COMPLETE = "complete"
#: Root attr holding the export record.
EXPORT_ATTR = "export"
#: Default frames per chunk of image datasets: one frame, so a reader decodes exactly the frames
#: it asks for (random access) under h5py's default 1 MiB chunk cache (docs/hdf5.md).
DEFAULT_CHUNK_FRAMES = 1


@dataclass(frozen=True)
class Filter:
    """An HDF5 filter pipeline: optional byte shuffle, then ``compression`` (gzip, lzf or none).

    ``str(f)`` is its spec: ``none``, ``lzf``, ``gzip-4``, ``shuffle+gzip-4``, ``shuffle+lzf``.
    """

    compression: str | None = None
    level: int | None = None
    shuffle: bool = False

    def __str__(self) -> str:
        c = "none" if self.compression is None else (
            f"gzip-{self.level}" if self.compression == "gzip" else self.compression)
        return f"shuffle+{c}" if self.shuffle else c

    def dataset_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``h5py.Group.create_dataset``."""
        kw: dict[str, Any] = {"shuffle": self.shuffle}
        if self.compression is not None:
            kw["compression"] = self.compression
            if self.level is not None:
                kw["compression_opts"] = self.level
        return kw


def can_encode(flt: Filter) -> bool:
    """Whether :func:`encode_chunk` can produce this filter's chunks (gzip, shuffle, none; lzf has
    no encoder outside HDF5's own pipeline)."""
    return flt.compression in (None, "gzip")


def encode_chunk(chunk: np.ndarray, flt: Filter) -> bytes:
    """The stored bytes of one whole chunk as HDF5's filter pipeline would write them (byte
    shuffle, then zlib deflate), for ``h5py``'s ``write_direct_chunk``.

    Done here rather than by HDF5 so chunks can be compressed on several threads (zlib releases
    the GIL; HDF5's pipeline runs on one). Readers decode them with the standard filters.
    """
    import zlib

    raw = np.ascontiguousarray(chunk)
    data = raw.view(np.uint8).reshape(-1, raw.dtype.itemsize).T.tobytes() if flt.shuffle else raw.tobytes()
    if flt.compression == "gzip":
        return zlib.compress(data, flt.level if flt.level is not None else 4)
    return data


def parse_filter(spec: str) -> Filter:
    """A :class:`Filter` from its spec (``gzip-1`` .. ``gzip-9``, ``lzf``, ``none``, each maybe
    prefixed ``shuffle+``).

    Raises:
        UserError: an unknown spec.
    """
    s = spec.strip().lower()
    shuffle = s.startswith("shuffle+")
    body = s[len("shuffle+"):] if shuffle else s
    if body == "none":
        return Filter(None, None, shuffle)
    if body == "lzf":
        return Filter("lzf", None, shuffle)
    if body.startswith("gzip-") and body[5:].isdigit() and 0 <= int(body[5:]) <= 9:
        return Filter("gzip", int(body[5:]), shuffle)
    raise UserError(f"--compression {spec!r}: unknown filter; expected auto, none, lzf or gzip-0 .. "
                    "gzip-9, each optionally prefixed shuffle+ (e.g. shuffle+gzip-1)")


# Filters per array, chosen by measurement on 640 px fixture trajectories (docs/hdf5.md,
# "Compression (measured)"; `benchmarks/bench_export.py --codecs`). Keys are array names or the
# first path element of nested arrays; others fall back by dtype kind.
FILTERS: dict[str, Filter] = {
    "rgb": Filter("gzip", 1),
    "images": Filter("gzip", 1),
    "depth_m": Filter("gzip", 1, shuffle=True),
    "flow_px": Filter("gzip", 1, shuffle=True),
    "flow_mask": Filter("gzip", 1),
    "valid": Filter("gzip", 1),
    "embed": Filter("gzip", 1, shuffle=True),
}
_FALLBACK_FLOAT = Filter("gzip", 1, shuffle=True)
_FALLBACK_INT = Filter("gzip", 1)


def filter_for(name: str, dtype: Any, override: Filter | None = None) -> Filter:
    """The filter an array called ``name`` (maybe nested, ``images/blur``) gets: ``override`` when
    given, else :data:`FILTERS` by name, then by first path element, then by dtype kind."""
    if override is not None:
        return override
    head = name.split("/")[0]
    if name in FILTERS:
        return FILTERS[name]
    if head in FILTERS:
        return FILTERS[head]
    return _FALLBACK_FLOAT if np.dtype(dtype).kind == "f" else _FALLBACK_INT


# ----------------------------------------------------------------------------- attrs
def _numeric_array(value: list) -> np.ndarray | None:
    """``value`` as an array when it is a non-empty rectangular list of one scalar type
    (all bool, all int or all float), else None (it goes to JSON)."""
    flat: list[Any] = []

    def walk(v: Any, depth: int, shape: list[int]) -> bool:
        if isinstance(v, list):
            if depth == len(shape):
                shape.append(len(v))
            elif shape[depth] != len(v):
                return False
            return bool(v) and all(walk(x, depth + 1, shape) for x in v)
        if depth != len(shape):
            return False
        flat.append(v)
        return True

    shape: list[int] = []
    if not walk(value, 0, shape):
        return None
    kinds = {type(v) for v in flat}
    if kinds == {bool}:
        return np.asarray(value, dtype=bool)
    if kinds == {int}:
        return np.asarray(value, dtype=np.int64)
    if kinds == {float}:
        return np.asarray(value, dtype=np.float64)
    return None


def encode_attrs(attrs: Mapping[str, Any]) -> dict[str, Any]:
    """HDF5 attrs for a store's JSON attrs (see the module docstring)."""
    out: dict[str, Any] = {}
    as_json: list[str] = []
    for k, v in attrs.items():
        if k == JSON_ATTRS:
            continue
        if isinstance(v, (bool, str)) or (isinstance(v, (int, float)) and not isinstance(v, bool)):
            out[k] = v
            continue
        arr = _numeric_array(v) if isinstance(v, list) else None
        if arr is not None:
            out[k] = arr
        else:
            out[k] = json.dumps(v)
            as_json.append(k)
    if as_json:
        out[JSON_ATTRS] = json.dumps(sorted(as_json))
    return out


def _native(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "SO":
            return [_native(v) for v in value.tolist()]
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def decode_attrs(attrs: Mapping[str, Any], where: str) -> dict[str, Any]:
    """JSON-native attrs from an HDF5 object's attrs (the inverse of :func:`encode_attrs`).

    Also reads files written by plain h5py: numpy scalars and arrays become Python numbers and
    lists, byte strings become str, and ``stages`` given as a JSON string is parsed.

    Raises:
        UserError: an attr listed as JSON (or ``stages``) that does not parse.
    """
    raw = {k: _native(attrs[k]) for k in attrs.keys()}
    listed = raw.pop(JSON_ATTRS, "[]")
    try:
        json_names = set(json.loads(listed)) if isinstance(listed, str) else set(listed)
    except (ValueError, TypeError):
        raise UserError(f"{where}: attr {JSON_ATTRS} = {listed!r} is not a JSON list of names; "
                        "expected the list written by `vo-data export`") from None
    out = {}
    for k, v in raw.items():
        if isinstance(v, str) and (k in json_names or k in ALWAYS_JSON):
            try:
                v = json.loads(v)
            except ValueError:
                raise UserError(f"{where}: attr {k} is not valid JSON ({v[:60]!r}); expected a JSON "
                                "string") from None
        elif isinstance(v, numbers.Integral) and not isinstance(v, bool):
            v = int(v)
        out[k] = v
    return out


# ----------------------------------------------------------------------------- files
def open_file(path: str | Path):
    """Open an HDF5 file for reading.

    Raises:
        UserError: no such file, or not an HDF5 file.
    """
    import h5py

    p = Path(path)
    if not p.is_file():
        raise UserError(f"{path}: file not found; expected an HDF5 file written by `vo-data export`")
    if not h5py.is_hdf5(p):
        raise UserError(f"{path}: not an HDF5 file; expected one written by `vo-data export` "
                        "(or in its layout, docs/hdf5.md)")
    try:
        return h5py.File(p, "r")
    except OSError as e:
        raise UserError(f"{path}: unreadable HDF5 file ({' '.join(str(e).split())[:120]}); expected a "
                        "whole file written by `vo-data export`") from None


def trajectory_keys(f) -> list[str]:
    """Keys ``env/difficulty/name`` of the groups at depth 3 of an open HDF5 file, sorted."""
    import h5py

    keys = []
    for env_name, env in f.items():
        if not isinstance(env, h5py.Group):
            continue
        for diff_name, diff in env.items():
            if not isinstance(diff, h5py.Group):
                continue
            keys += [f"{env_name}/{diff_name}/{n}" for n, g in diff.items() if isinstance(g, h5py.Group)]
    return sorted(keys)


def datasets(group) -> Iterator[tuple[str, Any]]:
    """(name relative to ``group``, dataset) of every dataset under ``group``, nested ones as
    ``images/blur``, sorted by name."""
    import h5py

    found: list[tuple[str, Any]] = []
    group.visititems(lambda name, node: found.append((name, node)) if isinstance(node, h5py.Dataset) else None)
    return iter(sorted(found, key=lambda x: x[0]))
