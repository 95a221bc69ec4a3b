"""Benchmark of ``vo-rl headroom``: the whole command and one grid point, against the bare frontend.

Floor: a bare ``KLTFrontend`` running ``update`` on exactly the frames a grid point's play
processes (preloaded into memory, the same regime images, reset at each trajectory start), at that
point's parameters. That is the work no implementation can skip.

1. Kernel: one job (:func:`vo_rl.evaluation.headroom.run_job`: play with the env's reads, reward
   per update, columns written) against the floor of the same point, interleaved point by point so
   both see the same background load. Goal: job / bare <= 1.5.
2. Whole command: :func:`vo_rl.evaluation.headroom.headroom` over the grid (reads, every job, the
   report, the figures) with one worker, against the sum of the floors measured just before and
   just after it (their mean). Goal: command / bare <= 1.6.
3. A rerun of the command (every job reused): the report alone, in s.

Prints ms per update and peak RSS. Defaults (128 px, 8 grid points) take a minute on an idle
2-core machine; ``--size 640`` is TartanAirV2's resolution.

    .venv/bin/python benchmarks/bench_headroom.py [--size 128] [--frames 60] [--grid 10,40:7,15:0.5,2.0]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def build_store(root: Path, size: int, frames: int) -> str:
    from vo_data.stages.augment import AugmentConfig, augment
    from vo_data.stages.convert import ConvertConfig, convert
    from vo_data.synth.writer import SynthConfig, write_synth

    store = root / "store.zarr"
    write_synth(root / "raw", SynthConfig(env="Bench", trajectories=2, frames=frames, size=size,
                                          rate_hz=20.0, seed=0), progress=False)
    convert(root / "raw", store, ConvertConfig(rate_hz=20.0), show_progress=False)
    augment(store, AugmentConfig(), show_progress=False)
    return str(store)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--grid", default="10,40:7,15:0.5,2.0")
    args = ap.parse_args()

    import cv2
    import yaml

    from vo_data import store as vstore
    from vo_rl.evaluation.headroom import HeadroomConfig, headroom, make_job, parse_grid, run_job
    from vo_rl.frontend import KLTFrontend
    from vo_rl.rl.rollout import StaticController, play
    from vo_rl.rl.train import load_train_config
    from vo_rl.streams.splits import resolve_split

    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        store = build_store(root, args.size, args.frames)
        print(f"store: 2 x {args.frames} frames, {args.size} px, 20 Hz, built in {time.perf_counter() - t0:.1f} s")
        config = root / "train.yaml"
        config.write_text(yaml.safe_dump({"train": {"splits": {"train": [], "test": ["*"]}}}))
        tc = load_train_config(config, "train")
        refs = resolve_split([store], tc.splits, "test")
        points = parse_grid(args.grid)
        sched = play(refs, tc.env, 0, StaticController(points[0]))       # the frames a play processes
        rootg = vstore.open_store(store)
        frames = [(r["trajectory"], r["frame"], np.asarray(rootg[r["trajectory"]][f"images/{r['regime']}"][r["frame"]]))
                  for r in sched]
        fe = {r.key: KLTFrontend(tc.env.frontend, np.asarray(r.K)) for r in refs}

        def bare(p) -> float:
            t = time.perf_counter()
            for key, f, gray in frames:
                if f == 0:
                    fe[key].reset()
                fe[key].update(gray, p)
            return time.perf_counter() - t

        bare(points[0])  # warm-up: numba kernels
        n = len(frames)
        job_s = bare_s = 0.0
        for p in points:
            job = make_job(p, "bench", "grid", 20.0, refs, tc.env, 0, root / "kernel")
            t = time.perf_counter()
            run_job(job)
            job_s += time.perf_counter() - t
            bare_s += bare(p)
        print(f"kernel: job {1e3 * job_s / (n * len(points)):.2f} ms/update, bare frontend "
              f"{1e3 * bare_s / (n * len(points)):.2f} ms/update, ratio {job_s / bare_s:.2f} (goal <= 1.5)")

        floor_before = sum(bare(p) for p in points)
        cfg = HeadroomConfig(data=(store,), out=str(root / "out"), rates_hz=(20.0,), s=(1.0, 3.0), grid=args.grid,
                             references=(), config=str(config), workers=1)
        t = time.perf_counter()
        headroom(cfg, progress=False)
        cmd_s = time.perf_counter() - t
        floor_after = sum(bare(p) for p in points)
        floor = 0.5 * (floor_before + floor_after)
        print(f"command: {cmd_s:.1f} s for {len(points)} grid points x {n} updates "
              f"({1e3 * cmd_s / (n * len(points)):.2f} ms/update); bare frontend {floor:.1f} s; "
              f"ratio {cmd_s / floor:.2f} (goal <= 1.6)")
        t = time.perf_counter()
        headroom(cfg, progress=False)
        print(f"rerun (all jobs reused, report + figures only): {time.perf_counter() - t:.1f} s")
    rss = [resource.getrusage(w).ru_maxrss / 1024 for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    print(f"peak RSS: {rss[0]:.0f} MiB (this process), {rss[1]:.0f} MiB (children); load {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
