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
    if attrs["world_frame"] != store.WORLD_FRAME or attrs["camera_axes"] != store.CAMERA_AXES:
        faults.append(f"{where}: world_frame/camera_axes are {attrs['world_frame']!r}/{attrs['camera_axes']!r}; "
                      f"expected {store.WORLD_FRAME!r}/{store.CAMERA_AXES!r}")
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


def _check_values(where: str, name: str, arr: zarr.Array) -> list[str]:
    """Stream one array and check what its contract says about its values."""
    faults = []
    prev_stamp = -np.inf
    try:
        stored, expected = arr.nchunks_initialized, arr.nchunks
        if stored != expected:  # the store writes every chunk, zero ones included
            return [f"{where}/{name}: {expected - stored} of {expected} chunk(s) missing; expected "
                    "every chunk stored"]
        for s, block in _blocks(arr):
            if arr.dtype.kind == "f" and not np.isfinite(block).all():
                bad = np.argwhere(~np.isfinite(block.reshape(block.shape[0], -1)))[0, 0] + s
                return [f"{where}/{name}: non-finite values (first at frame {bad}); expected finite numbers"]
            if name == "depth_m" and (block < 0).any():
                return [f"{where}/{name}: negative depths; expected z-depth >= 0 metres"]
            if name == "flow_mask":
                codes = np.unique(block)
                extra = sorted(set(codes.tolist()) - set(MASK_CODES))
                if extra:
                    return [f"{where}/{name}: mask codes {extra}; expected only {list(MASK_CODES)}"]
            if name == "T_world_cam":
                bottom_ok = np.allclose(block[:, 3], [0.0, 0.0, 0.0, 1.0], atol=0)
                R = block[:, :3, :3]
                orth = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(initial=0) < ROTATION_TOL
                det_ok = (np.linalg.det(R) > 0).all() if len(R) else True
                if not (bottom_ok and orth and det_ok):
                    return [f"{where}/{name}: poses are not rigid transforms (bottom row [0,0,0,1], "
                            f"orthonormal rotation with det +1 to {ROTATION_TOL:g}) in frames {s}.."]
            if name == "stamp_s":
                steps = np.diff(np.concatenate([[prev_stamp], block]))
                if (steps <= 0).any():
                    i = int(np.argmax(steps <= 0)) + s
                    return [f"{where}/{name}: stamps not strictly increasing at frame {i}; expected "
                            "monotonic seconds"]
                prev_stamp = block[-1] if len(block) else prev_stamp
    except Exception as e:  # a corrupt or missing chunk: report it like any other fault
        faults.append(f"{where}/{name}: unreadable ({type(e).__name__}: {' '.join(str(e).split())[:160]})")
    return faults


def validate_trajectory(url: str, key: str, g: zarr.Group, expect_complete: bool = True) -> list[str]:
    """Faults of one trajectory group: one line each, empty when it keeps the contract.

    ``url`` is what the messages name (the store, or the file a stage is copying from);
    ``expect_complete=False`` checks a group its writer has not marked complete yet.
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
    for name, (shape, dtype) in store.base_arrays(t, g.attrs["height"], g.attrs["width"]).items():
        arr = arrays.get(name)
        if arr is None:
            faults.append(f"{where}/{name}: missing; expected {shape} {dtype}")
        elif tuple(arr.shape) != shape or arr.dtype != dtype:
            faults.append(f"{where}/{name}: is {tuple(arr.shape)} {arr.dtype}; expected {shape} {dtype}")
        else:
            faults += _check_values(where, name, arr)
    for name, arr in arrays.items():
        if name in store.base_arrays(0, 1, 1):
            continue
        if arr.shape[:1] != (t,):
            faults.append(f"{where}/{name}: {arr.shape[0] if arr.ndim else 0} frames; expected T = {t}")
        if expect_complete and not store.is_array_complete(g, name):
            faults.append(f"{where}/{name}: incomplete (complete = false); expected a finished array")
        faults += _check_values(where, name, arr)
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


def validate_store(url: str) -> list[str]:
    """Every fault of the store, one line each (empty list: the store keeps the contract).

    Reads every node's own metadata (never the consolidated cache), and reports a stale cache.
    """
    root = store.open_store(url, "r", consolidated=False)
    keys = store.list_trajectories(root, complete_only=False)
    if not keys:
        return [f"{url}: no trajectories; expected at least one <env>/<difficulty>/<traj> group"]
    faults = _stale_consolidated(url, root)
    for key in keys:
        faults += validate_trajectory(url, key, root[key])
    return faults
