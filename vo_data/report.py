"""Read-only views of a store: ``info`` (what is in it, how big, how compressed) and ``validate``
(does every trajectory keep the contract of :mod:`vo_data.store`).

Both read through zarr (reading is open to every module; only vo_data.store writes). Validation
streams each array one chunk at a time, so it runs in bounded memory on any store size.
"""

from __future__ import annotations

from typing import Any, Iterator

import numpy as np
import zarr

from vo_data import store
from vo_data.geometry import (
    FlowMask,
    intrinsics_from_values,
    intrinsics_matrix,
)

MASK_CODES = tuple(int(c) for c in FlowMask)
ROTATION_TOL = 1e-6


def _codec_names(arr: zarr.Array) -> list[str]:
    out = []
    for c in arr.compressors:
        d = c.to_dict()
        cfg = d.get("configuration", {})
        if d.get("name") == "blosc":
            out.append(f"blosc-{cfg.get('cname')}-{cfg.get('clevel')}-{cfg.get('shuffle')}")
        elif "level" in cfg:
            out.append(f"{d.get('name')}-{cfg['level']}")
        else:
            out.append(str(d.get("name")))
    return out


def _ratio(nbytes: int, stored: int) -> float | None:
    return round(nbytes / stored, 3) if stored else None


def store_summary(url: str) -> dict[str, Any]:
    """Everything ``vo-data info`` shows, as a JSON-ready dict.

    Keys: store, schema_version, producer, trajectories (list of per-trajectory dicts with key,
    frames, rate_hz, width, height, complete, nbytes, nbytes_stored, compression_ratio and arrays
    {name: shape, dtype, chunks, codecs, nbytes, nbytes_stored, compression_ratio, complete}),
    totals (trajectories, complete, frames, nbytes, nbytes_stored, compression_ratio).
    """
    root = store.open_store(url, "r")
    trajs = []
    for key in store.list_trajectories(root, complete_only=False):
        g = root[key]
        arrays = {}
        for name, arr in store.arrays(g):
            stored = int(arr.nbytes_stored())
            arrays[name] = {
                "shape": list(arr.shape), "dtype": str(arr.dtype), "chunks": list(arr.chunks),
                "codecs": _codec_names(arr), "nbytes": int(arr.nbytes), "nbytes_stored": stored,
                "compression_ratio": _ratio(int(arr.nbytes), stored),
                "complete": store.is_array_complete(g, name),
            }
        nbytes = sum(a["nbytes"] for a in arrays.values())
        stored = sum(a["nbytes_stored"] for a in arrays.values())
        frames = arrays["stamp_s"]["shape"][0] if "stamp_s" in arrays else 0
        trajs.append({
            "key": key, "frames": frames, "rate_hz": g.attrs.get("rate_hz"),
            "width": g.attrs.get("width"), "height": g.attrs.get("height"),
            "complete": store.is_complete(g), "nbytes": nbytes, "nbytes_stored": stored,
            "compression_ratio": _ratio(nbytes, stored), "arrays": arrays,
        })
    nbytes = sum(t["nbytes"] for t in trajs)
    stored = sum(t["nbytes_stored"] for t in trajs)
    return {
        "store": url,
        "schema_version": root.attrs.get("schema_version"),
        "producer": root.attrs.get("producer"),
        "trajectories": trajs,
        "totals": {
            "trajectories": len(trajs), "complete": sum(t["complete"] for t in trajs),
            "frames": sum(t["frames"] for t in trajs), "nbytes": nbytes, "nbytes_stored": stored,
            "compression_ratio": _ratio(nbytes, stored),
        },
    }


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f}"


def print_summary(summary: dict[str, Any]) -> None:
    """A rich table of :func:`store_summary` on stdout."""
    from rich.console import Console
    from rich.table import Table

    tot = summary["totals"]
    table = Table(title=f"{summary['store']}  (schema {summary['schema_version']}, {summary['producer']})")
    table.add_column("trajectory", no_wrap=True)
    for col in ("frames", "Hz", "WxH", "MB raw", "MB disk", "ratio", "done"):
        table.add_column(col, justify="right")
    for t in summary["trajectories"]:
        table.add_row(t["key"], str(t["frames"]), f"{t['rate_hz']:g}" if t["rate_hz"] else "?",
                      f"{t['width']}x{t['height']}", _mb(t["nbytes"]), _mb(t["nbytes_stored"]),
                      f"{t['compression_ratio'] or 0:.2f}", "yes" if t["complete"] else "NO")
    table.add_section()
    table.add_row(f"total ({tot['trajectories']})", str(tot["frames"]), "", "", _mb(tot["nbytes"]),
                  _mb(tot["nbytes_stored"]), f"{tot['compression_ratio'] or 0:.2f}",
                  f"{tot['complete']}/{tot['trajectories']}")
    Console().print(table)
    if summary["trajectories"]:
        per = Table(title="per array (all trajectories)")
        for col in ("array", "dtype", "codecs", "MB raw", "MB disk", "ratio"):
            per.add_column(col, justify="left" if col in ("array", "codecs", "dtype") else "right")
        agg: dict[str, list] = {}
        for t in summary["trajectories"]:
            for name, a in t["arrays"].items():
                e = agg.setdefault(name, [a["dtype"], ",".join(a["codecs"]), 0, 0])
                e[2] += a["nbytes"]
                e[3] += a["nbytes_stored"]
        for name, (dt, codecs, nb, st) in sorted(agg.items()):
            per.add_row(name, dt, codecs, _mb(nb), _mb(st), f"{(nb / st) if st else 0:.2f}")
        Console().print(per)


# ----------------------------------------------------------------------------- validate
def _blocks(arr: zarr.Array) -> Iterator[tuple[int, np.ndarray]]:
    step = max(1, arr.chunks[0]) if arr.ndim else 1
    for s in range(0, arr.shape[0], step):
        yield s, arr[s:s + step]


def _expected_K(g: zarr.Group) -> np.ndarray | None:
    if store.is_camera_imu(g):
        fx, fy, cx, cy = g.attrs["camera_model"]["intrinsics"]
        return intrinsics_from_values(fx, fy, cx, cy)
    rec = store.stage_record(g, "convert")
    cfg = (rec or {}).get("config", {})
    if rec is None:
        return None
    if cfg.get("intrinsics") is not None:
        return intrinsics_from_values(*cfg["intrinsics"])
    return intrinsics_matrix(int(g.attrs["width"]), int(g.attrs["height"]))


def _check_attrs(where: str, g: zarr.Group) -> list[str]:
    faults = []
    attrs = g.attrs.asdict()
    missing = [a for a in store.TRAJECTORY_ATTRS + ("stages",) if a not in attrs]
    if missing:
        return [f"{where}: attrs lack {missing}; expected {list(store.TRAJECTORY_ATTRS) + ['stages']}"]
    world = store.DATASET_WORLD_FRAME if store.is_camera_imu(g) else store.WORLD_FRAME
    if attrs["world_frame"] != world or attrs["camera_axes"] != store.CAMERA_AXES:
        faults.append(f"{where}: world_frame/camera_axes are {attrs['world_frame']!r}/{attrs['camera_axes']!r}; "
                      f"expected {world!r}/{store.CAMERA_AXES!r}")
    if store.is_camera_imu(g):
        faults += _check_camera_imu_attrs(where, attrs)
    w, h, rate = attrs["width"], attrs["height"], attrs["rate_hz"]
    if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
        faults.append(f"{where}: width/height are {w!r}/{h!r}; expected positive integers")
        return faults
    if not (isinstance(rate, (int, float)) and np.isfinite(rate) and rate > 0):
        faults.append(f"{where}: rate_hz is {rate!r}; expected a positive number")
    try:
        K = np.asarray(attrs["K"], dtype=np.float64)
        ok_shape = K.shape == (3, 3)
    except (TypeError, ValueError):
        K, ok_shape = None, False
    if not ok_shape:
        faults.append(f"{where}: K is {attrs['K']!r}; expected a 3x3 matrix")
        return faults
    pinhole = (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0 and K[0, 1] == 0 and K[1, 0] == 0
               and np.array_equal(K[2], [0.0, 0.0, 1.0]) and 0 <= K[0, 2] <= w and 0 <= K[1, 2] <= h)
    if not pinhole:
        faults.append(f"{where}: K = {K.tolist()} is not a pinhole matrix for {w}x{h}; expected "
                      "[[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0 and (cx, cy) inside the image")
    expected = _expected_K(g)
    if expected is not None and not np.allclose(K, expected, rtol=0, atol=1e-9):
        faults.append(f"{where}: K = {K.tolist()} disagrees with the convert stage's intrinsics "
                      f"{expected.tolist()}")
    return faults


def _check_camera_imu_attrs(where: str, attrs: dict) -> list[str]:
    """The camera model and IMU noise attrs of a camera + IMU sequence parse and fit the images."""
    from vo_data.datasets.camera import CameraModel
    from vo_data.datasets.sequence import ImuNoise

    try:
        cam = CameraModel.from_attrs(attrs["camera_model"])
        ImuNoise.from_attrs(attrs["imu"])
    except (KeyError, TypeError, ValueError) as e:
        return [f"{where}: camera_model/imu attrs do not parse ({type(e).__name__}: {e}); expected "
                "the form vo-data convert writes"]
    if (cam.width, cam.height) != (attrs["width"], attrs["height"]):
        return [f"{where}: camera_model resolution {cam.width}x{cam.height} != width x height "
                f"{attrs['width']}x{attrs['height']}"]
    return []


def _camera_imu_layout(g: zarr.Group, arrays: dict) -> dict:
    """The base arrays a camera + IMU group must have, sized from its own stamp arrays."""
    n_imu = arrays["imu/stamp_ns"].shape[0] if "imu/stamp_ns" in arrays else 0
    n_gt = arrays["gt/stamp_ns"].shape[0] if "gt/stamp_ns" in arrays else 0
    extras = [e for e in store.GT_EXTRAS if f"gt/{e}" in arrays]
    t = arrays["stamp_s"].shape[0]
    return store.camera_imu_arrays(t, g.attrs["height"], g.attrs["width"], n_imu, n_gt, extras)


STAMP_ARRAYS = ("stamp_s", "stamp_ns", "imu/stamp_ns", "gt/stamp_ns")


MAX_CHUNK_FAULTS = 20  # per array; the rest are counted in one line


def _value_fault(where: str, name: str, arr: zarr.Array, s: int, block: np.ndarray,
                 prev_stamp: Any) -> str | None:
    """The first thing wrong with the values of one block (frames s..), or None."""
    if arr.dtype.kind == "f" and not np.isfinite(block).all():
        bad = np.argwhere(~np.isfinite(block.reshape(block.shape[0], -1)))[0, 0] + s
        return f"{where}/{name}: non-finite values (first at frame {bad}); expected finite numbers"
    if name == "depth_m" and (block < 0).any():
        return f"{where}/{name}: negative depths; expected z-depth >= 0 metres"
    if name == "flow_mask":
        extra = sorted(set(np.unique(block).tolist()) - set(MASK_CODES))
        if extra:
            return f"{where}/{name}: mask codes {extra}; expected only {list(MASK_CODES)}"
    if name in ("T_world_cam", "gt/T_world_body"):
        bottom_ok = np.allclose(block[:, 3], [0.0, 0.0, 0.0, 1.0], atol=0)
        R = block[:, :3, :3]
        orth = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(initial=0) < ROTATION_TOL
        det_ok = (np.linalg.det(R) > 0).all() if len(R) else True
        if not (bottom_ok and orth and det_ok):
            return (f"{where}/{name}: poses are not rigid transforms (bottom row [0,0,0,1], "
                    f"orthonormal rotation with det +1 to {ROTATION_TOL:g}) in frames {s}..")
    if name in STAMP_ARRAYS:
        # int64 stamps compared as int64 (nanoseconds beyond float64's resolution)
        first = block[:1] - 1 if prev_stamp is None else np.asarray([prev_stamp], block.dtype)
        steps = np.diff(np.concatenate([first, block]))
        if (steps <= 0).any():
            i = int(np.argmax(steps <= 0)) + s
            return f"{where}/{name}: stamps not strictly increasing at frame {i}; expected monotonic stamps"
    return None


def _check_values(where: str, name: str, arr: zarr.Array, quick: bool = False) -> list[str]:
    """Check every chunk of one array: stored, intact (decodes, checksum) and, unless ``quick``
    (chunk presence only, nothing decoded), its values. One fault per bad chunk (up to
    :data:`MAX_CHUNK_FAULTS`, then a count) plus the first value fault."""
    faults: list[str] = []
    n = int(arr.shape[0]) if arr.ndim else 0
    if n == 0:
        return faults
    c = int(arr.chunks[0])
    bad_chunks = 0
    value_fault = None
    prev_stamp = None
    for k in range(-(-n // c)):
        try:
            if quick:
                if not store.chunk_present(arr, k):
                    raise store.missing_chunk_error(arr, k)
                continue
            block = store.read_chunk(arr, k)
        except store.IntegrityError as e:
            bad_chunks += 1
            if bad_chunks <= MAX_CHUNK_FAULTS:
                faults.append(f"{where}/{name}: {e.detail}")
            prev_stamp = None
            continue
        if value_fault is None:
            value_fault = _value_fault(where, name, arr, k * c, block, prev_stamp)
        prev_stamp = block[-1] if name in STAMP_ARRAYS and len(block) else prev_stamp
    if bad_chunks > MAX_CHUNK_FAULTS:
        faults.append(f"{where}/{name}: {bad_chunks - MAX_CHUNK_FAULTS} more bad chunk(s) "
                      f"({bad_chunks} of {-(-n // c)} in all)")
    if value_fault is not None:
        faults.append(value_fault)
    return faults


def _check_codecs(where: str, name: str, arr: zarr.Array, schema: int) -> list[str]:
    if schema >= 2 and not store.has_checksum(arr):
        return [f"{where}/{name}: no crc32c checksum codec; expected every array of a schema "
                f"{schema} store to end its codecs with crc32c"]
    return []


def validate_trajectory(url: str, key: str, g: zarr.Group, expect_complete: bool = True, *,
                        quick: bool = False, schema: int = store.SCHEMA_VERSION) -> list[str]:
    """Faults of one trajectory group: one line each, empty when it keeps the contract.

    ``url`` is what the messages name (the store, or the file a stage is copying from);
    ``expect_complete=False`` checks a group its writer has not marked complete yet;
    ``quick``: metadata and chunk presence only (no chunk decoded).
    """
    where = f"{url}/{key}"
    faults = []
    if expect_complete and not store.is_complete(g):
        faults.append(f"{where}: incomplete (complete = false); expected a finished group: rerun the "
                      "stage that writes it")
    attr_faults = _check_attrs(where, g)
    faults += attr_faults
    if any("attrs lack" in f or "width/height" in f for f in attr_faults):
        return faults
    arrays = dict(store.arrays(g))
    if "stamp_s" not in arrays:
        return faults + [f"{where}: no stamp_s array; expected stamp_s (T,) float64"]
    t = arrays["stamp_s"].shape[0]
    camera_imu = store.is_camera_imu(g)
    base = (_camera_imu_layout(g, arrays) if camera_imu
            else store.base_arrays(t, g.attrs["height"], g.attrs["width"]))
    for name, (shape, dtype) in base.items():
        arr = arrays.get(name)
        if arr is None:
            faults.append(f"{where}/{name}: missing; expected {shape} {dtype}")
        elif tuple(arr.shape) != shape or arr.dtype != dtype:
            faults.append(f"{where}/{name}: is {tuple(arr.shape)} {arr.dtype}; expected {shape} {dtype}")
        else:
            faults += _check_codecs(where, name, arr, schema) + _check_values(where, name, arr, quick)
    if camera_imu and "stamp_ns" in arrays and arrays["stamp_ns"].shape == (t,):
        gap = np.abs(arrays["stamp_ns"][:].astype(np.float64) / 1e9 - arrays["stamp_s"][:]).max(initial=0)
        if gap > 1e-6:
            faults.append(f"{where}/stamp_s: differs from stamp_ns / 1e9 by up to {gap:.3g} s; expected "
                          "the same stamps")
    for name, arr in arrays.items():
        if name in base:
            continue
        if arr.shape[:1] != (t,):
            faults.append(f"{where}/{name}: {arr.shape[0] if arr.ndim else 0} frames; expected T = {t}")
        if expect_complete and not store.is_array_complete(g, name):
            faults.append(f"{where}/{name}: incomplete (complete = false); expected a finished array")
            continue  # an unfinished array may lack chunks; the fault above says it
        faults += _check_codecs(where, name, arr, schema) + _check_values(where, name, arr, quick)
    return faults


def _stale_consolidated(url: str, root: zarr.Group) -> list[str]:
    """A fault when the consolidated metadata cache disagrees with the nodes' own metadata."""
    cached = store.open_store(url, "r").metadata.consolidated_metadata
    if cached is None:
        return []
    flat = cached.flattened_metadata

    def plain(meta: Any) -> dict:
        d = meta.to_dict()
        d.pop("consolidated_metadata", None)  # the cache marks nested groups; the nodes do not
        return d

    stale = []
    for path, meta in flat.items():
        try:
            actual = plain(root[path].metadata)
        except KeyError:
            actual = None
        if actual != plain(meta):
            stale.append(path)
    missing = [k for k in store.list_trajectories(root, complete_only=False) if k not in flat]
    if not stale and not missing:
        return []
    return [f"{url}: consolidated metadata is stale for {len(stale) + len(missing)} node(s) "
            f"(first {(stale + missing)[0]!r}), e.g. after a write that bypassed vo_data.store; "
            "expected it to match: rerun the last stage (it re-consolidates)"]


def validate_store(url: str, quick: bool = False) -> list[str]:
    """Every fault of the store, one line each (empty list: the store keeps the contract).

    Reads every node's own metadata (never the consolidated cache), and reports a stale cache.
    Decodes every chunk of every array (checking its crc32c in a schema 2 store) and reports each
    missing or undecodable chunk; ``quick`` checks metadata and chunk presence only.
    """
    root = store.open_store(url, "r", consolidated=False)
    keys = store.list_trajectories(root, complete_only=False)
    if not keys:
        return [f"{url}: no trajectories; expected at least one <env>/<difficulty>/<traj> group"]
    faults = _stale_consolidated(url, root)
    schema = store.schema_version(root)
    for key in keys:
        faults += validate_trajectory(url, key, root[key], quick=quick, schema=schema)
    return faults
