"""Re-render speed and memory: ms per 640x640 output frame against a remap floor, in the same run.

Prints
- the floor: what any backward-warp renderer must do per output frame at the least, two RGB
  ``cv2.remap`` (one per source) plus one float32 ``cv2.remap`` (depth), on the renderer's own maps;
- the renderer: :func:`vo_data.render.render_between` (splat, crack closing, two depth-tested
  backward warps, two RGB remaps, blend, hole fill) plus :func:`vo_data.render.frame_flow` (the
  flow to the next output frame), per interpolated frame, with a breakdown by step; its ratio to
  the floor (goal <= 5x) and the cost per output frame at 40 Hz (3 of 4 frames rendered, every
  frame gets a flow); one thread for both (the kernels are single-threaded: the stage runs in
  parallel over trajectories), as wall time and as the thread's CPU time (which other
  processes on a shared machine hardly disturb);
- the whole stage as a user runs it, ``vo-data upsample IN OUT --rate-hz R`` in a fresh process on
  stores of a 10- and a 26-frame 640 px fixture trajectory (decode, render, flow, compression,
  writes): (long - short) / (extra output frames), wall and CPU (all threads of the process),
  against the floor of the same run (goal <= 5x; see benchmarks/stage_timing.py);
- with ``--scaling``: two trajectories with ``--workers 1`` and ``--workers 2``, per output frame
  from a short and a long run so that dask's start-up cancels (the figure the 64-worker
  projection in docs/augment.md scales from);
- peak memory of `vo_data.stages.upsample.upsample` on a 50- and a 200-frame trajectory, each in
  a fresh process (max RSS and tracemalloc peak; goal: the same for both).

The frames timed are two fixture-scene views (ray-cast room with boxes: occlusions, depth edges)
0.1 s apart on a fast stretch of the trajectory; the memory runs use an analytic slanted plane
(cheap to make at any length).
Run: .venv/bin/python benchmarks/bench_upsample.py [--size 640 --repeat 5 --mem-size 160 --scaling]
Timings on a shared machine are noisy: compare ratios within one run.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

import stage_timing as st


CLOCK = time.perf_counter  # main() switches to time.thread_time for the one-thread figures


def best_ms(fn, repeat: int) -> float:
    fn()  # warm (numba caches, OpenCV buffers)
    times = []
    for _ in range(repeat):
        t = CLOCK()
        fn()
        times.append(CLOCK() - t)
    return min(times) * 1e3


def time_renderer(size: int, repeat: int, t0_s: float) -> dict[str, float]:
    from vo_data import geometry as g
    from vo_data import render as r
    from vo_data.synth import fixture

    fx = fixture(0, "Fixture", 0, size)
    K = fx.K
    T0, T1 = fx.pose_at(t0_s), fx.pose_at(t0_s + 0.1)
    (rgb0, d0), (rgb1, d1) = fx.render(T0), fx.render(T1)
    s0, s1 = r.SourceFrame(rgb0, d0, T0), r.SourceFrame(rgb1, d1, T1)
    stamp = np.array([0.0, 0.1])
    out, idx = r.output_timeline(stamp, 40.0)
    poses = r.interpolate_poses(np.stack([T0, T1]), stamp, out, idx)
    alphas, targets = idx[1:4], poses[1:4]

    frames = [r.render_between(s0, s1, a, T, K) for a, T in zip(alphas, targets)]
    res: dict[str, float] = {}
    res["render_ms"] = np.mean([best_ms(lambda a=a, T=T: r.render_between(s0, s1, a, T, K), repeat)
                                for a, T in zip(alphas, targets)])
    f0, f1 = frames[0], frames[1]
    res["flow_ms"] = best_ms(lambda: r.frame_flow(f0.depth_m, f0.valid, targets[0], f1.depth_m,
                                                  targets[1], K), repeat)
    # steps of one frame (the middle one)
    T = targets[1]
    T_t0, T_t1 = g.relative_pose(T0, T), g.relative_pose(T1, T)
    res["splat_ms"] = best_ms(lambda: r.splat_target_depth([d0, d1], [T_t0, T_t1], K), repeat)
    dt = r.splat_target_depth([d0, d1], [T_t0, T_t1], K)
    res["warp_ms"] = 2 * best_ms(lambda: r.warp_maps(dt, d0, K, g.invert_se3(T_t0)), repeat)
    mx0, my0, _, ok0 = r.warp_maps(dt, d0, K, g.invert_se3(T_t0))
    mx1, my1, _, _ = r.warp_maps(dt, d1, K, g.invert_se3(T_t1))

    def floor():
        cv2.remap(rgb0, mx0, my0, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        cv2.remap(rgb1, mx1, my1, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        cv2.remap(d0, mx0, my0, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    res["floor_ms"] = best_ms(floor, repeat)
    res["holes_pct"] = 100.0 * float(np.mean([1.0 - f.valid.mean() for f in frames]))
    res["valid_src0_pct"] = 100.0 * float(ok0.mean())
    return res


def write_plane_store(url: Path, frames: int, size: int) -> str:
    """A 10 Hz store of a camera gliding over a textured slanted plane (analytic, any length)."""
    from vo_data import geometry as g
    from vo_data import store

    root = store.create_store(str(url))
    K = g.intrinsics_matrix(size, size)
    u, v = g.pixel_grid(size, size)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    normal = np.array([0.1, -0.3, -1.0]) / np.linalg.norm([0.1, -0.3, -1.0])
    t = np.arange(frames) / 10.0
    T = g.se3(np.stack([np.eye(3)] * frames), np.stack([0.8 * np.sin(t), 0.3 * t, 0.5 * t], axis=-1))
    group = store.begin_trajectory(root, "Plane/Data_easy/P000", {
        "rate_hz": 10.0, "width": size, "height": size, "K": K.tolist(), "camera": "lcam_front",
        "world_frame": "ned", "camera_axes": "opencv", "source": "bench plane"},
        store.base_arrays(frames, size, size))
    chunk = group["rgb"].chunks[0]
    for start in range(0, frames, chunk):
        stop = min(start + chunk, frames)
        rgb = np.empty((stop - start, size, size, 3), np.uint8)
        depth = np.empty((stop - start, size, size), np.float32)
        for j, i in enumerate(range(start, stop)):
            dirs = rays @ T[i, :3, :3].T
            lam = (-(60.0 + 0.0) - normal @ T[i, :3, 3]) / (dirs @ normal)
            p = T[i, :3, 3] + lam[..., None] * dirs
            c = 127.5 + 100 * np.sin(0.7 * p[..., 0]) * np.cos(0.6 * p[..., 1])
            rgb[j] = np.clip(np.stack([c, 255 - c, 0.5 * c + 50], axis=-1), 0, 255).astype(np.uint8)
            depth[j] = lam
        store.write_frames(group["rgb"], start, rgb)
        store.write_frames(group["depth_m"], start, depth)
        fstop = min(stop, frames - 1)
        if fstop > start:
            store.write_frames(group["flow_px"], start, np.zeros((fstop - start, size, size, 2), np.float32))
            store.write_frames(group["flow_mask"], start, np.zeros((fstop - start, size, size), np.uint8))
    store.write_frames(group["T_world_cam"], 0, T)
    store.write_frames(group["stamp_s"], 0, t)
    store.mark_complete(group)
    return str(url)


def child_memory(src: str, out: str) -> None:
    """Runs in a fresh process: upsample one store, print peak memory as JSON."""
    from vo_data.stages.upsample import UpsampleConfig, upsample

    warm = write_plane_store(Path(out).with_name(f"warm_in_{Path(out).name}"), 3, 16)
    upsample(warm, Path(out).with_name(f"warm_out_{Path(out).name}"), UpsampleConfig(rate_hz=40.0),
             show_progress=False)  # imports and compiled kernels outside the measurement
    tracemalloc.start()
    t = time.perf_counter()
    report = upsample(src, out, UpsampleConfig(rate_hz=40.0), show_progress=False)
    wall = time.perf_counter() - t
    peak = tracemalloc.get_traced_memory()[1]
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"frames_out": report.outcomes[0].frames, "tracemalloc_peak_mb": peak / 2**20,
                      "max_rss_mb": rss_kb / 1024, "wall_s": wall}))


def measure_memory(frames: list[int], size: int) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in frames:
            src = write_plane_store(Path(tmp) / f"in{n}.zarr", n, size)
            res = subprocess.run([sys.executable, __file__, "--child", src, str(Path(tmp) / f"out{n}.zarr")],
                                 capture_output=True, text=True, check=True)
            rows.append({"frames_in": n, **json.loads(res.stdout.strip().splitlines()[-1])})
    return rows


def time_stage(folder: Path, size: int, frames: tuple[int, int], rates: list[float],
               repeat: int, checkout: Path | None = None) -> dict[float, st.PerItem]:
    """Per output frame of `vo-data upsample` at each rate: (long - short) / extra output frames
    (of the ``vo_data`` in ``checkout`` when given)."""
    from vo_data.render import output_timeline

    stores = {n: st.fixture_store(folder, n, size) for n in frames}
    res = {}
    for rate in rates:
        counts = {n: len(output_timeline(np.arange(n) / 10.0, rate)[0]) for n in frames}
        runs = {n: st.run_cli(["upsample", stores[n], str(folder / f"out{n}.zarr"), "--rate-hz", f"{rate:g}"],
                              [(str(folder / f"out{n}.zarr"), None)], repeat, checkout) for n in frames}
        res[rate] = st.per_item(runs[frames[0]], runs[frames[1]], counts[frames[1]] - counts[frames[0]])
    return res


def scaling_line(folder: Path, size: int, frames: tuple[int, int], repeat: int) -> str:
    """`vo-data upsample --rate-hz 40` of two-trajectory stores with 1 and with 2 workers, per output
    frame from a short and a long run."""
    def run(n: int, workers: int) -> st.Run:
        src = st.fixture_store(folder, n, size, trajectories=2)
        out = str(folder / f"out_scaling{n}.zarr")
        return st.run_cli(["upsample", src, out, "--rate-hz", "40", "--workers", str(workers)], [(out, None)],
                          repeat)

    return st.scaling(run, *frames, per_source=4, unit="output frame")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=640, help="image size of the timed frames (px)")
    ap.add_argument("--repeat", type=int, default=5, help="timed repeats (best of)")
    ap.add_argument("--t0", type=float, default=7.8, help="fixture time of the first source frame (s)")
    ap.add_argument("--mem-size", type=int, default=160, help="image size of the memory runs (px)")
    ap.add_argument("--mem-frames", type=int, nargs="+", default=[50, 200], help="source frames")
    ap.add_argument("--stage-frames", type=int, nargs=2, default=[10, 26], metavar=("SHORT", "LONG"),
                    help="source frames of the two whole-stage trajectories (both long enough that "
                         "what a process pays once cancels; 4 against 10 varied by 2x between runs)")
    ap.add_argument("--rates", type=float, nargs="+", default=[40.0, 20.0], help="whole-stage output rates")
    ap.add_argument("--stage-repeat", type=int, default=3, help="whole-stage runs per command (best of)")
    ap.add_argument("--scaling", action="store_true", help="also time 2 trajectories with 1 and 2 workers")
    ap.add_argument("--scaling-frames", type=int, nargs=2, default=[10, 26], metavar=("SHORT", "LONG"),
                    help="source frames per scaling trajectory, short and long run")
    ap.add_argument("--no-memory", action="store_true", help="skip the peak-memory runs")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="another checkout whose whole stage is timed in the same run, for comparison")
    ap.add_argument("--data", type=Path, default=None,
                    help="folder for the generated stores (kept and reused; default: a temporary one)")
    ap.add_argument("--child", nargs=2, metavar=("SRC", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child_memory(*args.child)
        return

    print(f"== re-render, {args.size}x{args.size}, fixture views 0.1 s apart at t = {args.t0} s "
          f"(best of {args.repeat}; one thread: the kernels are single-threaded and OpenCV is set "
          "to one thread, so floor and renderer compare like for like)")
    global CLOCK
    cv2.setNumThreads(1)
    for clock, what in ((time.perf_counter, "wall time (noisy on a shared machine)"),
                        (time.thread_time, "CPU time of the thread (hardly disturbed by other load)")):
        CLOCK = clock
        r = time_renderer(args.size, args.repeat, args.t0)
        per_frame = r["render_ms"] + r["flow_ms"]
        per_out_40 = 0.75 * r["render_ms"] + r["flow_ms"]
        print(f"-- {what}")
        print(f"floor (2 RGB remap + 1 float32 remap)  {r['floor_ms']:7.2f} ms")
        print(f"render_between                         {r['render_ms']:7.2f} ms  "
              f"(splat+cracks {r['splat_ms']:.2f}, 2 warps {r['warp_ms']:.2f})")
        print(f"frame_flow                             {r['flow_ms']:7.2f} ms")
        print(f"per interpolated frame                 {per_frame:7.2f} ms  = {per_frame / r['floor_ms']:.2f}x "
              f"floor (goal <= 5x)")
        print(f"per output frame at 40 Hz (3/4 drawn)  {per_out_40:7.2f} ms  = {per_out_40 / r['floor_ms']:.2f}x floor")
    print(f"holes {r['holes_pct']:.3f} % of the pixels of the interpolated frames")
    floor_cpu = r["floor_ms"]  # the last pass above measured thread CPU time
    CLOCK = time.perf_counter
    floor_wall = time_renderer(args.size, args.repeat, args.t0)["floor_ms"]

    with tempfile.TemporaryDirectory() as tmp:
        folder = args.data or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        short, long = args.stage_frames
        print(f"== whole stage: `vo-data upsample IN OUT --rate-hz R`, fresh process, fixture stores of "
              f"{short} and {long} source frames at {args.size} px, best of {args.stage_repeat}, "
              f"{st.load()} on {st.cpu_count()} cores")
        print(f"floor per output frame (2 RGB + 1 float32 cv2.remap, one thread): wall {floor_wall:.2f} ms, "
              f"thread CPU {floor_cpu:.2f} ms")
        for label, checkout in [("this checkout", None)] + ([(f"baseline {args.baseline}", args.baseline)]
                                                              if args.baseline else []):
            print(f"-- {label}")
            for rate, p in time_stage(folder, args.size, (short, long), args.rates, args.stage_repeat,
                                      checkout).items():
                print(f"{rate:4g} Hz: {p.wall_ms:6.1f} ms wall = {p.wall_ms / floor_wall:4.2f}x floor (goal <= 5x), "
                      f"{p.cpu_ms:6.1f} ms CPU = {p.cpu_ms / floor_cpu:4.2f}x | per output frame over "
                      f"{p.extra} extra frames (runs {p.short.wall_s:.2f} / {p.long.wall_s:.2f} s wall, "
                      f"{p.short.cpu_s:.2f} / {p.long.cpu_s:.2f} s CPU), {st.load()}")
        if args.scaling:
            print(scaling_line(folder, args.size, args.scaling_frames, args.stage_repeat))

    if not args.no_memory:
        print(f"== peak memory of `upsample` to 40 Hz, {args.mem_size}x{args.mem_size}, fresh process each")
        for row in measure_memory(args.mem_frames, args.mem_size):
            print(f"{row['frames_in']:5d} source -> {row['frames_out']:5d} output frames: max RSS "
                  f"{row['max_rss_mb']:7.1f} MB, tracemalloc peak {row['tracemalloc_peak_mb']:6.2f} MB, "
                  f"{row['wall_s']:.1f} s ({row['wall_s'] / row['frames_out'] * 1e3:.1f} ms/frame incl. I/O)")


if __name__ == "__main__":
    main()
