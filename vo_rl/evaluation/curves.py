"""Learning curves of PPO runs: mean reward per regime against transitions, from the runs' tensorboard logs.

``vo-rl train`` logs, at the end of every rollout, the mean step reward over the rollout overall
(``reward/reward``) and per appearance regime (``reward/reward_<regime>``,
:class:`vo_rl.rl.callbacks.RewardTermsLogger`) at step = transitions collected so far. This module
reads those scalars back with tensorboard's own reader
(``tensorboard.backend.event_processing.event_accumulator.EventAccumulator``, one event file at a
time), merges a run's event files and draws one figure per constraint multiplier s: one panel per
regime, every seed as a thin line and their mean as a thick one.

Resumed runs: ``vo-rl train --resume`` continues from a checkpoint and writes a new event file into
the same ``tb/PPO_*`` folder, so the old file may hold rollouts after the checkpoint that the
resumed run redid. Files are merged in the order of their first event's wall time, and each file
replaces every point of the earlier ones at or after its own first step (the redone part).
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from vo_data import atomic
from vo_data.config import read_yaml_mapping
from vo_data.errors import UserError

#: Regime curves drawn, in panel order: ("all" = every step of the rollout).
CURVE_REGIMES = ("all", "nominal", "blur", "blur_noise")
CSV_COLUMNS = ("s", "run", "seed", "regime", "transitions", "reward")


def tag_of(regime: str) -> str:
    """The tensorboard tag of a regime's mean reward (``reward/reward`` for "all")."""
    return "reward/reward" if regime == "all" else f"reward/reward_{regime}"


@dataclass(frozen=True)
class Curve:
    """One run's curve of one regime: ``transitions`` (N,) int64 ascending, ``reward`` (N,) float64."""

    run: str
    s: float
    seed: int | None
    regime: str
    transitions: np.ndarray
    reward: np.ndarray


def _event_files(tb_dir: Path) -> list[Path]:
    return sorted(p for p in tb_dir.rglob("events.out.tfevents.*") if p.is_file())


def _read_file(path: Path, tags: Sequence[str]) -> tuple[float, dict[str, list[tuple[int, float]]]]:
    """(first wall time, tag -> [(step, value)]) of one event file."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(path), size_guidance={"scalars": 0}, purge_orphaned_data=False)
    try:
        acc.Reload()
    except Exception as e:  # a truncated or foreign file: name it, one line
        raise UserError(f"{path}: not a readable tensorboard event file ({type(e).__name__}: {e}); "
                        "expected a file written by `vo-rl train`") from None
    have = set(acc.Tags().get("scalars", ()))
    series: dict[str, list[tuple[int, float]]] = {}
    first = float("inf")
    for tag in tags:
        if tag in have:
            events = acc.Scalars(tag)
            series[tag] = [(int(e.step), float(e.value)) for e in events]
            first = min([first] + [float(e.wall_time) for e in events])
    return first, series


def read_scalars(tb_dir: str | Path, tags: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``tag -> (steps, values)`` of every event file under ``tb_dir``, merged (module docstring).

    Raises:
        UserError: no event file under ``tb_dir``.
    """
    tb = Path(tb_dir)
    files = _event_files(tb) if tb.is_dir() else []
    if not files:
        raise UserError(f"{tb}: no tensorboard event files; expected the tb/ folder of a `vo-rl train` run")
    read = sorted((_read_file(f, tags) + (f.name,) for f in files), key=lambda x: (x[0], x[2]))
    merged: dict[str, list[tuple[int, float]]] = {}
    for _, series, _ in read:
        for tag, points in series.items():
            if not points:
                continue
            start = min(step for step, _ in points)
            kept = [p for p in merged.get(tag, []) if p[0] < start]
            merged[tag] = kept + points
    out = {}
    for tag, points in merged.items():
        by_step = dict(points)  # a step logged twice in one file: the later value
        steps = np.array(sorted(by_step), dtype=np.int64)
        out[tag] = (steps, np.array([by_step[int(s)] for s in steps], dtype=np.float64))
    return out


def run_identity(run_dir: str | Path) -> tuple[float, int | None]:
    """(s, seed) of a run from its config.yaml."""
    path = Path(run_dir) / "config.yaml"
    if not path.is_file():
        raise UserError(f"{run_dir}: no config.yaml; expected a run directory written by `vo-rl train`")
    cfg = read_yaml_mapping(path)
    s = float(((cfg.get("env") or {}).get("reward") or {}).get("s", 1.0))
    seed = cfg.get("seed")
    return s, None if seed is None else int(seed)


def run_curves(run_dir: str | Path, regimes: Sequence[str] = CURVE_REGIMES) -> list[Curve]:
    """The curves of one run (regimes it never logged are left out)."""
    run = Path(run_dir)
    s, seed = run_identity(run)
    scalars = read_scalars(run / "tb", [tag_of(r) for r in regimes])
    return [Curve(run=run.name, s=s, seed=seed, regime=r, transitions=scalars[tag_of(r)][0],
                  reward=scalars[tag_of(r)][1]) for r in regimes if tag_of(r) in scalars]


def mean_curve(curves: Sequence[Curve]) -> tuple[np.ndarray, np.ndarray]:
    """Mean over curves at the transitions every one of them logged."""
    common = set(curves[0].transitions.tolist())
    for c in curves[1:]:
        common &= set(c.transitions.tolist())
    steps = np.array(sorted(common), dtype=np.int64)
    vals = [np.array([dict(zip(c.transitions.tolist(), c.reward.tolist()))[int(t)] for t in steps])
            for c in curves]
    return steps, (np.mean(vals, axis=0) if steps.size else np.zeros(0))


def _group(curves: Sequence[Curve]) -> dict[tuple[float, str], list[Curve]]:
    groups: dict[tuple[float, str], list[Curve]] = {}
    for c in curves:
        groups.setdefault((c.s, c.regime), []).append(c)
    return groups


def csv_text(curves: Sequence[Curve]) -> str:
    """learning_curves.csv: one row per (run, regime, logged rollout), then the seed means (run "mean")."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    s_key = lambda s: str(int(s)) if float(s).is_integer() else repr(float(s))  # noqa: E731
    for c in sorted(curves, key=lambda c: (c.s, c.run, CURVE_REGIMES.index(c.regime)
                                           if c.regime in CURVE_REGIMES else 99, c.regime)):
        for t, v in zip(c.transitions.tolist(), c.reward.tolist()):
            w.writerow([s_key(c.s), c.run, "" if c.seed is None else c.seed, c.regime, t, repr(v)])
    for (s, regime), group in sorted(_group(curves).items()):
        steps, mean = mean_curve(group)
        for t, v in zip(steps.tolist(), mean.tolist()):
            w.writerow([s_key(s), "mean", "", regime, t, repr(float(v))])
    return buf.getvalue()


def plot_curves(curves: Sequence[Curve], s: float, path: str | Path) -> Path:
    """One figure for constraint ``s``: a panel per regime, seeds thin, their mean thick."""
    from vo_rl.evaluation.plots import REGIME_LINE_COLOURS, _pyplot, _save

    plt = _pyplot()
    mine = [c for c in curves if c.s == s]
    regimes = [r for r in CURVE_REGIMES if any(c.regime == r for c in mine)]
    if not regimes:
        raise UserError(f"no learning curve at s = {s:g}; expected runs trained at that s")
    fig, axes = plt.subplots(1, len(regimes), figsize=(3.6 * len(regimes), 3.2), sharex=True, squeeze=False)
    for ax, regime in zip(axes[0], regimes):
        group = [c for c in mine if c.regime == regime]
        colour = REGIME_LINE_COLOURS.get(regime, "k")
        for c in group:
            ax.plot(c.transitions, c.reward, lw=0.7, alpha=0.45, color=colour, marker=".", ms=2,
                    label=f"seed {c.seed}" if c.seed is not None else c.run)
        steps, mean = mean_curve(group)
        ax.plot(steps, mean, lw=2.2, color=colour, marker="o" if steps.size <= 20 else None, ms=3,
                label=f"mean of {len(group)}")
        ax.set_title(f"reward, {regime}" if regime != "all" else "reward, all regimes", fontsize=10)
        ax.set_xlabel("transitions")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("mean step reward per rollout")
    fig.suptitle(f"PPO learning curves, s = {s:g}")
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def read_curves(run_dirs: Sequence[str | Path]) -> list[Curve]:
    """Every run's curves (UserError when none of them logged any)."""
    curves = [c for r in run_dirs for c in run_curves(r)]
    if not curves:
        raise UserError(f"{list(map(str, run_dirs))}: no reward curves logged; expected runs of `vo-rl train`")
    return curves


def write_curves(run_dirs: Sequence[str | Path], out_dir: str | Path,
                 curves: Sequence[Curve] | None = None) -> dict[str, Path]:
    """learning_curves.csv and learning_curves_s<S>.png of the runs (or of ``curves`` read
    before) into ``out_dir``."""
    out = Path(out_dir)
    curves = read_curves(run_dirs) if curves is None else curves
    paths = {"learning_curves.csv": out / "learning_curves.csv"}
    atomic.write_text(paths["learning_curves.csv"], csv_text(curves))
    for s in sorted({c.s for c in curves}):
        tag = "learning_curves_s" + f"{s:g}".replace(".", "p") + ".png"
        paths[tag] = plot_curves(curves, s, out / tag)
    return paths
