"""`make demo`: the whole vo-adapt pipeline on fixture scenes, through the real command lines.

Each step is one `vo-data` / `vo-rl` invocation, exactly what a user would type; every stage is
resumable, so a rerun skips finished work. Outputs: data/demo/, runs/demo/, results/demo/ (table.md, table.csv, per-frame
records, plots, a contact sheet and a track-overlay video of the test trajectory, whose paths it
prints last).

Then, when the experiment's policies are committed (``results/experiment/policies``, written by
``make experiment``'s ``vo-rl report``), it evaluates them, with the experiment's PSO results,
against OpenVINS defaults on a hard 640 px scene it generates fresh with a seed no experiment uses,
and prints that table (results/demo/experiment_policies/); until then it says so in one line.
"""

from __future__ import annotations

import json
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


def committed_policies(p: dict) -> tuple[list[dict], list[str], str]:
    """(packed runs of the experiment, its PSO results, why not) for the demo's second part: the
    runs listed in ``policies/policies.json`` (``vo-rl report``), the PSO YAMLs that exist; the
    third item says in one line what is missing ("" when there is something to evaluate)."""
    q = p["experiment_policies"]
    manifest = Path(q["policies"]) / "policies.json"
    if not manifest.is_file():
        return [], [], (f"{manifest} not found: the experiment's policies are not committed yet "
                        "(`make experiment` writes them); skipping their evaluation")
    runs = json.loads(manifest.read_text()).get("runs", [])
    pso = [x for x in q["pso"] if Path(x).is_file()]
    return runs, pso, "" if runs else f"{manifest} lists no runs; skipping their evaluation"


def experiment_policy_steps(p: dict, runs: list[dict], pso: list[str]) -> list[tuple[str, list[str]]]:
    """The demo's second part as (title, argv) pairs: a fresh hard 640 px scene, then the
    experiment's packed policies and PSO results against OpenVINS defaults on it."""
    q = p["experiment_policies"]
    rates, workers = [int(r) for r in q["rates_hz"]], str(p["workers"])
    data_dir = Path(q["data_dir"])
    s10 = str(data_dir / "store_10hz.zarr")
    stores = [str(data_dir / f"store_{r}hz.zarr") for r in rates]
    policies = [a for e in runs for a in ("--policy", f"RL={Path(q['policies']) / e['name']}")]
    policies += [a for x in pso for a in ("--policy", x)]
    return [
        (f"A fresh hard {q['size']} px scene (seed {q['seed']}, used by no experiment)",
         ["vo-data", "synth", str(data_dir / "raw"), "--env", q["env"], "--trajectories", "1",
          "--frames", str(q["frames"]), "--size", str(q["size"]), "--rate-hz", "10", "--difficulty", "hard",
          "--seed", str(q["seed"]), "--quiet"]),
        ("Ingest it (10 Hz)", ["vo-data", "convert", str(data_dir / "raw"), s10, "--workers", workers]),
        *[(f"Re-render it at {r} Hz", ["vo-data", "upsample", s10, st, "--rate-hz", str(r), "--workers", workers])
          for r, st in zip(rates, stores) if r != 10],
        *[(f"Its regime streams at {r} Hz", ["vo-data", "augment", st, "--regime", "all", "--seed",
                                             str(q["seed"]), "--workers", workers])
          for r, st in zip(rates, stores)],
        ("The experiment's committed RL policies and PSO results vs OpenVINS defaults on it",
         ["vo-rl", "evaluate", *[a for st in stores for a in ("--data", st)], "--split", "test",
          *policies, "--policy", "static:openvins", "--rates", *map(str, rates), "--s", *map(str, q["s"]),
          "--config", CONFIG, "--section", q["section"], "--out", q["results_dir"], "--workers", workers,
          "--bold-among", "RL", "PSO", "--no-plots"]),
    ]


def run_steps(console: Console, all_steps: list[tuple[str, list[str]]], first: int, total: int) -> int:
    """Run the steps numbered from ``first`` of ``total``; the first failing exit code, else 0."""
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    for i, (title, argv) in enumerate(all_steps, first):
        console.print(Rule(f"[bold]{i}/{total}  {title}"))
        console.print(f"[dim]$ {shlex.join(argv)}[/dim]")
        t0 = time.perf_counter()
        rc = subprocess.call(argv, env=env)
        if rc != 0:
            console.print(f"[bold red]demo step failed (exit {rc}): {shlex.join(argv)}")
            return rc
        console.print(f"[green]done in {time.perf_counter() - t0:.1f} s")
    return 0


def main() -> int:
    console = Console()
    os.chdir(ROOT)
    p = settings()
    Path(p["data_dir"]).mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    runs, pso, why_not = committed_policies(p)
    main_steps = steps(p)
    extra = experiment_policy_steps(p, runs, pso) if not why_not else []
    total = len(main_steps) + len(extra)
    rc = run_steps(console, main_steps, 1, total)
    if rc != 0:
        return rc
    if why_not:
        print(f"demo: {why_not}", flush=True)
    else:
        missing = [x for x in p["experiment_policies"]["pso"] if x not in pso]
        if missing:
            print(f"demo: {', '.join(missing)} not found; evaluating the policies without them", flush=True)
        t_extra = time.perf_counter()
        rc = run_steps(console, extra, len(main_steps) + 1, total)
        if rc != 0:
            return rc
        console.print(f"[green]experiment policies evaluated in {time.perf_counter() - t_extra:.0f} s")
    console.print(Rule(f"[bold green]demo finished in {time.perf_counter() - t_start:.0f} s"))
    name = p["track_trajectory"].replace("/", "_")
    # plain print: rich wraps long lines when stdout is not a terminal, splitting the paths
    print(f"contact sheet: {ROOT / p['results_dir'] / f'preview_{name}_40hz.png'}", flush=True)
    print(f"overlay video: {ROOT / p['results_dir'] / f'tracks_{name}_20hz_blur.mp4'}", flush=True)
    if not why_not:
        q = p["experiment_policies"]
        print(f"experiment policies on a fresh hard scene: {ROOT / q['results_dir'] / 'table.md'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
