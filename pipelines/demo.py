"""`make demo`: the whole vo-adapt pipeline on fixture scenes, through the real command lines.

Each step is one `vo-data` / `vo-rl` invocation, exactly what a user would type; every stage is
resumable, so a rerun skips finished work. Outputs: data/demo/, runs/demo/, results/demo/ (table.md, table.csv, per-frame
records, plots, a contact sheet and a track-overlay video of the test trajectory, whose paths it
prints last).
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

from rich.console import Console
from rich.rule import Rule

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
DEMO = Path("data/demo")
RAW = DEMO / "raw"
SIZE = 128
FRAMES = 60
SEED = 0
RATES = (10, 20, 40)
TEST_TRAJ = "DemoTest/Data_easy/P000"
CONFIG = "configs/demo.yaml"
ENCODER = "runs/demo/encoder"
RUN = "runs/demo/rl"
PSO = "results/demo/pso.yaml"
RESULTS = "results/demo"
H5 = DEMO / "store_10hz.h5"
SHEET = f"{RESULTS}/preview_{TEST_TRAJ.replace('/', '_')}_40hz.png"
VIDEO = f"{RESULTS}/tracks_{TEST_TRAJ.replace('/', '_')}_20hz_blur.mp4"


def store(rate_hz: int) -> Path:
    return DEMO / f"store_{rate_hz}hz.zarr"


def steps() -> list[tuple[str, list[str]]]:
    """The demo as (title, argv) pairs, in order."""
    s10 = str(store(10))
    stores = [str(store(r)) for r in RATES]
    data = [a for st in stores for a in ("--data", st)]
    return [
        ("Fixture scenes in the TartanAirV2 layout (training environment)",
         ["vo-data", "synth", str(RAW), "--env", "DemoTrain", "--trajectories", "2",
          "--frames", str(FRAMES), "--size", str(SIZE), "--rate-hz", "10", "--seed", str(SEED)]),
        ("Fixture scenes (unseen test environment)",
         ["vo-data", "synth", str(RAW), "--env", "DemoTest", "--trajectories", "1",
          "--frames", str(FRAMES), "--size", str(SIZE), "--rate-hz", "10", "--seed", str(SEED + 1)]),
        ("Ingest raw trajectories into a chunked Zarr store (10 Hz)",
         ["vo-data", "convert", str(RAW), s10, "--workers", "2"]),
        ("Store summary", ["vo-data", "info", s10]),
        *[(f"Re-render at {r} Hz (spline/slerp poses, depth warp of both neighbours, blend)",
           ["vo-data", "upsample", s10, str(store(r)), "--rate-hz", str(r), "--workers", "2"])
          for r in (20, 40)],
        *[(f"Regime streams nominal / blur / blur_noise at {r} Hz",
           ["vo-data", "augment", str(store(r)), "--regime", "all", "--seed", str(SEED), "--workers", "2"])
          for r in RATES],
        *[(f"Frontend at fixed OpenVINS parameters, {regime} regime, 20 Hz",
           ["vo-rl", "track", str(store(20)), "--trajectory", TEST_TRAJ, "--regime", regime,
            "--fast-threshold", "20", "--patch-size", "15", "--ransac-px", "2.0"])
          for regime in ("nominal", "blur", "blur_noise")],
        ("Pretrain the image encoder (SAC on the surrogate contextual bandit), then freeze it",
         ["vo-rl", "pretrain-encoder", *stores, "--out", ENCODER, "--config", CONFIG]),
        *[(f"Cache frozen-encoder embeddings of every frame and regime at {r} Hz",
           ["vo-rl", "embed", str(store(r)), "--encoder", ENCODER]) for r in RATES],
        ("Train the adaptive policy with PPO (privileged critic), short demo run",
         ["vo-rl", "train", *data, "--config", CONFIG, "--out", RUN, "--encoder", ENCODER,
          "--resume"]),
        ("PSO baseline: one static parameter set optimised on the training split",
         ["vo-rl", "pso", *data, "--split", "train", "--config", CONFIG, "--out", PSO,
          "--budget", "24", "--particles", "6", "--workers", "2"]),
        ("Evaluate RL vs PSO vs OpenVINS defaults on the unseen test split",
         ["vo-rl", "evaluate", *data, "--split", "test", "--policy", RUN, "--policy", PSO,
          "--policy", "static:openvins", "--rates", *map(str, RATES), "--s", "1", "3",
          "--config", CONFIG, "--out", RESULTS, "--workers", "2"]),
        ("Export the 10 Hz store to one HDF5 file (h5py, gzip) and read it back into a store",
         ["vo-data", "export", s10, str(H5)]),
        ("HDF5 file -> store (checked like `vo-data validate` before each trajectory is complete)",
         ["vo-data", "convert", str(H5), str(DEMO / "store_10hz_from_h5.zarr")]),
        ("Contact sheet of the test trajectory at 40 Hz (RGB, depth, flow, mask, valid, regimes)",
         ["vo-data", "preview", str(store(40)), "--trajectory", TEST_TRAJ, "--out", SHEET]),
        ("Track-overlay video of the test trajectory, blur regime, 20 Hz, OpenVINS parameters",
         ["vo-rl", "track", str(store(20)), "--trajectory", TEST_TRAJ, "--regime", "blur",
          "--preset", "openvins_default", "--video", VIDEO]),
    ]


def main() -> int:
    console = Console()
    os.chdir(ROOT)
    DEMO.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    t_start = time.perf_counter()
    all_steps = steps()
    for i, (title, argv) in enumerate(all_steps, 1):
        console.print(Rule(f"[bold]{i}/{len(all_steps)}  {title}"))
        console.print(f"[dim]$ {shlex.join(argv)}[/dim]")
        t0 = time.perf_counter()
        rc = subprocess.call(argv, env=env)
        if rc != 0:
            console.print(f"[bold red]demo step failed (exit {rc}): {shlex.join(argv)}")
            return rc
        console.print(f"[green]done in {time.perf_counter() - t0:.1f} s")
    console.print(Rule(f"[bold green]demo finished in {time.perf_counter() - t_start:.0f} s"))
    console.print(f"contact sheet: {ROOT / SHEET}")
    console.print(f"overlay video: {ROOT / VIDEO}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
