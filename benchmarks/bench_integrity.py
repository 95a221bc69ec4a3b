"""The cost of integrity (schema 2): crc32c on every chunk and checked reads, against the same work
without them, in the same run.

Prints, for fixture trajectories rendered once with `vo-data synth` into data/bench_integrity/:
- the whole `convert` (PNG decode, checks, compression, writes) with the crc32c codec (the store
  as written now) and without it (the floor: schema 1's codec chains), alternated over rounds,
  best of each, and the ratio;
- the whole read of every array of the store, frame by frame through ``vo_data.store.ChunkReader``
  (chunk presence check + crc32c check + decode) against plain zarr slicing of the store without
  checksums (the floor), and the ratio;
- the kernels: crc32c MB/s against zstd-1 compression and decompression MB/s of the same chunk;
- peak memory (max RSS).

Run: .venv/bin/python benchmarks/bench_integrity.py [--size 256 --frames 32 --rounds 3]
Timings on a shared machine are noisy: compare the ratios within one run, and quote `uptime`.
"""

from __future__ import annotations

import argparse
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _cpu() -> float:
    """CPU seconds (user + system) of this process, all threads: less load-sensitive than wall time."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _timed(fn) -> tuple[float, float]:
    t, c = time.perf_counter(), _cpu()
    fn()
    return time.perf_counter() - t, _cpu() - c


def _convert(raw: Path, out: Path, checksum: bool) -> tuple[float, float]:
    from vo_data import store
    from vo_data.stages.convert import ConvertConfig, convert

    shutil.rmtree(out, ignore_errors=True)
    real = store.codecs_for
    if not checksum:
        store.codecs_for = lambda name, dtype, overrides=None: real(name, dtype, overrides)[:-1]
    try:
        return _timed(lambda: convert(raw, out, ConvertConfig(), show_progress=False))
    finally:
        store.codecs_for = real


def _arrays(url: Path):
    import zarr

    from vo_data import store

    root = store.open_store(url)
    for key in store.list_trajectories(root):
        for _, arr in root[key].members(max_depth=None):
            if isinstance(arr, zarr.Array):
                yield arr


def _read_checked(url: Path) -> tuple[float, float]:
    from vo_data.store import ChunkReader

    def run() -> None:
        for arr in _arrays(url):
            r = ChunkReader(arr)
            for i in range(r.n_rows):
                r.row(i)
    return _timed(run)


def _read_plain(url: Path) -> tuple[float, float]:
    def run() -> None:
        for arr in _arrays(url):
            c = arr.chunks[0]
            for s in range(0, arr.shape[0], c):
                np.asarray(arr[s:s + c])
    return _timed(run)


def _kernels(url: Path) -> dict[str, float]:
    import google_crc32c
    import numcodecs

    arr = next(a for a in _arrays(url) if a.path.endswith("/rgb"))
    chunk = np.ascontiguousarray(np.asarray(arr[0:arr.chunks[0]])).tobytes()
    z = numcodecs.Zstd(level=1)
    comp = z.encode(chunk)
    out = {}
    for name, fn, nbytes in [("crc32c of the raw chunk", lambda: google_crc32c.value(chunk), len(chunk)),
                             ("crc32c of the compressed chunk", lambda: google_crc32c.value(comp), len(comp)),
                             ("zstd-1 encode", lambda: z.encode(chunk), len(chunk)),
                             ("zstd-1 decode", lambda: z.decode(comp), len(chunk))]:
        n, t = 0, time.perf_counter()
        while time.perf_counter() - t < 0.5:
            fn()
            n += 1
        out[name] = nbytes * n / (time.perf_counter() - t) / 1e6
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--trajectories", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    work = REPO / "data" / "bench_integrity"
    raw = work / f"raw_{args.size}_{args.frames}_{args.trajectories}"
    if not raw.exists():
        subprocess.run([str(Path(sys.executable).with_name("vo-data")), "synth", str(raw), "--size",
                        str(args.size), "--frames", str(args.frames), "--trajectories",
                        str(args.trajectories), "--quiet"], check=True)
    crc, plain = work / "crc.zarr", work / "plain.zarr"
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in ("convert crc", "convert plain",
                                                                 "read checked", "read plain")}
    for _ in range(args.rounds):  # alternated, so drift hits both sides alike
        times["convert plain"].append(_convert(raw, plain, checksum=False))
        times["convert crc"].append(_convert(raw, crc, checksum=True))
        times["read plain"].append(_read_plain(plain))
        times["read checked"].append(_read_checked(crc))
    wall = {k: min(w for w, _ in v) for k, v in times.items()}
    cpu = {k: min(c for _, c in v) for k, v in times.items()}
    frames = args.frames * args.trajectories
    print(f"{frames} frames of {args.size}x{args.size} px, {args.rounds} rounds, best of each (wall s / CPU s)")
    for what, floor, test, label in [("convert", "convert plain", "convert crc", "with crc32c"),
                                     ("read every array", "read plain", "read checked",
                                      "ChunkReader (presence + crc32c checked)")]:
        print(f"{what}, no checksums (floor): {wall[floor]:.3f} / {cpu[floor]:.3f}")
        print(f"{what}, {label}: {wall[test]:.3f} / {cpu[test]:.3f}   ratio wall "
              f"{wall[test] / wall[floor]:.3f}x, CPU {cpu[test] / cpu[floor]:.3f}x")
    for name, mbs in _kernels(crc).items():
        print(f"kernel {name}: {mbs:,.0f} MB/s")
    print(f"peak RSS: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
