"""Benchmark: motion blur and gamma noise per frame, against taps x cv2.remap measured in the same run.

Prints
- kernels, on a synthetic frame: ms per frame for blur (grey and RGB), exposure motion, noise, the
  blur's ratio to its floor (the same number of ``cv2.remap`` calls on the same float32 linear
  image with the same map type, nothing else; goal <= 1.5x), and peak memory;
- the whole stage as a user runs it, ``vo-data augment STORE --regime all`` in a fresh process on
  stores of a 10- and a 26-frame 640 px fixture trajectory (decode, exposure motion, blur, noise,
  compression, writes of all three streams): (long - short) / (extra source frames), wall and CPU
  (all threads), against the floor of the same run, summed over the same frames: ``taps``
  single-channel float32 bilinear ``cv2.remap`` with ``taps = 1 + ceil(L / 0.5 px)``, ``L`` the
  99th percentile of the frame's flow magnitude x exposure x rate, plus one noise pass (drawing the
  frame's float32 standard normals with numpy's default generator); goal <= 3x;
- with ``--in-process``: also the stage function (``vo_data.stages.augment.augment``) over the
  same two stores in one process per checkout, each timed as the best of ``--stage-repeat`` runs
  after a warm-up (wall and process CPU, all threads): without the ~1.4 s of a fresh process's
  imports, whose variance under load swamps the few hundred ms the extra frames cost;
- with ``--scaling``: two trajectories with ``--workers 1`` and ``--workers 2``, per frame from a
  short and a long run (so the dask cluster's start-up cancels).

    .venv/bin/python benchmarks/bench_augment.py [--size 640] [--flow-px 48] [--repeats 10] [--scaling]
"""

from __future__ import annotations

import argparse
import math
import resource
import statistics
import tempfile
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

from vo_data.blur import (exposure_motion, motion_blur, motion_blur_grey, motion_blur_linear, tap_count,
                          to_linear)
from vo_data.noise import frame_rng, gamma_noise

import stage_timing as st


def _timed(fn, repeats: int) -> float:
    """Median wall time of ``fn()`` in ms (one warm-up call)."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def _interleaved(fns, repeats: int) -> list[float]:
    """Median wall times (ms) of several functions timed in alternation (drift hits all alike)."""
    for fn in fns:
        fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for k, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return [1e3 * statistics.median(t) for t in times]


def _scene(size: int, flow_px: float, seed: int = 0):
    """A textured RGB frame and forward-motion-like flows (radial, growing to ``flow_px`` at the corners)."""
    rng = np.random.default_rng(seed)
    rgb = cv2.GaussianBlur(rng.integers(0, 256, (size, size, 3), dtype=np.uint8), (0, 0), 2.0)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    c = (size - 1) / 2
    radial = np.stack([xx - c, yy - c], axis=-1) / (c * np.sqrt(2))
    flow_next = (radial * flow_px).astype(np.float32)
    flow_prev = (radial * flow_px * 0.9).astype(np.float32)
    return rgb, flow_prev, flow_next


def stage_floor(url: str, frames: range, exposure_s: float, repeats: int) -> tuple[float, float, int]:
    """The issue's floor summed over ``frames`` of the store's trajectory: (wall ms, thread CPU ms,
    taps), each frame's taps remaps and normals timed as the best of ``repeats``."""
    import zarr

    g = zarr.open_group(f"{url}/{st.KEY}", mode="r")
    rate = float(g.attrs["rate_hz"])
    t = g["rgb"].shape[0]
    wall = cpu = 0.0
    total_taps = 0
    for i in frames:
        flow = np.asarray(g["flow_px"][min(i, t - 2)])
        length = float(np.percentile(np.hypot(flow[..., 0], flow[..., 1]), 99)) * exposure_s * rate
        taps = 1 + math.ceil(length / 0.5)
        total_taps += taps
        linear = to_linear(cv2.cvtColor(np.asarray(g["rgb"][i]), cv2.COLOR_RGB2GRAY), 2.2)
        h, w = linear.shape
        grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32)), -1)
        sample_map = grid + np.float32(0.3) * flow * np.float32(exposure_s * rate)
        dst = np.empty_like(linear)

        def floor() -> None:
            for _ in range(taps):
                cv2.remap(linear, sample_map, None, cv2.INTER_LINEAR, dst=dst, borderMode=cv2.BORDER_REPLICATE)
            np.random.default_rng(i).standard_normal((h, w), dtype=np.float32)

        floor()
        best_wall = best_cpu = math.inf
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.thread_time()
            floor()
            best_wall = min(best_wall, time.perf_counter() - t0)
            best_cpu = min(best_cpu, time.thread_time() - c0)
        wall += best_wall * 1e3
        cpu += best_cpu * 1e3
    return wall, cpu, total_taps


def whole_stage(args) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.data or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        short, long = args.stage_frames
        stores = {n: st.fixture_store(folder, n, args.stage_size) for n in (short, long)}
        print(f"== whole stage: `vo-data augment STORE --regime all --exposure-ms {args.exposure_ms:g}`, "
              f"fresh process, fixture stores of {short} and {long} frames (10 Hz) at {args.stage_size} px, "
              f"best of {args.stage_repeat}, {st.load()} on {st.cpu_count()} cores")
        def per_frame(checkout: Path | None) -> st.PerItem:
            runs = {n: st.run_cli(["augment", str(folder / f"work{n}.zarr"), "--regime", "all",
                                   "--exposure-ms", f"{args.exposure_ms:g}"],
                                  [(str(folder / f"work{n}.zarr"), stores[n])], args.stage_repeat, checkout)
                    for n in (short, long)}
            return st.per_item(runs[short], runs[long], long - short)

        results = [("this checkout", per_frame(None))]
        if args.baseline:
            results.append((f"baseline {args.baseline}", per_frame(args.baseline)))
        cv2.setNumThreads(1)
        f_wall, f_cpu, taps = stage_floor(stores[long], range(short, long), args.exposure_ms / 1e3, args.repeats)
        n = long - short
        f_wall, f_cpu = f_wall / n, f_cpu / n
        print(f"floor per source frame ({taps / n:.1f} taps x 1-channel float32 cv2.remap + standard normals, "
              f"one thread, frames {short}..{long - 1}): wall {f_wall:.2f} ms, thread CPU {f_cpu:.2f} ms")
        for label, p in results:
            print(f"{label}: augment, all three streams: {p.wall_ms:6.1f} ms wall = {p.wall_ms / f_wall:4.2f}x "
                  f"floor (goal <= 3x), {p.cpu_ms:6.1f} ms CPU = {p.cpu_ms / f_cpu:4.2f}x | per source frame "
                  f"(runs {p.short.wall_s:.2f} / {p.long.wall_s:.2f} s wall, {p.short.cpu_s:.2f} / "
                  f"{p.long.cpu_s:.2f} s CPU)")
        if args.in_process:
            for label, checkout in [("this checkout", None)] + ([(f"baseline {args.baseline}", args.baseline)]
                                                                 if args.baseline else []):
                p = _in_process(stores[short], stores[long], long - short, args.stage_repeat, folder, checkout)
                print(f"{label}: augment() in-process, all three streams: {p.wall_ms:6.1f} ms wall = "
                      f"{p.wall_ms / f_wall:4.2f}x floor, {p.cpu_ms:6.1f} ms CPU = {p.cpu_ms / f_cpu:4.2f}x | per "
                      f"source frame (runs {p.short.wall_s:.3f} / {p.long.wall_s:.3f} s wall, "
                      f"{p.short.cpu_s:.3f} / {p.long.cpu_s:.3f} s CPU), {st.load()}")
        if args.scaling:
            def run(frames: int, workers: int) -> st.Run:
                src = st.fixture_store(folder, frames, args.stage_size, trajectories=2)
                work = str(folder / f"work_scaling{frames}.zarr")
                return st.run_cli(["augment", work, "--regime", "all", "--workers", str(workers)],
                                  [(work, src)], args.stage_repeat)

            print(st.scaling(run, *args.scaling_frames))


def _in_process(short_url: str, long_url: str, extra: int, repeat: int, folder: Path,
                checkout: Path | None) -> st.PerItem:
    """(long - short) / extra of the stage function, timed in a fresh process of ``checkout``."""
    import json
    import os
    import subprocess
    import sys

    env = None if checkout is None else {**os.environ, "PYTHONPATH": str(Path(checkout).resolve())}
    out = subprocess.run([sys.executable, __file__, "--in-process-worker", short_url, long_url, str(folder),
                          str(repeat)], capture_output=True, text=True, check=True, env=env,
                         cwd=None if checkout is None else str(checkout))
    runs = json.loads(out.stdout.strip().splitlines()[-1])
    return st.per_item(st.Run(*runs["short"]), st.Run(*runs["long"]), extra)


def _in_process_worker(short_url: str, long_url: str, folder: str, repeat: int) -> None:
    """Best (wall s, CPU s) of ``repeat`` augment() runs on a fresh copy of each store, after one
    warm-up run; printed as JSON."""
    import json
    import shutil

    from vo_data.stages.augment import augment

    runs = {}
    for name, src in (("short", short_url), ("long", long_url)):
        work = str(Path(folder) / f"inproc_{name}.zarr")
        best = [math.inf, math.inf]
        for k in range(repeat + 1):
            shutil.rmtree(work, ignore_errors=True)
            shutil.copytree(src, work)
            w0, c0 = time.perf_counter(), time.process_time()
            augment(work, show_progress=False)
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            if k:
                best = [min(best[0], wall), min(best[1], cpu)]
        shutil.rmtree(work, ignore_errors=True)
        runs[name] = best
    print(json.dumps(runs))


def main() -> None:
    import sys

    if len(sys.argv) == 6 and sys.argv[1] == "--in-process-worker":
        _in_process_worker(sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5]))
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=640, help="frame side in pixels")
    ap.add_argument("--flow-px", type=float, default=48.0,
                    help="largest flow per frame interval in pixels (corners)")
    ap.add_argument("--rate-hz", type=float, default=10.0, help="frame rate of the flow")
    ap.add_argument("--exposure-ms", type=float, default=12.5, help="exposure time")
    ap.add_argument("--threads", type=int, default=1,
                    help="OpenCV threads (1 = how the augment stage runs each worker; 0 = OpenCV default)")
    ap.add_argument("--repeats", type=int, default=10, help="timed repeats (median)")
    ap.add_argument("--stage-size", type=int, default=640, help="frame side of the whole-stage stores")
    ap.add_argument("--stage-frames", type=int, nargs=2, default=[10, 26], metavar=("SHORT", "LONG"),
                    help="frames of the two whole-stage trajectories. Both span more than one 8-frame "
                         "chunk, so both take the block-to-block path and what a process pays once "
                         "cancels: with 4 frames (one block) against 10, a once-per-process cost only "
                         "the longer run paid landed in the difference (47-92 ms per frame where 10 "
                         "against 26 gives 30, load 1)")
    ap.add_argument("--stage-repeat", type=int, default=3, help="whole-stage runs per command (best of)")
    ap.add_argument("--in-process", action="store_true",
                    help="also time the stage function in one process per checkout (no start-up noise)")
    ap.add_argument("--scaling", action="store_true", help="also time 2 trajectories with 1 and 2 workers")
    ap.add_argument("--scaling-frames", type=int, nargs=2, default=[10, 26], metavar=("SHORT", "LONG"),
                    help="frames per scaling trajectory, short and long run")
    ap.add_argument("--no-kernels", action="store_true", help="whole stage only")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="another checkout whose whole stage is timed in the same run, for comparison")
    ap.add_argument("--data", type=Path, default=None,
                    help="folder for the generated stores (kept and reused; default: a temporary one)")
    args = ap.parse_args()
    if not args.no_kernels:
        kernels(args)
    whole_stage(args)


def kernels(args) -> None:
    if args.threads > 0:
        cv2.setNumThreads(args.threads)

    rgb, flow_prev, flow_next = _scene(args.size, args.flow_px)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    exposure_s = args.exposure_ms / 1e3
    motion = exposure_motion(flow_prev, flow_next, None, None, exposure_s, args.rate_hz)
    n = tap_count(float(np.hypot(motion[..., 0], motion[..., 1]).max()))
    print(f"frame {args.size}x{args.size}, max motion over the exposure "
          f"{np.hypot(motion[..., 0], motion[..., 1]).max():.2f} px -> {n} taps; "
          f"cv2 threads {cv2.getNumThreads()} (timings are noisy on shared cores)")

    tracemalloc.start()
    for interp_name, interp in (("linear", cv2.INTER_LINEAR), ("cubic", cv2.INTER_CUBIC)):
        for name, img in (("grey", grey), ("rgb", rgb)):
            linear = to_linear(img, 2.2)
            sample_map = (np.stack(np.meshgrid(np.arange(args.size, dtype=np.float32),
                                               np.arange(args.size, dtype=np.float32)), -1)
                          + 0.3 * motion).astype(np.float32)
            dst = np.empty_like(linear)

            def floor() -> None:
                for _ in range(n):
                    cv2.remap(linear, sample_map, None, interp, dst=dst, borderMode=cv2.BORDER_REPLICATE)

            t_floor, t_core, t_full = _interleaved(
                [floor, lambda: motion_blur_linear(linear, motion, interpolation=interp),
                 lambda: (motion_blur_grey if img.ndim == 2 else motion_blur)(img, motion, interpolation=interp)],
                args.repeats)
            print(f"blur {interp_name:6s} {name:4s}: {t_full:7.2f} ms/frame (linear-light core "
                  f"{t_core:6.2f}) | floor {n} x cv2.remap {t_floor:6.2f} ms | core/floor "
                  f"{t_core / t_floor:4.2f}x, with gamma {t_full / t_floor:4.2f}x (goal <= 1.5x)")
    t_motion = _timed(lambda: exposure_motion(flow_prev, flow_next, None, None, exposure_s,
                                              args.rate_hz), args.repeats)
    one_remap = _timed(lambda: cv2.remap(flow_next, motion + 0, None, cv2.INTER_LINEAR), args.repeats)
    print(f"exposure motion (both sides, flow inversion): {t_motion:6.2f} ms/frame "
          f"= {t_motion / one_remap:5.1f} x one 2-channel cv2.remap ({one_remap:.2f} ms)")
    blurred = motion_blur(grey, motion)
    t_noise = _timed(lambda: gamma_noise(blurred, 0.0125, 2.2, frame_rng(0, "bench", 0)), args.repeats)
    normal = _timed(lambda: np.random.default_rng(0).standard_normal(grey.shape, dtype=np.float32),
                    args.repeats)
    print(f"noise grey: {t_noise:6.2f} ms/frame = {t_noise / normal:4.2f} x drawing numpy's float32 "
          f"standard normals alone ({normal:.2f} ms; the pass draws its own from 16 raw bits per pixel)")
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak traced memory {peak / 2**20:.1f} MiB; peak RSS {rss_mb:.0f} MiB")


if __name__ == "__main__":
    main()
