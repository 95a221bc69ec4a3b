"""HDF5 export and import speed, size and memory, against floors measured in the same run.

Prints
- with ``--codecs``: every candidate HDF5 filter shipped with h5py (gzip 1/4/6/9 and lzf, each
  with and without the shuffle filter, and none) per array, on 8-frame blocks of a 640 px fixture
  trajectory written into an in-memory HDF5 file with the export's chunking (one frame per chunk):
  ratio, write (encode) and read (decode) MB/s in CPU time of this thread, min of 3. The figures
  behind :data:`vo_data.hdf5.FILTERS`;
- the whole commands, fastest of ``--repeat`` (wall and CPU time): the floor (read every array of
  the store: the decode no exporter avoids), `export --compression none` (floor + HDF5 writes),
  `export` with the chosen filters on one thread and on every core (ratio to the floor), reading the file back with
  plain h5py, `convert FILE.h5` (import, with its validation pass) against that read;
  bytes per frame of the store and of the file;
- peak memory (peak RSS of the command, VmHWM reset before it; tracemalloc peak) of export and of import on a short and a 4x longer
  trajectory, each in a fresh process (goal: the same for both).

The store is a fixture trajectory rendered with `vo-data synth`, converted and augmented (all
regime streams), cached under data/bench/.
Run: .venv/bin/python benchmarks/bench_export.py [--size 640 --frames 24 --codecs]
Timings on a shared machine are noisy: compare ratios within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_convert import ensure_raw  # noqa: E402  (the same cached fixture renders)

CANDIDATES = ["none", "lzf", "shuffle+lzf"] + [f"{s}gzip-{lv}" for s in ("", "shuffle+") for lv in (1, 4, 6, 9)]
ARRAYS = ("rgb", "depth_m", "flow_px", "flow_mask", "images/blur_noise")


def _cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def ensure_store(data: Path, size: int, frames: int) -> str:
    """A converted and augmented store of one fixture trajectory (cached)."""
    from vo_data import store
    from vo_data.stages.augment import augment
    from vo_data.stages.convert import convert

    raw = ensure_raw(data, 1, frames, size)
    url = data / f"store_{size}px_1x{frames}.zarr"
    if url.exists():
        root = store.open_store(str(url))
        keys = store.list_trajectories(root)
        if keys and all(store.is_array_complete(root[keys[0]], f"images/{r}") for r in ("nominal", "blur", "blur_noise")):
            return str(url)
        shutil.rmtree(url)
    convert(raw, url, show_progress=False)
    augment(url, show_progress=False)
    return str(url)


def bench_codecs(url: str, block_frames: int) -> None:
    import h5py

    from vo_data import hdf5, store

    root = store.open_store(url)
    grp = root[store.list_trajectories(root)[0]]
    print(f"\n== HDF5 filters on {block_frames}-frame blocks of {grp.path}, one frame per chunk "
          "(ratio; write and read MB/s of CPU time, one thread, min of 3)")
    for name in ARRAYS:
        block = np.ascontiguousarray(grp[name][:block_frames])
        mb = block.nbytes / 1e6
        chosen = str(hdf5.filter_for(name, block.dtype))
        print(f"  {name} {block.dtype} {block.shape}, chosen: {chosen}")
        rows = []
        for spec in CANDIDATES:
            flt = hdf5.parse_filter(spec)
            t_w = t_r = np.inf
            for _ in range(3):
                with h5py.File(f"mem-{spec}", "w", driver="core", backing_store=False) as f:
                    t = time.process_time()
                    ds = f.create_dataset("a", data=block, chunks=(1,) + block.shape[1:], **flt.dataset_kwargs())
                    f.flush()
                    t_w = min(t_w, time.process_time() - t)
                    stored = ds.id.get_storage_size()
                    t = time.process_time()
                    back = ds[()]
                    t_r = min(t_r, time.process_time() - t)
                    assert np.array_equal(back, block)
            rows.append((spec, block.nbytes / stored, mb / t_w, mb / t_r))
        for spec, ratio, w, r in sorted(rows, key=lambda x: -x[1]):
            mark = " <-" if spec == chosen else ""
            print(f"    {spec:16s} ratio {ratio:7.2f}  write {w:7.0f} MB/s  read {r:7.0f} MB/s{mark}")


def read_store(url: str) -> int:
    """Decode every array of every trajectory, chunk by chunk (the export's floor)."""
    from vo_data import store

    root = store.open_store(url)
    n = 0
    for key in store.list_trajectories(root):
        for _, arr in store.arrays(root[key]):
            c = int(arr.chunks[0])
            for s in range(0, arr.shape[0], c):
                n += np.asarray(arr[s:s + c]).nbytes
    return n


def read_h5(path: Path) -> int:
    """Read every dataset with plain h5py, frame block by frame block."""
    import h5py

    n = 0
    with h5py.File(path, "r") as f:
        names = []
        f.visititems(lambda k, o: names.append(k) if isinstance(o, h5py.Dataset) else None)
        for k in names:
            ds = f[k]
            for s in range(0, ds.shape[0], 8):
                n += ds[s:s + 8].nbytes
    return n


def timed(fn, repeat: int) -> tuple[float, float]:
    """(wall s, CPU s), fastest of ``repeat``."""
    best_w = best_c = np.inf
    for _ in range(repeat):
        t, c = time.perf_counter(), _cpu_s()
        fn()
        best_w, best_c = min(best_w, time.perf_counter() - t), min(best_c, _cpu_s() - c)
    return best_w, best_c


def bench_commands(url: str, repeat: int) -> None:
    from vo_data import store
    from vo_data.report import store_summary
    from vo_data.stages.export import ExportConfig, export
    from vo_data.stages.import_h5 import import_h5

    root = store.open_store(url)
    frames = sum(int(root[k]["stamp_s"].shape[0]) for k in store.list_trajectories(root))
    ncpu = len(os.sched_getaffinity(0))
    tmp = Path(tempfile.mkdtemp(prefix="bench_export_"))
    try:
        read_store(url)  # page cache warm

        def run_export(comp: str, name: str, threads: int = 0) -> None:
            (tmp / name).unlink(missing_ok=True)
            export(url, tmp / name, ExportConfig(compression=comp), threads=threads, show_progress=False)

        def run_import() -> None:
            shutil.rmtree(tmp / "back.zarr", ignore_errors=True)
            import_h5(tmp / "auto.h5", tmp / "back.zarr", show_progress=False)

        run_export("auto", "auto.h5")
        run_import()  # imports warm
        rows = {"floor: read the store": timed(lambda: read_store(url), repeat),
                "export --compression none": timed(lambda: run_export("none", "none.h5"), repeat),
                "export, 1 thread": timed(lambda: run_export("auto", "auto.h5", 1), repeat),
                f"export, {ncpu} threads": timed(lambda: run_export("auto", "auto.h5"), repeat),
                "read the file (plain h5py)": timed(lambda: read_h5(tmp / "auto.h5"), repeat),
                "convert FILE.h5 (import)": timed(run_import, repeat)}
        floor_w, floor_c = rows["floor: read the store"]
        read_w, read_c = rows["read the file (plain h5py)"]
        print(f"\n== whole commands on {url} ({frames} frames; fastest of {repeat}; ms per frame)")
        for label, (w, c) in rows.items():
            rel = f"{w / floor_w:5.2f}x wall, {c / floor_c:5.2f}x CPU of the store read"
            if label.startswith("convert"):
                rel += f"; {w / read_w:.2f}x wall, {c / read_c:.2f}x CPU of the file read"
            print(f"  {label:28s} {1e3 * w / frames:8.1f} wall {1e3 * c / frames:8.1f} CPU   {rel}")
        s = store_summary(url)["trajectories"][0]
        print("\n  bytes per frame        raw      store   HDF5 (chosen)  HDF5 none")
        import h5py

        with h5py.File(tmp / "auto.h5") as fa, h5py.File(tmp / "none.h5") as fn:
            key = s["key"]
            tot = [0, 0, 0, 0]
            for name, a in s["arrays"].items():
                n = a["shape"][0]
                vals = [a["nbytes"], a["nbytes_stored"], fa[key][name].id.get_storage_size(),
                        fn[key][name].id.get_storage_size()]
                tot = [x + v / s["frames"] for x, v in zip(tot, vals)]
                print(f"  {name:18s} " + " ".join(f"{v / n:10.0f}" for v in vals))
            print(f"  {'all':18s} " + " ".join(f"{v:10.0f}" for v in tot)
                  + f"   (file / store = {tot[2] / tot[1]:.2f}; file size {(tmp / 'auto.h5').stat().st_size / 1e6:.1f} MB)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def child_memory(src: str, out_dir: str) -> None:
    """Runs in a fresh process: export then import one store, print peak memory as JSON."""
    from vo_data.stages.export import export
    from vo_data.stages.import_h5 import import_h5

    out = Path(out_dir)
    res = {}
    for what, fn in (("export", lambda: export(src, out / "m.h5", show_progress=False)),
                     ("import", lambda: import_h5(out / "m.h5", out / "m.zarr", show_progress=False))):
        Path("/proc/self/clear_refs").write_text("5")  # reset the peak RSS (VmHWM) to the current RSS
        tracemalloc.start()
        fn()
        res[f"{what}_tracemalloc_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        res[f"{what}_rss_mb"] = _vm_hwm_mb()
    print(json.dumps(res))


def _vm_hwm_mb() -> float:
    """Peak resident memory of this process since the last reset (/proc/self/status VmHWM)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def bench_memory(frames: list[int], size: int) -> None:
    from bench_upsample import write_plane_store

    print(f"\n== peak memory, {size}x{size} plane trajectories, fresh process each")
    with tempfile.TemporaryDirectory() as d:
        for n in frames:
            src = write_plane_store(Path(d) / f"in{n}.zarr", n, size)
            out = Path(d) / f"o{n}"
            out.mkdir()
            r = subprocess.run([sys.executable, __file__, "--child", src, str(out)], capture_output=True,
                               text=True, check=True)
            row = json.loads(r.stdout.strip().splitlines()[-1])
            print(f"  {n:5d} frames: export peak RSS {row['export_rss_mb']:7.1f} MB (tracemalloc peak "
                  f"{row['export_tracemalloc_mb']:6.2f} MB); import peak RSS {row['import_rss_mb']:7.1f} MB "
                  f"(tracemalloc peak {row['import_tracemalloc_mb']:6.2f} MB)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=640, help="fixture image size, px")
    ap.add_argument("--frames", type=int, default=24, help="frames of the fixture trajectory")
    ap.add_argument("--repeat", type=int, default=3, help="runs per command (the fastest counts)")
    ap.add_argument("--codecs", action="store_true", help="also measure every candidate filter per array")
    ap.add_argument("--mem-size", type=int, default=160, help="image size of the memory runs, px")
    ap.add_argument("--mem-frames", type=int, nargs="+", default=[100, 400], help="frames of the memory runs")
    ap.add_argument("--data", type=Path, default=REPO / "data" / "bench", help="where fixture data is cached")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child_memory(*args.child)
        return
    url = ensure_store(args.data, args.size, args.frames)
    if args.codecs:
        bench_codecs(url, 8)
    bench_commands(url, args.repeat)
    bench_memory(args.mem_frames, args.mem_size)


if __name__ == "__main__":
    main()
