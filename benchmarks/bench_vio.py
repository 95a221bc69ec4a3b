"""One VIO step, the RL policy's decision and the motion initialiser against one frontend update,
in the same run, on a EuRoC-layout fixture.

- floor: the frontend alone (KLTFrontend.update with the EuRoC preset, undistorted RANSAC) per image;
- kernel: Vio.add_frame per keyframe (preintegration, smart factors rebuilt, fixed-lag update),
  for the qr (default) and cholesky solvers; ratio to the floor;
- RL in the loop: one decision of a `vo-rl train` run (the frozen encoder on the native
  752x480 image + the deterministic actor, the paper's [256, 256] sizes; a tiny 64-transition
  training, the cost does not depend on the weights), once per four frontend updates: per
  decision, per image (/ 4) and as a ratio to the floor; the whole RL run against the static one;
- the motion initialiser (`--init motion` on a fixture that moves from its first image): the
  solve per attempt, and the ATE;
- the whole command a user runs (`vo-rl vio STORE --trajectory KEY --policy ...`, subprocess),
  wall s and per image, for the static preset and for the RL run;
- ATE of each run (the figures are checked in tests/vo_rl/vio/), peak RSS.

Run: .venv/bin/python benchmarks/bench_vio.py [--duration-s 10]
Timings on a shared machine are noisy: compare ratios within one run, and quote `uptime`.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
KEY = "EuRoC/cam0/FX_01_fixture"


def _store(root: Path, fmt: str, **kw) -> str:
    from vo_data.stages.convert_real import convert_real
    from vo_data.synth.datasets import DatasetSynthConfig, write_dataset_synth

    url = root / "store.zarr"
    if not url.exists():
        write_dataset_synth(root / "raw", DatasetSynthConfig(fmt, **kw), progress=False)
        convert_real(root / "raw", str(url), show_progress=False)
    return str(url)


def _rl_run(root: Path) -> str:
    """A tiny `vo-rl train` run (64 transitions, the paper's network sizes) on a 64 px fixture store."""
    import torch
    import yaml

    from vo_data.stages.augment import AugmentConfig, augment
    from vo_data.stages.convert import ConvertConfig, convert
    from vo_data.synth.writer import SynthConfig, write_synth
    from vo_rl.encoder.model import ImageEncoder, save_encoder
    from vo_rl.rl.train import load_train_config, train

    run = root / "runs" / "rl"
    if (run / "model.zip").is_file():
        return str(run)
    store = root / "train.zarr"
    write_synth(root / "raw", SynthConfig(env="Fixture", trajectories=1, frames=16, size=64), progress=False)
    convert(root / "raw", store, ConvertConfig(rate_hz=10.0), show_progress=False)
    augment(store, AugmentConfig(), show_progress=False)
    torch.manual_seed(0)
    save_encoder(ImageEncoder(), root / "encoder")
    cfg = {"train": {"total_steps": 64, "n_envs": 1, "vec_env": "dummy", "device": "cpu", "checkpoint_every": 64,
                     "encoder": str(root / "encoder"), "splits": {"train": ["*"], "test": []},
                     "ppo": {"n_steps": 64, "batch_size": 32, "n_epochs": 1}}}
    (root / "train.yaml").write_text(yaml.safe_dump(cfg))
    train([str(store)], load_train_config(root / "train.yaml"), run, progress=False)
    return str(run)


def _command(url: str, policy: str, n_images: int, floor_ms: float, label: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "vo_rl.cli", "vio", url, "--trajectory", KEY, "--out", tmp,
                        "--quiet", "--policy", policy], check=True, stdout=subprocess.DEVNULL, env=env)
        wall = time.perf_counter() - t
    print(f"`vo-rl vio --policy {label}` command: {wall:.1f} s for {n_images} images "
          f"({wall / n_images * 1e3:.1f} ms/image, {wall / n_images * 1e3 / floor_ms:.1f}x the floor; "
          "includes start-up, imports, plot)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=10.0)
    args = ap.parse_args()
    from vo_rl.frontend import KLTFrontend, load_frontend_preset
    from vo_rl.vio.estimator import VioConfig
    from vo_rl.vio.policy import PolicyInLoop
    from vo_rl.vio.run import load_sequence, run_once

    print(f"load: {os.getloadavg()[0]:.2f} (1 min), {os.cpu_count()} cores")
    root = REPO / "data" / "bench" / "vio"
    url = _store(root / f"euroc_{args.duration_s:g}", "euroc", duration_s=args.duration_s, rest_s=1.5)
    seq = load_sequence(url, KEY)
    cfg, params = load_frontend_preset(REPO / "configs/frontend/euroc.yaml")
    imgs = seq.images[:]
    fe = KLTFrontend(cfg, seq.camera.K, seq.camera.undistort)
    fe.update(imgs[0], params)  # compile / load numba's cache outside the timing
    fe.reset()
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

    run = _rl_run(root / "rl")
    static = run_once(seq, params, VioConfig(init="rest"))
    t = time.perf_counter()
    rl = run_once(seq, PolicyInLoop(run, 4), VioConfig(init="rest"))
    rl_wall = time.perf_counter() - t
    d = rl.decision_ms
    print(f"RL decision (encoder {seq.camera.width}x{seq.camera.height} + actor): mean {d.mean():.2f} ms, "
          f"median {np.median(d):.2f} ms over {len(d)} decisions = {d.mean() / 4:.2f} ms/image at one "
          f"decision per 4 updates ({d.mean() / 4 / floor_ms:.2f}x the floor); RL frontend "
          f"{rl.frontend_ms_mean:.2f} ms/image vs static {static.frontend_ms_mean:.2f}; "
          f"{len(np.unique(rl.params_used, axis=0))} parameter sets; ATE {rl.ate.rmse_m * 100:.2f} cm "
          f"(static {static.ate.rmse_m * 100:.2f} cm); run_once {rl_wall:.1f} s")

    murl = _store(root / "euroc_moving_4", "euroc", duration_s=4.0)
    mseq = load_sequence(murl, KEY)
    m = run_once(mseq, params, VioConfig(init="motion"))
    mi = m.vio.motion_init
    print(f"motion init (4 s fixture moving from the first image): solve {mi.solve_s * 1e3:.0f} ms "
          f"({mi.keyframes} keyframes, {mi.landmarks} landmarks) = {mi.solve_s * 1e3 / floor_ms:.1f}x the floor, "
          f"once; scale +- {mi.scale_rel_std * 100:.1f} %; ATE {m.ate.rmse_m * 100:.2f} cm")

    _command(url, "static:dataset", len(imgs), floor_ms, "static:dataset")
    _command(url, f"RL={run}", len(imgs), floor_ms, "runs/rl")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB; load now "
          f"{os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    sys.exit(main())
