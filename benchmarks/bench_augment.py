"""Benchmark: motion blur and gamma noise per frame, against taps x cv2.remap measured in the same run.

Prints ms per frame for blur (grey and RGB), exposure motion, noise, the blur's ratio to its floor
(the same number of ``cv2.remap`` calls on the same float32 linear image with the same map type,
nothing else; goal <= 1.5x), and peak memory.

    .venv/bin/python benchmarks/bench_augment.py [--size 640] [--flow-px 48] [--repeats 10]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time
import tracemalloc

import cv2
import numpy as np

from vo_data.blur import exposure_motion, motion_blur, motion_blur_linear, tap_count, to_linear
from vo_data.noise import frame_rng, gamma_noise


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=640, help="frame side in pixels")
    ap.add_argument("--flow-px", type=float, default=48.0,
                    help="largest flow per frame interval in pixels (corners)")
    ap.add_argument("--rate-hz", type=float, default=10.0, help="frame rate of the flow")
    ap.add_argument("--exposure-ms", type=float, default=12.5, help="exposure time")
    ap.add_argument("--threads", type=int, default=1,
                    help="OpenCV threads (1 = how the augment stage runs each worker; 0 = OpenCV default)")
    ap.add_argument("--repeats", type=int, default=10, help="timed repeats (median)")
    args = ap.parse_args()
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
                 lambda: motion_blur(img, motion, interpolation=interp)], args.repeats)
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
    print(f"noise grey: {t_noise:6.2f} ms/frame = {t_noise / normal:4.2f} x drawing the normals "
          f"alone ({normal:.2f} ms)")
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak traced memory {peak / 2**20:.1f} MiB; peak RSS {rss_mb:.0f} MiB")


if __name__ == "__main__":
    main()
