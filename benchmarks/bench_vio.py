"""One VIO step against one frontend update, in the same run, on a EuRoC-layout fixture.

- floor: the frontend alone (KLTFrontend.update with the EuRoC preset, undistorted RANSAC) per image;
- kernel: Vio.add_frame per keyframe (preintegration, smart factors rebuilt, fixed-lag update),
  for the qr (default) and cholesky solvers; ratio to the floor;
- the whole command a user runs (`vo-rl vio STORE --trajectory KEY`, subprocess), wall s and
  per image;
- ATE of each run (the figure is checked in tests/vo_rl/vio/test_vio.py), peak RSS.

Run: .venv/bin/python benchmarks/bench_vio.py [--duration-s 10]
Timings on a shared machine are noisy: compare ratios within one run.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
KEY = "EuRoC/cam0/FX_01_fixture"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=10.0)
    args = ap.parse_args()
    from vo_data.stages.convert_real import convert_real
    from vo_data.synth.datasets import DatasetSynthConfig, write_dataset_synth
    from vo_rl.frontend import KLTFrontend, load_frontend_preset
    from vo_rl.vio.estimator import VioConfig
    from vo_rl.vio.run import load_sequence, run_once

    root = REPO / "data" / "bench" / "vio"
    write_dataset_synth(root / "raw", DatasetSynthConfig("euroc", duration_s=args.duration_s, rest_s=1.5),
                        progress=False)
    url = str(root / "store.zarr")
    convert_real(root / "raw", url, show_progress=False)
    seq = load_sequence(url, KEY)
    cfg, params = load_frontend_preset(REPO / "configs/frontend/euroc.yaml")
    imgs = seq.images[:]
    fe = KLTFrontend(cfg, seq.camera.K, seq.camera.undistort)
    t = time.perf_counter()
    for im in imgs:
        fe.update(im, params)
    floor_ms = (time.perf_counter() - t) / len(imgs) * 1e3
    print(f"frontend update (floor): {floor_ms:.2f} ms/image over {len(imgs)} images")
    for solver in ("qr", "cholesky"):
        r = run_once(seq, params, VioConfig(init="rest", solver=solver))
        step = r.vio.step_s * 1e3
        print(f"VIO step [{solver:8s}]: mean {step.mean():.1f} ms, median {np.median(step):.1f} ms, "
              f"max {step.max():.1f} ms over {len(step)} keyframes = {step.mean() / floor_ms:.1f}x the "
              f"floor; ATE {r.ate.rmse_m * 100:.2f} cm")
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        subprocess.run([str(REPO / ".venv/bin/vo-rl"), "vio", url, "--trajectory", KEY, "--out", tmp, "--quiet"],
                       check=True, stdout=subprocess.DEVNULL)
        wall = time.perf_counter() - t
    print(f"`vo-rl vio` command: {wall:.1f} s for {len(imgs)} images ({wall / len(imgs) * 1e3:.1f} ms/image, "
          f"{wall / len(imgs) * 1e3 / floor_ms:.1f}x the floor; includes start-up, imports, plot)")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    sys.exit(main())
