"""`make experiment`: the paper's protocol on hard synthetic scenes, through the real command lines.

Hard training environments and unseen hard test environments (``vo-data synth --difficulty hard``,
``Data_hard``), 10/20/40 Hz, three regime streams; encoder pretraining; PSO at s = 1 and s = 3 on
the training split; PPO at s = 1 and s = 3 with three seeds each, starting at PSO's setting of the
same s (``rl_init: pso``; ``''`` starts at the action space's centre and runs PPO before PSO); ``vo-rl headroom`` on the training
split (the grid PSO is compared with, same schedule seed as PSO) and on the test split; ``vo-rl
evaluate`` of RL, PSO and OpenVINS defaults on the test split; ``vo-rl probe`` (a linear probe of the
frozen embeddings) and ``vo-rl report`` (Table IV with the RL vs PSO change in %, learning curves,
parameters per regime, the final policies and a README in ``results_dir``). Every step is one ``vo-data`` /
``vo-rl`` invocation and resumable (a finished step does no work when rerun; PPO runs take
``--resume``), so an interrupted run continues where it stopped.

Settings: ``configs/experiment.yaml`` (``pipeline:`` for the pipeline's constants, ``train``/``s1``/
``s3`` for the runs). ``--tiny`` applies ``pipeline_tiny:`` and the ``tiny_*`` training sections: the
same steps at a smoke-test size. ``--only N[,M-K]`` runs some steps, ``--list`` prints them,
``--set KEY=VALUE`` overrides one pipeline setting (``--set difficulty=easy``: the easy scenes).
Each step's wall time is appended to ``<results_dir>/steps.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

import yaml
from rich.console import Console
from rich.rule import Rule

from vo_data.config import read_yaml_mapping

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
CONFIG = "configs/experiment.yaml"


def settings(tiny: bool = False, config: str = CONFIG, overrides: Sequence[str] = ()) -> dict:
    """The ``pipeline:`` section of the config, with ``pipeline_tiny:`` over it when ``tiny`` and
    ``KEY=VALUE`` overrides (values parsed as YAML) on top."""
    data = read_yaml_mapping(ROOT / config)
    p = dict(data["pipeline"])
    if tiny:
        p.update(data.get("pipeline_tiny") or {})
    for item in overrides:
        key, eq, value = item.partition("=")
        if not eq or key not in p:
            raise SystemExit(f"experiment: --set {item}: expected KEY=VALUE with KEY one of {sorted(p)}")
        p[key] = yaml.safe_load(value)
    p["config"] = config
    # What the report names as the experiment's command: the settings that shape the results.
    p["command"] = shlex.join(["python", "pipelines/experiment.py", *(["--tiny"] if tiny else []),
                               *(["--config", config] if config != CONFIG else []),
                               *[a for item in overrides for a in ("--set", item)]])
    return p


def store(p: dict, rate_hz: int) -> str:
    return str(Path(p["data_dir"]) / f"store_{rate_hz}hz.zarr")


def env_names(prefix: str, n: int) -> list[str]:
    return [f"{prefix}{i:02d}" for i in range(int(n))]


def rl_run(p: dict, s: float, seed: int) -> str:
    return str(Path(p["runs_dir"]) / f"rl_s{s:g}_seed{seed}")


def pso_path(p: dict, s: float) -> str:
    return str(Path(p["results_dir"]) / f"pso_s{s:g}.yaml")


def pso_budget(p: dict, s: float) -> tuple[int, int]:
    """(evaluations, particles) of PSO at ``s``: ``pso: {budget, particles}`` for every s, or
    ``pso: {S: {budget, particles}, ...}`` per s."""
    spec = p["pso"]
    if "budget" not in spec:
        spec = {float(k): v for k, v in spec.items()}.get(float(s))
        if spec is None:
            raise SystemExit(f"experiment: pso has no entry for s = {s:g}; expected pso: {{{s:g}: "
                             "{budget: N, particles: M}}")
    return int(spec["budget"]), int(spec["particles"])


def steps(p: dict) -> list[tuple[str, list[str]]]:
    """The experiment as (title, argv) pairs, in order."""
    cfg, rates, seed, workers = p["config"], [int(r) for r in p["rates_hz"]], int(p["seed"]), str(p["workers"])
    raw = str(Path(p["data_dir"]) / "raw")
    s10 = store(p, 10)
    stores = [store(p, r) for r in rates]
    data = [a for st in stores for a in ("--data", st)]
    synth = ["--frames", str(p["frames"]), "--size", str(p["size"]), "--rate-hz", "10", "--quiet"]
    if p.get("difficulty", "easy") != "easy":
        synth += ["--difficulty", str(p["difficulty"])]
    enc, results = str(Path(p["runs_dir"]) / "encoder"), p["results_dir"]
    s_values = [float(s) for s in p["s"]]
    sections = {float(k): v for k, v in p["sections"].items()}
    out: list[tuple[str, list[str]]] = []
    for env in env_names("HardTrain", p["train_envs"]):
        out.append((f"Hard training scene {env} (one sequence)",
                    ["vo-data", "synth", raw, "--env", env, "--trajectories", "1", *synth, "--seed", str(seed)]))
    for env in env_names("HardTest", p["test_envs"]):
        out.append((f"Hard unseen test scene {env}",
                    ["vo-data", "synth", raw, "--env", env, "--trajectories", "1", *synth,
                     "--seed", str(seed + 1000)]))
    out.append(("Ingest into a chunked Zarr store (10 Hz)", ["vo-data", "convert", raw, s10, "--workers", workers]))
    out += [(f"Re-render at {r} Hz", ["vo-data", "upsample", s10, store(p, r), "--rate-hz", str(r),
                                      "--workers", workers]) for r in rates if r != 10]
    out += [(f"Regime streams at {r} Hz", ["vo-data", "augment", store(p, r), "--regime", "all",
                                           "--seed", str(seed), "--workers", workers]) for r in rates]
    out.append(("Pretrain the image encoder, then freeze it",
                ["vo-rl", "pretrain-encoder", *stores, "--out", enc, "--config", cfg,
                 "--steps", str(p["pretrain_steps"]), "--quiet"]))
    out += [(f"Cache embeddings at {r} Hz", ["vo-rl", "embed", store(p, r), "--encoder", enc, "--quiet"])
            for r in rates]
    rl_init = str(p.get("rl_init", ""))
    if rl_init not in ("", "pso"):
        raise SystemExit(f"experiment: rl_init = {rl_init!r}: expected '' (the action space's centre) or pso")
    ppo: list[tuple[str, list[str]]] = []
    for s in s_values:
        start = ["--init-action", pso_path(p, s)] if rl_init == "pso" else []
        for rs in p["rl_seeds"]:
            ppo.append((f"PPO at s = {s:g}, seed {rs}" + (", starting at PSO's setting" if start else ""),
                        ["vo-rl", "train", *data, "--config", cfg, "--section", sections[s],
                         "--out", rl_run(p, s, int(rs)), "--encoder", enc, "--seed", str(rs), *start,
                         "--resume", "--quiet"]))
    pso = []
    for s in s_values:
        budget, particles = pso_budget(p, s)
        pso.append((f"PSO at s = {s:g} on the training split ({budget} evaluations)",
                    ["vo-rl", "pso", *data, "--split", "train", "--config", cfg, "--section", sections[s],
                     "--s", f"{s:g}", "--out", pso_path(p, s), "--budget", str(budget),
                     "--particles", str(particles), "--workers", workers, "--seed", str(seed),
                     "--quiet"]))
    out += pso + ppo if rl_init == "pso" else ppo + pso  # a policy that starts at PSO's setting needs it first
    hr = ["--s", *map(lambda v: f"{v:g}", s_values), "--config", cfg, "--workers", workers,
          "--seed", str(seed), "--quiet"]
    grid_test = ["--grid", str(p["headroom_grid"])] if p.get("headroom_grid") else []
    train_grid = p.get("headroom_train_grid", p.get("headroom_grid"))
    grid_train = ["--grid", str(train_grid)] if train_grid else []
    # Training split: every rate pooled, PSO's schedule seed, the PSO results as references, so PSO
    # is held against the grid's best static setting on exactly its own objective's frames.
    out.append(("Headroom on the training split, pooled as PSO plays it, PSO results as references",
                ["vo-rl", "headroom", *data, "--split", "train", "--out", f"{results}/headroom_train",
                 "--pooled", "--rates", *map(str, rates), "--reference", "openvins",
                 *[a for s in s_values for a in ("--reference", pso_path(p, s))], *hr, *grid_train]))
    out.append(("Headroom on the unseen test split",
                ["vo-rl", "headroom", *data, "--split", "test", "--out", f"{results}/headroom",
                 "--rates", *map(str, p["headroom_rates_hz"]), *hr, *grid_test]))
    policies = [a for s in s_values for rs in p["rl_seeds"] for a in ("--policy", f"RL={rl_run(p, s, int(rs))}")]
    policies += [a for s in s_values for a in ("--policy", pso_path(p, s))]
    out.append(("Evaluate RL vs PSO vs OpenVINS defaults on the unseen test split",
                ["vo-rl", "evaluate", *data, "--split", "test", *policies, "--policy", "static:openvins",
                 "--rates", *map(str, rates), "--s", *map(lambda v: f"{v:g}", s_values), "--config", cfg,
                 "--out", f"{results}/evaluation", "--workers", workers, "--bold-among", "RL", "PSO",
                 "--quiet"]))
    out.append(("Linear probe of the frozen embeddings: regime accuracy on the unseen test split",
                ["vo-rl", "probe", *data, "--encoder", enc, "--config", cfg, "--section",
                 sections[s_values[0]], "--out", results]))
    runs = [a for s in s_values for rs in p["rl_seeds"] for a in ("--run", rl_run(p, s, int(rs)))]
    out.append(("Collect the result: Table IV with RL vs PSO in %, learning curves, parameters per "
                "regime, the final policies, README",
                ["vo-rl", "report", "--out", results, "--evaluation", f"{results}/evaluation", *runs,
                 *[a for s in s_values for a in ("--pso", pso_path(p, s))],
                 "--headroom", f"{results}/headroom_train", "--headroom", f"{results}/headroom",
                 "--command", p.get("command", "python pipelines/experiment.py")]))
    # After the report, so the step numbers above stay those the notes cite.
    out.append(("Diagnostic: the same evaluation on the training split (what of the training scores "
                "carries to unseen scenes)",
                ["vo-rl", "evaluate", *data, "--split", "train", *policies, "--policy", "static:openvins",
                 "--rates", *map(str, rates), "--s", *map(lambda v: f"{v:g}", s_values), "--config", cfg,
                 "--out", f"{results}/evaluation_train", "--workers", workers, "--bold-among", "RL", "PSO",
                 "--quiet"]))
    return out


def parse_only(spec: str, n: int) -> list[int]:
    """``3,5-7`` -> [3, 5, 6, 7] (1-based step numbers)."""
    chosen: list[int] = []
    for part in filter(None, (x.strip() for x in spec.split(","))):
        lo, _, hi = part.partition("-")
        a, b = int(lo), int(hi or lo)
        if not (1 <= a <= b <= n):
            raise SystemExit(f"experiment: --only {spec}: expected step numbers in 1..{n}")
        chosen += range(a, b + 1)
    return chosen


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tiny", action="store_true", help="smoke-test size (pipeline_tiny + tiny_* sections)")
    ap.add_argument("--config", default=CONFIG, help="experiment YAML (default: %(default)s)")
    ap.add_argument("--only", default="", help="run only these steps, e.g. 1-4,9")
    ap.add_argument("--list", action="store_true", help="print the steps and exit")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a pipeline setting, e.g. --set difficulty=easy (repeatable)")
    args = ap.parse_args(argv)
    console = Console()
    os.chdir(ROOT)
    p = settings(args.tiny, args.config, args.set)
    all_steps = steps(p)
    chosen = parse_only(args.only, len(all_steps)) if args.only else list(range(1, len(all_steps) + 1))
    if args.list:
        for i, (title, argv_) in enumerate(all_steps, 1):
            console.print(f"{i:2d}. {title}\n    [dim]{shlex.join(argv_)}[/dim]", soft_wrap=True)
        return 0
    Path(p["data_dir"]).mkdir(parents=True, exist_ok=True)
    Path(p["results_dir"]).mkdir(parents=True, exist_ok=True)
    log = Path(p["results_dir"]) / "steps.jsonl"
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    t_start = time.perf_counter()
    for i in chosen:
        title, argv_ = all_steps[i - 1]
        console.print(Rule(f"[bold]{i}/{len(all_steps)}  {title}"))
        console.print(f"[dim]$ {shlex.join(argv_)}[/dim]", soft_wrap=True)
        t0 = time.perf_counter()
        rc = subprocess.call(argv_, env=env)
        wall = time.perf_counter() - t0
        with open(log, "a") as fh:
            fh.write(json.dumps({"step": i, "title": title, "argv": argv_, "rc": rc, "wall_s": round(wall, 2),
                                 "load_1min": os.getloadavg()[0], "tiny": args.tiny}) + "\n")
        if rc != 0:
            console.print(f"[bold red]experiment step {i} failed (exit {rc}): {shlex.join(argv_)}")
            return rc
        console.print(f"[green]done in {wall:.1f} s")
    console.print(Rule(f"[bold green]experiment finished in {time.perf_counter() - t_start:.0f} s"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
