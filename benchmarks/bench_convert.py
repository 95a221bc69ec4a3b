"""Ingest throughput: `vo-data convert` against merely decoding the same PNGs, in the same run.

Prints
- the floor: cv2.imdecode of every PNG (one process, and two processes for the machine's own
  two-way scaling right now),
- convert frames/s with one worker (in process) and two workers (a local dask cluster started
  beforehand; cluster start-up is timed separately), the ratio to the floor (goal <= 1.5x on one
  worker) and the two-worker speed-up (goal >= 1.8x),
- the readers alone (vo_data.tartanair's checked decoders, into block buffers as convert uses
  them, no Zarr) against the floor, with and without the PNG CRC pre-check, in CPU time,
- bytes per frame per array in the store (and per modality in the raw PNGs),
- peak memory (tracemalloc peak of the in-process run, max RSS of this process and of each worker).

``--baseline DIR`` also times the one-worker convert of another checkout (e.g. ``git worktree add
/tmp/base <commit>``) in the same rounds, so a change can be judged against the code before it
on a machine whose speed drifts between runs.

``--codecs`` also measures candidate compressors per array on chunks of the converted store
(ratio, encode and decode MB/s): the figures behind vo_data.store.CODECS.

Fixture data is rendered once with `vo-data synth` into data/bench/ and reused.
Run: .venv/bin/python benchmarks/bench_convert.py [--size 256 --frames 24 --trajectories 4]
Timings on a shared machine are noisy: compare ratios within one run.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import shutil
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _decode_files(paths: list[str]) -> int:
    n = 0
    for p in paths:
        img = cv2.imdecode(np.fromfile(p, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        n += img.size
    return n


def _cpu_s() -> float:
    """CPU seconds (user + system) this process has used, all threads."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def decode_floor(paths: list[str], procs: int) -> tuple[float, float]:
    """(wall s, CPU s) to imdecode every file with ``procs`` processes (files dealt round robin)."""
    if procs == 1:
        t, c = time.perf_counter(), _cpu_s()
        _decode_files(paths)
        return time.perf_counter() - t, _cpu_s() - c
    parts = [paths[i::procs] for i in range(procs)]
    with mp.get_context("spawn").Pool(procs) as pool:
        pool.map(_decode_files, [paths[:2]] * procs)  # start-up outside the timing
        t = time.perf_counter()
        pool.map(_decode_files, parts)
        return time.perf_counter() - t, float("nan")


def read_like_convert(raw: Path, crc: bool = True) -> int:
    """Decode every frame of ``raw`` with the tartanair readers into one block's buffers, as
    convert does (all checks, no Zarr); ``crc=False`` skips the PNG CRC pre-check."""
    from vo_data import tartanair as ta

    real = ta._check_png_crc
    if not crc:
        ta._check_png_crc = lambda data, path: None
    try:
        n = 0
        for tr in ta.discover_trajectories(raw):
            rgb_p, depth_p, flow_p = tr.rgb_paths(), tr.depth_paths(), tr.flow_paths()
            hw = ta.png_size(rgb_p[0])
            rgb, depth = np.empty(hw + (3,), np.uint8), np.empty(hw, np.float32)
            flow, mask = np.empty(hw + (2,), np.float32), np.empty(hw, np.uint8)
            for i in range(len(rgb_p)):
                ta.read_rgb(rgb_p[i], hw, out=rgb)
                ta.read_depth(depth_p[i], hw, out=depth, finite=True)
                if i < len(flow_p):
                    ta.read_flow(flow_p[i], hw, out=(flow, mask))
                n += 1
        return n
    finally:
        ta._check_png_crc = real


class Baseline:
    """``convert`` of the vo_data package in another checkout, importable beside this one.

    Its modules live under their usual names only while it runs (lazy imports inside it then
    resolve to its own code); this checkout's modules are put back afterwards.
    """

    def __init__(self, src: Path) -> None:
        import importlib

        ours = self._take()
        sys.path.insert(0, str(src))
        try:
            mod = importlib.import_module("vo_data.stages.convert")
            self.convert, self.config = mod.convert, mod.ConvertConfig()
        finally:
            sys.path.remove(str(src))
            self.modules = self._take()
            sys.modules.update(ours)

    @staticmethod
    def _take() -> dict:
        return {m: sys.modules.pop(m) for m in list(sys.modules) if m == "vo_data" or m.startswith("vo_data.")}

    def __call__(self, raw: Path, url: Path) -> None:
        ours = self._take()
        sys.modules.update(self.modules)
        try:
            self.convert(raw, url, self.config, show_progress=False)
        finally:
            self.modules = self._take()
            sys.modules.update(ours)


def ensure_raw(root: Path, trajectories: int, frames: int, size: int) -> Path:
    from vo_data.synth.writer import SynthConfig, write_synth

    raw = root / f"raw_{size}px_{trajectories}x{frames}"
    t = time.perf_counter()
    rep = write_synth(raw, SynthConfig(env="Bench", trajectories=trajectories, frames=frames, size=size),
                      progress=False)
    if rep.written:
        print(f"rendered {len(rep.written)} fixture trajectories in {time.perf_counter() - t:.1f} s -> {raw}")
    return raw


def raw_files(raw: Path) -> dict[str, list[str]]:
    from vo_data.tartanair import discover_trajectories

    out: dict[str, list[str]] = {"rgb": [], "depth": [], "flow": []}
    for tr in discover_trajectories(raw):
        out["rgb"] += map(str, tr.rgb_paths())
        out["depth"] += map(str, tr.depth_paths())
        out["flow"] += map(str, tr.flow_paths())
    return out


def _worker_maxrss_mb() -> float:
    import resource as r

    return r.getrusage(r.RUSAGE_SELF).ru_maxrss / 1024


def bench_codecs(url: str, chunk_frames: int) -> None:
    import numcodecs
    import numcodecs.blosc

    from vo_data import store

    numcodecs.blosc.set_nthreads(1)  # as in a worker: zarr runs codecs off the main thread, unthreaded

    g = store.open_store(url)[store.list_trajectories(store.open_store(url))[0]]
    candidates = [("zstd-1", numcodecs.Zstd(level=1)), ("zstd-3", numcodecs.Zstd(level=3)),
                  ("zstd-7", numcodecs.Zstd(level=7))]
    for cname in ("lz4", "zstd"):
        for clevel in ((5,) if cname == "lz4" else (1, 3)):
            for shuffle, sname in ((numcodecs.Blosc.NOSHUFFLE, "noshuffle"), (numcodecs.Blosc.SHUFFLE, "shuffle"),
                                   (numcodecs.Blosc.BITSHUFFLE, "bitshuffle")):
                candidates.append((f"blosc-{cname}-{clevel}-{sname}",
                                   numcodecs.Blosc(cname=cname, clevel=clevel, shuffle=shuffle)))
    chosen = {name: ",".join(f"{c.to_dict()['name']}" for c in store.CODECS[name]) for name in store.CODECS}
    print(f"\ncodecs on {chunk_frames}-frame chunks of {g.path} (ratio; encode and decode MB/s of "
          "CPU time, one thread)")
    for name in ("rgb", "depth_m", "flow_px", "flow_mask"):
        arr = g[name]
        block = np.ascontiguousarray(arr[:chunk_frames])
        raw_mb = block.nbytes / 1e6
        cur = store.CODECS[name][0].to_dict()
        print(f"  {name} {block.dtype} {block.shape} ({chosen[name]} {cur.get('configuration')})")
        rows = []
        for label, codec in candidates:
            t_enc = t_dec = np.inf
            for _ in range(5):  # CPU time, min of 5: the least disturbed run on a shared machine
                t = time.process_time()
                enc = codec.encode(block)
                t_enc = min(t_enc, time.process_time() - t)
                t = time.process_time()
                dec = codec.decode(enc)
                t_dec = min(t_dec, time.process_time() - t)
            assert np.frombuffer(dec, dtype=block.dtype).reshape(block.shape).tobytes() == block.tobytes()
            rows.append((label, block.nbytes / len(enc), raw_mb / t_enc, raw_mb / t_dec))
        for label, ratio, enc_s, dec_s in sorted(rows, key=lambda r: -r[1]):
            print(f"    {label:28s} ratio {ratio:6.2f}  enc {enc_s:8.0f} MB/s  dec {dec_s:8.0f} MB/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=256, help="image size, px (640 = TartanAirV2)")
    ap.add_argument("--frames", type=int, default=24, help="frames per trajectory")
    ap.add_argument("--trajectories", type=int, default=4, help="number of trajectories")
    ap.add_argument("--chunk-frames", type=int, default=8, help="frames per chunk")
    ap.add_argument("--data", type=Path, default=REPO / "data" / "bench", help="where fixture data is cached")
    ap.add_argument("--raw", type=Path, default=None, help="use this raw root instead of rendering fixtures")
    ap.add_argument("--repeat", type=int, default=3, help="runs per measurement (the fastest counts)")
    ap.add_argument("--codecs", action="store_true", help="also measure candidate compressors per array")
    ap.add_argument("--keep", action="store_true", help="keep the converted stores")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="another checkout whose one-worker convert is timed in the same rounds")
    args = ap.parse_args()

    from distributed import Client, LocalCluster

    from vo_data.stages.convert import ConvertConfig, convert

    raw = args.raw or ensure_raw(args.data, args.trajectories, args.frames, args.size)
    files = raw_files(raw)
    all_files = files["rgb"] + files["depth"] + files["flow"]
    n_frames = len(files["rgb"])
    cfg = ConvertConfig(chunk_frames=args.chunk_frames)
    out = Path(tempfile.mkdtemp(prefix="bench_convert_"))
    h, w = cv2.imread(files["rgb"][0]).shape[:2]
    print(f"{raw}: {n_frames} frames, {w}x{h} px, chunk {args.chunk_frames} frames, {len(all_files)} PNGs; "
          f"fastest of {args.repeat} interleaved runs")

    import logging

    t = time.perf_counter()
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=logging.ERROR)
    client = Client(cluster)
    client.run(lambda: __import__("vo_data.stages.convert"))  # worker imports outside the timing
    t_start = time.perf_counter() - t

    _decode_files(all_files)  # warm the page cache: every run below reads from memory
    t_dec1 = t_dec2 = t_one = t_two = c_dec1 = c_one = c_two = c_read = c_read_nocrc = np.inf
    t_base = c_base = np.inf
    baseline = Baseline(args.baseline) if args.baseline else None
    if baseline is not None:
        baseline(raw, out / "base.zarr")  # its imports and caches outside the timing
    for r in range(args.repeat):
        w, c = decode_floor(all_files, 1)
        t_dec1, c_dec1 = min(t_dec1, w), min(c_dec1, c)
        for crc in (True, False):
            c = _cpu_s()
            read_like_convert(raw, crc)
            if crc:
                c_read = min(c_read, _cpu_s() - c)
            else:
                c_read_nocrc = min(c_read_nocrc, _cpu_s() - c)
        shutil.rmtree(out / "one.zarr", ignore_errors=True)
        t, c = time.perf_counter(), _cpu_s()
        convert(raw, out / "one.zarr", cfg, show_progress=False)
        t_one, c_one = min(t_one, time.perf_counter() - t), min(c_one, _cpu_s() - c)
        if baseline is not None:
            shutil.rmtree(out / "base.zarr", ignore_errors=True)
            t, c = time.perf_counter(), _cpu_s()
            baseline(raw, out / "base.zarr")
            t_base, c_base = min(t_base, time.perf_counter() - t), min(c_base, _cpu_s() - c)
        t_dec2 = min(t_dec2, decode_floor(all_files, 2)[0])
        shutil.rmtree(out / "two.zarr", ignore_errors=True)
        before = client.run(_cpu_s)
        t = time.perf_counter()
        convert(raw, out / "two.zarr", cfg, scheduler=cluster.scheduler_address, show_progress=False)
        t_two = min(t_two, time.perf_counter() - t)
        c_two = min(c_two, sum(v - before[k] for k, v in client.run(_cpu_s).items()))
    worker_rss = client.run(_worker_maxrss_mb)
    client.close()
    cluster.close()
    tracemalloc.start()  # untimed: tracing slows every allocation
    convert(raw, out / "traced.zarr", cfg, show_progress=False)
    py_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()

    t = time.perf_counter()
    convert(raw, out / "two_cold.zarr", cfg, workers=2, show_progress=False)
    t_two_cold = time.perf_counter() - t

    same = all((out / "one.zarr" / p.relative_to(out / "two.zarr")).read_bytes() == p.read_bytes()
               for p in (out / "two.zarr").rglob("*") if p.is_file())

    fps = lambda s: n_frames / s  # noqa: E731
    print("\nthroughput (frames/s; one frame = RGB + depth + flow PNGs)")
    print(f"  floor: imdecode, 1 process      {fps(t_dec1):8.1f}   ({t_dec1:.2f} s)")
    print(f"  floor: imdecode, 2 processes    {fps(t_dec2):8.1f}   (machine's 2-way scaling now: "
          f"{t_dec1 / t_dec2:.2f}x)")
    print(f"  convert, 1 worker (in process)  {fps(t_one):8.1f}   ratio to decode {t_one / t_dec1:.2f}x "
          f"wall, {c_one / c_dec1:.2f}x CPU (goal <= 1.5x)")
    if baseline is not None:
        print(f"  baseline {args.baseline}, 1 worker {fps(t_base):8.1f}   ratio to decode "
              f"{t_base / t_dec1:.2f}x wall, {c_base / c_dec1:.2f}x CPU")
    print(f"  convert, 2 workers (dask)       {fps(t_two):8.1f}   speed-up {t_one / t_two:.2f}x "
          f"(goal >= 1.8x); cluster start {t_start:.1f} s not included")
    print(f"  CPU per frame: decode {1e3 * c_dec1 / n_frames:.1f} ms, convert 1 worker "
          f"{1e3 * c_one / n_frames:.1f} ms, 2 workers {1e3 * c_two / n_frames:.1f} ms (workers only; "
          f"2-worker CPU / 1-worker CPU = {c_two / c_one:.2f}: the speed-up free cores would give is "
          f"~{2 * c_one / c_two:.2f}x)")
    print(f"  readers alone (checked decode into block buffers, no Zarr): {c_read / c_dec1:.3f}x "
          f"decode CPU; without the PNG CRC pre-check {c_read_nocrc / c_dec1:.3f}x")
    print(f"  convert --workers 2, cold       {fps(t_two_cold):8.1f}   ({t_two_cold:.2f} s incl. cluster start)")
    print(f"  two-worker store byte-identical to one-worker store: {same}")

    from vo_data.report import store_summary

    s = store_summary(str(out / "one.zarr"))
    per: dict[str, list[int]] = {}
    for tr in s["trajectories"]:
        for name, a in tr["arrays"].items():
            e = per.setdefault(name, [0, 0, 0])
            e[0] += a["nbytes"]
            e[1] += a["nbytes_stored"]
            e[2] += a["shape"][0]
    print("\nbytes per frame (store)          raw        stored   ratio  codecs")
    for name, (nb, st, n) in sorted(per.items()):
        codecs = s["trajectories"][0]["arrays"][name]["codecs"]
        print(f"  {name:12s}          {nb / n:12.0f} {st / n:12.0f}  {nb / st:6.2f}  {','.join(codecs)}")
    tot_raw = sum(v[0] for v in per.values()) / n_frames
    tot_st = sum(v[1] for v in per.values()) / n_frames
    print(f"  {'all':12s}          {tot_raw:12.0f} {tot_st:12.0f}  {tot_raw / tot_st:6.2f}")
    png = {k: sum(Path(p).stat().st_size for p in v) / max(len(v), 1) for k, v in files.items()}
    print("  raw PNGs per file: " + ", ".join(f"{k} {v:.0f}" for k, v in png.items())
          + f"; store / PNG bytes per frame = {tot_st / sum(png.values()):.2f}")

    print("\npeak memory")
    print(f"  in-process convert: tracemalloc peak {py_peak / 1e6:.1f} MB "
          f"(one {args.chunk_frames}-frame block of all arrays = "
          f"{args.chunk_frames * tot_raw / 1e6:.1f} MB)")
    print(f"  max RSS: this process {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB; "
          f"dask workers " + ", ".join(f"{v:.0f} MB" for v in worker_rss.values()))

    if args.codecs:
        bench_codecs(str(out / "one.zarr"), args.chunk_frames)
    if not args.keep:
        shutil.rmtree(out)
    else:
        print(f"\nstores kept in {out}")


if __name__ == "__main__":
    main()
