"""``vo-rl report``: collect an experiment's result into one small folder that can be committed.

From what the experiment's steps wrote (``vo-rl evaluate``'s ``table_runs.csv`` and records, the
PPO runs' tensorboard logs and final models, the PSO results, the headroom and probe reports,
the pipeline's ``steps.jsonl``), it writes into ``--out``:

* ``table.md`` / ``table.csv``: the paper's Table IV layout (:mod:`vo_rl.evaluation.table`, the
  same rows as the evaluation's table) with one more row per (s, rate) block: the change of
  ``--method`` against ``--baseline`` (RL vs PSO) in % per column;
* ``learning_curves.csv`` and ``learning_curves_s<S>.png`` (:mod:`vo_rl.evaluation.curves`);
* ``params_by_regime.csv`` and ``params_by_regime_s<S>.png``
  (:mod:`vo_rl.evaluation.regime_params`; the traces over time are the evaluation's
  ``plots/params_*.png``, linked, not redrawn);
* ``policies/``: each run's policy copied small, one shared encoder (:mod:`vo_rl.rl.pack`);
* the PSO result YAMLs (copied in when they live elsewhere);
* ``README.md``: the command, the code commit, the sizes, the measured step costs, the table,
  and how to re-evaluate the policies on other data.

Stores, checkpoints and tensorboard files are never copied. Deterministic and idempotent: a rerun
over the same inputs writes the same bytes (files already right are not rewritten), the report's
own entries in ``steps.jsonl`` are left out of the README, so it does not change with reruns.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from vo_data import atomic, lock
from vo_data.config import read_yaml_mapping
from vo_data.errors import UserError
from vo_rl.evaluation import table as T
from vo_rl.evaluation.curves import read_curves, write_curves
from vo_rl.evaluation.readme import readme_text
from vo_rl.evaluation.regime_params import write_regime_params
from vo_rl.rl.pack import check_run, pack_runs
from vo_rl.rl.train import git_version
from vo_rl.scoring.record import read_jsonl

TABLE_NOTE = ("Bold: best among {among} at the same s and rate. Cells are mean / median over frames; "
              "`± x` is the standard deviation across the seeds of a method. *{label}* rows: "
              "100 (RL − PSO) / |PSO| of the method means per column (mean / median), as the paper "
              "quotes its changes: negative is better for runtime, EPE and the frame counts, positive "
              "for coverage, feature age and reward; `–` where PSO's value is 0 and RL's is not. "
              "Runtime is the runtime model's estimate on the reference platform.")


@dataclass(frozen=True)
class ReportConfig:
    """``vo-rl report`` settings (see the module docstring).

    Attributes:
        out: the results folder written into.
        evaluation: ``vo-rl evaluate --out`` folder (table_runs.csv, records/, plots/, evaluation.json).
        runs: the PPO run directories.
        pso: PSO result YAMLs.
        headroom: ``vo-rl headroom --out`` folders (linked from the README).
        method, baseline: the change rows compare these table methods.
        command: the command that ran the experiment (README).
    """

    out: str
    evaluation: str
    runs: tuple[str, ...]
    pso: tuple[str, ...] = ()
    headroom: tuple[str, ...] = ()
    method: str = "RL"
    baseline: str = "PSO"
    command: str = ""

    def __post_init__(self) -> None:
        if not self.runs:
            raise UserError("no --run given; expected the experiment's `vo-rl train` run directories")


def table_rows(runs: Sequence[T.RunSummary], method: str, baseline: str) -> tuple[list, list]:
    """(rows, change rows) of the table (UserError when no block holds both methods)."""
    rows = T.aggregate(runs)
    changes = T.change_rows(rows, method, baseline)
    if not changes:
        raise UserError(f"table: no (s, rate) block holds both {method!r} and {baseline!r}; expected "
                        f"methods {sorted({r.method for r in rows})} to include both (see --method/--baseline)")
    return rows, changes


def write_table(out: Path, rows: Sequence[T.TableRow], changes: Sequence[T.ChangeRow], method: str,
                baseline: str) -> dict[str, Path]:
    """table.md and table.csv with the change rows."""
    among = [method, baseline]
    best = T.best_cells(rows, among)
    note = TABLE_NOTE.format(among=" and ".join(among), label=changes[0].label)
    return {"table.md": atomic.write_text(out / "table.md", T.markdown_text(rows, best, note, changes)),
            "table.csv": atomic.write_text(out / "table.csv", T.csv_text(rows, "mean", changes))}


def evaluation_records(evaluation: Path, runs: Sequence[T.RunSummary]) -> dict[tuple, list[dict]]:
    """The records of every run of the table, keyed (s, rate, method, run)."""
    from vo_rl.evaluation.evaluate import record_path

    out = {}
    for r in runs:
        path = record_path(evaluation, r.run, r.s, r.rate_hz)
        if not path.is_file():
            raise UserError(f"{path}: missing; expected the records `vo-rl evaluate` wrote for "
                            f"{r.run} at s = {r.s:g}, {r.rate_hz:g} Hz")
        out[(r.s, r.rate_hz, r.method, r.run)] = read_jsonl(path)
    return out


def check_pso(pso: Sequence[str]) -> None:
    for p in map(Path, pso):
        if not p.is_file():
            raise UserError(f"{p}: no such PSO result; expected a YAML written by `vo-rl pso`")


def copy_pso(out: Path, pso: Sequence[str]) -> list[Path]:
    """The PSO YAMLs inside ``out`` (copied when they live elsewhere)."""
    check_pso(pso)
    placed = []
    for p in map(Path, pso):
        dst = out / p.name
        if p.resolve() != dst.resolve() and not (dst.is_file() and dst.read_bytes() == p.read_bytes()):
            with atomic.atomic_path(dst) as tmp:
                shutil.copyfile(p, tmp)
        placed.append(dst)
    return placed


def report(cfg: ReportConfig) -> dict[str, Path]:
    """Write the report (module docstring) into ``cfg.out``; returns the written paths by name."""
    out = Path(cfg.out)
    lock.check_output_dir(out, "results directory (--out)", create=False)
    with lock.writer_lock(out, "results directory"):
        return _report(cfg, out)


def _report(cfg: ReportConfig, out: Path) -> dict[str, Path]:
    # Every input is read and checked before anything is written: a bad input leaves no partial report.
    evaluation = Path(cfg.evaluation)
    runs = T.read_runs_csv(evaluation / "table_runs.csv")
    rows, changes = table_rows(runs, cfg.method, cfg.baseline)
    records = evaluation_records(evaluation, runs)
    for r in cfg.runs:
        check_run(Path(r))
    curves = read_curves(cfg.runs)
    check_pso(cfg.pso)
    paths = write_table(out, rows, changes, cfg.method, cfg.baseline)
    paths.update(write_curves(cfg.runs, out, curves))
    paths.update(write_regime_params(records, out))
    manifest = pack_runs(cfg.runs, out / "policies")
    paths["policies"] = out / "policies"
    pso = copy_pso(out, cfg.pso)
    steps = read_jsonl(out / "steps.jsonl") if (out / "steps.jsonl").is_file() else []
    eval_meta = json.loads((evaluation / "evaluation.json").read_text()) \
        if (evaluation / "evaluation.json").is_file() else {}
    commit, dirty = git_version()
    facts = {"command": cfg.command, "commit": commit, "dirty": dirty, "out": out,
             "evaluation": evaluation, "runs": [Path(r) for r in cfg.runs], "manifest": manifest,
             "pso": [(p, read_yaml_mapping(p)) for p in pso], "headroom": [Path(h) for h in cfg.headroom],
             "table_runs": runs, "eval_meta": eval_meta, "steps": steps,
             "table_md": paths["table.md"].read_text(), "files": sorted(paths)}
    paths["README.md"] = atomic.write_text(out / "README.md", readme_text(facts))
    return paths
