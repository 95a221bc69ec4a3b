"""Fixture-scene rendering speed: ms per frame (render, flow, PNG encode) against cv2.remap.

Run: .venv/bin/python benchmarks/bench_synth.py [--size 640] [--frames 10]
The floor is one bilinear ``cv2.remap`` of an RGB image of the same size (the cheapest per-pixel
resampling a renderer must at least match); the figure is render time / floor time.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np


def _best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=640, help="square image size, px")
    ap.add_argument("--frames", type=int, default=10, help="frames to render")
    ap.add_argument("--rate-hz", type=float, default=10.0)
    args = ap.parse_args()

    from vo_data import tartanair as ta
    from vo_data.synth import fixture

    fx = fixture(0, "Bench", 0, args.size)
    fx.render_at(0.0)  # load textures, numba cache
    poses = fx.pose_at(np.arange(args.frames) / args.rate_hz)
    t = time.perf_counter()
    views = [fx.render(T) for T in poses]
    render_s = (time.perf_counter() - t) / args.frames
    t = time.perf_counter()
    flows = [fx.flow(poses[i], poses[i + 1], views[i][1], views[i + 1][1]) for i in range(args.frames - 1)]
    flow_s = (time.perf_counter() - t) / max(args.frames - 1, 1)
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        for i, (rgb, depth) in enumerate(views):
            ta.write_rgb(Path(d) / f"{i}.png", rgb)
            ta.write_depth(Path(d) / f"{i}_d.png", depth)
            if i < len(flows):
                ta.write_flow_png(Path(d) / f"{i}_f.png", *flows[i])
        encode_s = (time.perf_counter() - t) / args.frames

    img = views[0][0]
    v, u = np.mgrid[0:args.size, 0:args.size].astype(np.float32)
    mx, my = u + 0.37, v + 0.21
    floor_s = _best(lambda: cv2.remap(img, mx, my, cv2.INTER_LINEAR), 20)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"size {args.size}x{args.size}, {args.frames} frames")
    print(f"render      {render_s * 1e3:8.1f} ms/frame  ({render_s / floor_s:6.1f}x cv2.remap floor "
          f"{floor_s * 1e3:.2f} ms)")
    print(f"flow        {flow_s * 1e3:8.1f} ms/pair")
    print(f"png encode  {encode_s * 1e3:8.1f} ms/frame (rgb + depth + flow)")
    print(f"total       {(render_s + flow_s + encode_s) * 1e3:8.1f} ms/frame -> "
          f"{1 / (render_s + flow_s + encode_s):.1f} frames/s")
    print(f"peak RSS    {peak_mb:8.0f} MB")


if __name__ == "__main__":
    main()
