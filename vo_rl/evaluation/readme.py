"""The README of a report folder (``vo-rl report``): how the result was made, what it cost, what is where.

Pure text from the facts :func:`vo_rl.evaluation.report.report` gathers (file contents, no clocks),
so the same inputs give the same README.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

from vo_data.config import read_yaml_mapping


def _rel(path: Path, out: Path) -> str:
    """``path`` relative to ``out`` when inside it, else as given."""
    a, b = Path(path).resolve(), Path(out).resolve()
    return os.path.relpath(a, b) if a == b or b in a.parents else str(path)


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f} MB" if n >= 1e5 else f"{n / 1e3:.1f} kB"


def _count(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"


def folder_sizes(out: Path) -> tuple[int, list[tuple[str, int]]]:
    """(total bytes, [(top-level entry, bytes)] largest first) of ``out``, lock files and the README
    left out (so the README does not count itself)."""
    sizes: dict[str, int] = {}
    for p in out.rglob("*"):
        if p.is_file() and p.name not in (".vo-adapt.lock", "README.md") and ".tmp" not in p.name:
            top = p.relative_to(out).parts[0]
            sizes[top] = sizes.get(top, 0) + p.stat().st_size
    return sum(sizes.values()), sorted(sizes.items(), key=lambda kv: (-kv[1], kv[0]))


def steps_table(steps: Sequence[Mapping[str, Any]]) -> list[str]:
    """Per pipeline step: title, command, how often it ran, the wall time of its first successful
    run (the one that did the work, unless an earlier one failed part-way), all runs together,
    and the 1-minute load at the end of that run. ``vo-rl report``'s own entries are left out."""
    by: dict[int, list[Mapping[str, Any]]] = {}
    for e in steps:
        if list(e.get("argv", [])[:2]) == ["vo-rl", "report"]:
            continue
        by.setdefault(int(e["step"]), []).append(e)
    if not by:
        return ["(no steps.jsonl in this folder: the pipeline writes one, `vo-rl report` alone does not)"]
    lines = ["| Step | What | Command | Runs | First successful run [s] | All runs [s] | Load (1 min) |",
             "|---:|---|---|---:|---:|---:|---:|"]
    total_first = total_all = 0.0
    for i in sorted(by):
        es = by[i]
        ok = [e for e in es if e.get("rc") == 0]
        first = ok[0] if ok else None
        all_s = sum(float(e["wall_s"]) for e in es)
        total_all += all_s
        total_first += float(first["wall_s"]) if first else 0.0
        cmd = " ".join(es[0]["argv"][:2])
        first_s = f"{float(first['wall_s']):.0f}" if first else "failed"
        load = f"{float(first['load_1min']):.1f}" if first else ""
        lines.append(f"| {i} | {es[-1]['title']} | `{cmd}` | {len(es)} | {first_s} | {all_s:.0f} | {load} |")
    lines.append(f"| | total | | | {total_first:.0f} ({total_first / 3600:.2f} h) | {total_all:.0f} | |")
    return lines


def _sizes(facts: Mapping[str, Any]) -> list[str]:
    runs: Sequence[Path] = facts["runs"]
    lines = []
    split_path = runs[0] / "split.json"
    if split_path.is_file():
        split = json.loads(split_path.read_text())
        keys = sorted({t["key"] for t in split})
        per_rate: dict[float, int] = {}
        for t in split:
            per_rate[float(t["rate_hz"])] = per_rate.get(float(t["rate_hz"]), 0) + int(t["n_frames"])
        px = sorted({f"{t['width']} x {t['height']} px" for t in split})
        lines.append(f"- Training split: {_count(len(keys), 'trajectory', 'trajectories')} ({', '.join(keys)}), "
                     f"{', '.join(px)}; "
                     + ", ".join(f"{n} frames at {r:g} Hz" for r, n in sorted(per_rate.items())) + ".")
    test: dict[float, int] = {}
    for r in facts["table_runs"]:
        test.setdefault(r.rate_hz, r.n_frames)
    cfg = facts["eval_meta"].get("config", {})
    lines.append(f"- Test split ({cfg.get('split', 'test')}, unseen environments): "
                 + ", ".join(f"{n} frontend updates at {r:g} Hz" for r, n in sorted(test.items()))
                 + (f"; regime-schedule seed {cfg['seed']}" if "seed" in cfg else "") + ".")
    for run in runs:
        c = read_yaml_mapping(run / "config.yaml")
        final = json.loads((run / "final.json").read_text())
        ppo = c.get("ppo") or {}
        s = ((c.get("env") or {}).get("reward") or {}).get("s", 1.0)
        lines.append(f"- PPO `{run.name}` (s = {float(s):g}, seed {c.get('seed')}): "
                     f"{final['num_timesteps']} transitions, {c.get('n_envs')} envs x {ppo.get('n_steps')} "
                     f"steps per update, batch {ppo.get('batch_size')}, {ppo.get('n_epochs')} epochs; "
                     f"{final['wall_s']:.0f} s of learning in its last session "
                     f"({final['transitions_per_s'] or 0:.1f} transitions/s).")
    for path, res in facts["pso"]:
        p = res.get("params", {})
        lines.append(f"- PSO `{path.name}` (s = {float(res.get('s', 1)):g}): budget {res.get('budget')}, "
                     f"{res.get('particles')} particles, {res.get('evaluations_unique')} distinct settings "
                     f"scored over {res.get('n_frames')} training frames; FAST {p.get('fast_threshold')}, "
                     f"patch {p.get('patch_size')}, RANSAC {float(p.get('ransac_px', 0)):.3f} px, mean reward "
                     f"{float(res.get('reward', 0)):.4f}.")
    return lines


def _reevaluate(facts: Mapping[str, Any]) -> list[str]:
    out: Path = facts["out"]
    entries = facts["manifest"]["runs"]
    s_values = sorted({e["s"] for e in entries})
    s = max(s_values)
    pol = " \\\n    ".join(f"--policy RL={out.as_posix()}/policies/{e['name']}" for e in entries if e["s"] == s)
    pso = [p for p, res in facts["pso"] if float(res.get("s", 1)) == s]
    pso_arg = f" \\\n    --policy {out.as_posix()}/{pso[0].name}" if pso else ""
    enc = (f"{out.as_posix()}/policies/{facts['manifest']['shared_encoder']}"
           if facts["manifest"].get("shared_encoder") else f"{out.as_posix()}/policies/<run>/encoder")
    return [
        "Each `policies/<run>/` loads like the run directory it came from (model.zip, env.json, config.yaml, "
        f"final.json; the encoder they share is `{_rel(Path(enc), out)}`, which env.json points at), so:",
        "",
        "```bash",
        "# your frames as a store with the three regime streams (docs/data.md, docs/augment.md), e.g.",
        "vo-data convert RAW_ROOT mine_20hz.zarr && vo-data augment mine_20hz.zarr --regime all",
        "# a config whose train.splits.test names your trajectories (copy configs/experiment.yaml)",
        "vo-rl evaluate --data mine_20hz.zarr --split test --config mine.yaml \\",
        f"    {pol}{pso_arg} \\",
        f"    --policy static:openvins --rates 20 --s {s:g} --bold-among RL PSO --out results/mine",
        "```",
        "",
        "The policies embed frames live with the packed encoder where the store has no cached "
        f"embeddings; `vo-rl embed mine_20hz.zarr --encoder {enc}` caches them first (faster when "
        "evaluating repeatedly). Each RL run is evaluated at the s it was trained for (`--s 1 3` "
        "evaluates both groups); `vo-rl export <policy>` writes ONNX/TorchScript for deployment.",
    ]


def _summary_of(md_path: Path, out: Path, title: str) -> list[str]:
    """The first table of a report."""
    lines = md_path.read_text().splitlines()
    start = next((i for i, line in enumerate(lines) if line.startswith("|")), len(lines))
    body = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        body.append(line)
    return [f"### {title} (`{_rel(md_path, out)}`)", "", *body, ""] if body else []


def _diagnostics(facts: Mapping[str, Any]) -> list[str]:
    """Quoted summaries of the headroom reports and the probe, when they are there."""
    out: Path = facts["out"]
    parts: list[str] = []
    for h in facts["headroom"]:
        if (Path(h) / "headroom.md").is_file():
            split = "training split" if "train" in Path(h).name else "test split"
            parts += _summary_of(Path(h) / "headroom.md", out, f"Headroom on the {split}")
    if (out / "probe.md").is_file():
        parts += _summary_of(out / "probe.md", out, "Linear probe of the frozen embeddings (regime accuracy)")
    return (["## Diagnostics", "", "Quoted from the reports (their files say how each is measured).", "",
             *parts] if parts else [])


def readme_text(facts: Mapping[str, Any]) -> str:
    """README.md of a report folder."""
    out: Path = facts["out"]
    commit = facts["commit"] or "unknown (not a git checkout)"
    state = "" if facts["dirty"] is None else (" (with uncommitted changes)" if facts["dirty"] else " (clean)")
    trained = sorted({(r.get("git_commit"), r.get("git_dirty")) for r in
                      (read_run_json(p) for p in facts["runs"]) if r}, key=str)
    total, parts = folder_sizes(out)
    lines = ["# Experiment results", "",
             "Written by `vo-rl report` from the experiment's outputs; every figure here is read from "
             "the files in this folder (or the run directories and stores it names).", "",
             "## How it was made", "",
             f"- Command: `{facts['command'] or 'see steps.jsonl'}`" + (
                 f" (each step's exact command line: steps.jsonl, or `{facts['command']} --list`)"
                 if "experiment.py" in facts["command"] else ""),
             f"- Code: commit `{commit}`{state} when this report was written; the PPO runs were trained at "
             + ", ".join(f"`{c}`" + (" (dirty)" if d else "") for c, d in trained) + ".",
             *_sizes(facts),
             f"- This folder: {_mb(total)} before this README ("
             + ", ".join(f"{name}: {_mb(n)}" for name, n in parts[:6])
             + (f", {len(parts) - 6} more: {_mb(sum(n for _, n in parts[6:]))}" if len(parts) > 6 else "")
             + "). No stores, checkpoints or "
             "tensorboard files.", "",
             "## Measured step costs (steps.jsonl)", "",
             "Wall time of each pipeline step on this machine (a rerun of a finished step does little "
             "work: 'All runs' adds every attempt, resumed and idle ones included).", "",
             *steps_table(facts["steps"]), "",
             "## Result on the unseen test split", "", facts["table_md"].rstrip(), "",
             *_diagnostics(facts),
             "## Files", "",
             "- `table.md`, `table.csv`: the table above (Table IV layout plus the RL vs PSO change in %); "
             "per-seed rows: `evaluation/table_runs.csv`, seed spread: `evaluation/table_std.csv`.",
             "- `learning_curves_s<S>.png`, `learning_curves.csv`: mean step reward per rollout, overall "
             "and per regime, against transitions, from each run's tensorboard log (seeds thin, mean thick).",
             "- `params_by_regime_s<S>.png`, `params_by_regime.csv`: the parameters each method chose per "
             "regime on the test split; over time: `evaluation/plots/params_s<S>_<RATE>hz.png`.",
             "- `evaluation/`: `vo-rl evaluate`'s tables, per-update records (`records/`), figures (`plots/`).",
             *[f"- `{_rel(h, out)}/`: `vo-rl headroom` (headroom.md: what a static setting, a regime oracle "
               "and a per-frame oracle reach)." for h in facts["headroom"]],
             *(["- `probe.md`, `probe.json`: the linear probe of the frozen embeddings (regime accuracy on "
                "the test split)."] if (out / "probe.md").is_file() else []),
             "- `policies/`: the final policies (below); `" + "`, `".join(p.name for p, _ in facts["pso"])
             + "`: the PSO results.",
             "- `steps.jsonl`: every pipeline step's command line, exit code, wall time and load.", "",
             "## Re-evaluate the policies on your own data", "", *_reevaluate(facts), ""]
    return "\n".join(lines)


def read_run_json(run: Path) -> dict[str, Any] | None:
    path = Path(run) / "run.json"
    return json.loads(path.read_text()) if path.is_file() else None
