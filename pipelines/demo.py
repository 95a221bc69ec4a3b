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

from vo_data.config import read_yaml_mapping

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
CONFIG = "configs/demo.yaml"


def settings() -> dict:
    """The ``pipeline:`` section of configs/demo.yaml (the one place the demo's constants live)."""
    return read_yaml_mapping(ROOT / CONFIG)["pipeline"]


def store(p: dict, rate_hz: int) -> Path:
    return Path(p["data_dir"]) / f"store_{rate_hz}hz.zarr"


def steps(p: dict | None = None) -> list[tuple[str, list[str]]]:
    """The demo as (title, argv) pairs, in order."""
    p = p or settings()
    rates, seed, workers = list(p["rates_hz"]), int(p["seed"]), str(p["workers"])
    raw = str(Path(p["data_dir"]) / "raw")
    s10 = str(store(p, 10))
    stores = [str(store(p, r)) for r in rates]
    data = [a for st in stores for a in ("--data", st)]
    synth = ["--frames", str(p["frames"]), "--size", str(p["size"]), "--rate-hz", "10"]
    enc, run, results = p["encoder_dir"], p["run_dir"], p["results_dir"]
    pso = f"{results}/pso.yaml"
    h5 = str(Path(p["data_dir"]) / "store_10hz.h5")
    name = p["track_trajectory"].replace("/", "_")
    sheet, video = f"{results}/preview_{name}_40hz.png", f"{results}/tracks_{name}_20hz_blur.mp4"
    return [
        ("Fixture scenes in the TartanAirV2 layout (training environment)",
         ["vo-data", "synth", raw, "--env", "DemoTrain", "--trajectories", str(p["train_trajectories"]),
          *synth, "--seed", str(seed)]),
        ("Fixture scenes (unseen test environment)",
         ["vo-data", "synth", raw, "--env", "DemoTest", "--trajectories", str(p["test_trajectories"]),
          *synth, "--seed", str(seed + 1)]),
        ("Ingest raw trajectories into a chunked Zarr store (10 Hz)",
         ["vo-data", "convert", raw, s10, "--workers", workers]),
        ("Store summary", ["vo-data", "info", s10]),
        *[(f"Re-render at {r} Hz (spline/slerp poses, depth warp of both neighbours, blend)",
           ["vo-data", "upsample", s10, str(store(p, r)), "--rate-hz", str(r), "--workers", workers])
          for r in rates if r != 10],
        *[(f"Regime streams nominal / blur / blur_noise at {r} Hz",
           ["vo-data", "augment", str(store(p, r)), "--regime", "all", "--seed", str(seed), "--workers", workers])
          for r in rates],
        *[(f"Frontend at fixed OpenVINS parameters, {regime} regime, 20 Hz",
           ["vo-rl", "track", str(store(p, 20)), "--trajectory", p["track_trajectory"], "--regime", regime,
            "--fast-threshold", "20", "--patch-size", "15", "--ransac-px", "2.0"])
          for regime in ("nominal", "blur", "blur_noise")],
        ("Pretrain the image encoder (SAC on the surrogate contextual bandit), then freeze it",
         ["vo-rl", "pretrain-encoder", *stores, "--out", enc, "--config", CONFIG]),
        *[(f"Cache frozen-encoder embeddings of every frame and regime at {r} Hz",
           ["vo-rl", "embed", str(store(p, r)), "--encoder", enc]) for r in rates],
        ("Train the adaptive policy with PPO (privileged critic), short demo run",
         ["vo-rl", "train", *data, "--config", CONFIG, "--out", run, "--encoder", enc, "--resume"]),
        ("PSO baseline: one static parameter set optimised on the training split",
         ["vo-rl", "pso", *data, "--split", "train", "--config", CONFIG, "--out", pso,
          "--budget", str(p["pso"]["budget"]), "--particles", str(p["pso"]["particles"]), "--workers", workers]),
        ("Evaluate RL vs PSO vs OpenVINS defaults on the unseen test split",
         ["vo-rl", "evaluate", *data, "--split", "test", "--policy", run, "--policy", pso,
          "--policy", "static:openvins", "--rates", *map(str, rates), "--s", *map(str, p["s"]),
          "--config", CONFIG, "--out", results, "--workers", workers]),
        ("Export the 10 Hz store to one HDF5 file (h5py, gzip) and read it back into a store",
         ["vo-data", "export", s10, h5]),
        ("HDF5 file -> store (checked like `vo-data validate` before each trajectory is complete)",
         ["vo-data", "convert", h5, str(Path(p["data_dir"]) / "store_10hz_from_h5.zarr")]),
        ("Contact sheet of the test trajectory at 40 Hz (RGB, depth, flow, mask, valid, regimes)",
         ["vo-data", "preview", str(store(p, 40)), "--trajectory", p["track_trajectory"], "--out", sheet]),
        ("Track-overlay video of the test trajectory, blur regime, 20 Hz, OpenVINS parameters",
         ["vo-rl", "track", str(store(p, 20)), "--trajectory", p["track_trajectory"], "--regime", "blur",
          "--preset", "openvins_default", "--video", video]),
    ]


def main() -> int:
    console = Console()
    os.chdir(ROOT)
    p = settings()
    Path(p["data_dir"]).mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    t_start = time.perf_counter()
    all_steps = steps(p)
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
    name = p["track_trajectory"].replace("/", "_")
    # plain print: rich wraps long lines when stdout is not a terminal, splitting the paths
    print(f"contact sheet: {ROOT / p['results_dir'] / f'preview_{name}_40hz.png'}", flush=True)
    print(f"overlay video: {ROOT / p['results_dir'] / f'tracks_{name}_20hz_blur.mp4'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
