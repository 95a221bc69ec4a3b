"""Evaluation figures (matplotlib, Agg backend): chosen parameters over time, table bars, EPE.

* :func:`plot_parameters` -- FAST threshold, patch size and RANSAC threshold each method applied
  at every frontend update of one (s, rate) evaluation, over the frames played in order, with the
  appearance regime shaded behind (every method sees the same schedule) and trajectory starts
  marked;
* :func:`plot_table_bars` -- one panel per table column, bars per method within each (s, rate)
  block, error bars = spread across seeds;
* :func:`plot_epe_distribution` -- the distribution of per-frame mean EPE per method
  (empirical CDF, log x axis: the tail is what separates methods).

Inputs are per-frame records (dicts with the keys of :data:`vo_rl.scoring.summary.RECORD_KEYS` plus
``regime`` and ``trajectory``) and :class:`vo_rl.evaluation.table.TableRow` s; the functions only draw.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from vo_data import atomic
from vo_rl.evaluation.table import DIRECTION, METRIC_COLUMNS

REGIME_COLOURS = {"nominal": "#ffffff", "blur": "#cfe3f7", "blur_noise": "#f7d9c4"}
#: Line colours of the regimes (curves drawn per regime) and of "all regimes".
REGIME_LINE_COLOURS = {"all": "#222222", "nominal": "#2ca02c", "blur": "#1f77b4", "blur_noise": "#d62728"}
PARAM_PANELS = (("fast_threshold", "FAST threshold"), ("patch_size", "KLT patch [px]"),
                ("ransac_px", "RANSAC ρ [px]"))


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path) -> Path:
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    return Path(path)


def regime_spans(records: Sequence[Mapping[str, Any]]) -> list[tuple[int, int, str]]:
    """Maximal runs of equal ``regime`` as (start, stop, regime) over record positions."""
    spans: list[tuple[int, int, str]] = []
    for i, r in enumerate(records):
        reg = str(r.get("regime"))
        if spans and spans[-1][2] == reg:
            spans[-1] = (spans[-1][0], i + 1, reg)
        else:
            spans.append((i, i + 1, reg))
    return spans


def plot_parameters(records_by_method: Mapping[str, Sequence[Mapping[str, Any]]], path: str | Path,
                    title: str = "") -> Path:
    """Parameters over the played frames per method, regimes shaded (from the first method)."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(PARAM_PANELS), 1, figsize=(11, 6.5), sharex=True)
    first = next(iter(records_by_method.values()), [])
    starts = [i for i, r in enumerate(first) if i == 0 or r.get("trajectory") != first[i - 1].get("trajectory")]
    for ax, (key, label) in zip(axes, PARAM_PANELS):
        for start, stop, reg in regime_spans(first):
            ax.axvspan(start - 0.5, stop - 0.5, color=REGIME_COLOURS.get(reg, "#eeeeee"), lw=0, zorder=0)
        for s in starts[1:]:
            ax.axvline(s - 0.5, color="0.4", lw=0.8, ls="--", zorder=1)
        for method, recs in records_by_method.items():
            ax.step(np.arange(len(recs)), [r.get(key) for r in recs], where="mid", lw=1.2,
                    label=method, zorder=2)
        ax.set_ylabel(label)
    axes[-1].set_xlabel("frontend update (frames in play order; dashed: new trajectory)")
    handles, labels = axes[0].get_legend_handles_labels()
    from matplotlib.patches import Patch

    handles += [Patch(color=c, label=k, ec="0.6") for k, c in REGIME_COLOURS.items()]
    # Above the panels, so no curve is hidden behind it.
    axes[0].legend(handles=handles, ncol=min(len(handles), 6), fontsize=8, loc="lower left",
                   bbox_to_anchor=(0.0, 1.02), frameon=False)
    if title:
        fig.suptitle(title)
    out = _save(fig, path)
    plt.close(fig)
    return out


def plot_table_bars(rows: Sequence[Any], path: str | Path) -> Path:
    """One panel per table column: bars per method in each (s, rate) block, seed spread as error bars."""
    plt = _pyplot()
    blocks = list(dict.fromkeys((r.s, r.rate_hz) for r in rows))
    methods = list(dict.fromkeys(r.method for r in rows))
    n = len(METRIC_COLUMNS)
    ncols = 4
    fig, axes = plt.subplots(-(-n // ncols), ncols, figsize=(4 * ncols, 2.8 * -(-n // ncols)))
    axes = np.atleast_1d(axes).ravel()
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(blocks))
    for ax, col in zip(axes, METRIC_COLUMNS):
        for j, m in enumerate(methods):
            by_block = {(r.s, r.rate_hz): r for r in rows if r.method == m}
            vals = [by_block[b].mean[col] if b in by_block and by_block[b].mean[col] is not None
                    else np.nan for b in blocks]
            errs = [by_block[b].std.get(col) if b in by_block and by_block[b].std.get(col) is not None
                    else 0.0 for b in blocks]
            ax.bar(x + (j - (len(methods) - 1) / 2) * width, vals, width, yerr=errs, capsize=2,
                   label=m)
        ax.set_title(f"{col} {'↑' if DIRECTION[col] > 0 else '↓'}", fontsize=9)
        ax.set_xticks(x, [f"s={b[0]:g}\n{b[1]:g} Hz" for b in blocks], fontsize=7)
    for ax in axes[n:]:
        ax.axis("off")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def plot_epe_distribution(records_by_method: Mapping[str, Sequence[Mapping[str, Any]]],
                          path: str | Path, title: str = "") -> Path:
    """Empirical CDF of the per-frame mean EPE (frames with a defined EPE) per method."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for method, recs in records_by_method.items():
        e = np.sort([float(r["epe_px_mean"]) for r in recs if r.get("epe_px_mean") is not None])
        if e.size:
            ax.step(np.maximum(e, 1e-3), np.arange(1, e.size + 1) / e.size, where="post",
                    label=f"{method} (n={e.size})")
    ax.set_xscale("log")
    ax.set_xlabel("per-frame mean endpoint error [px]")
    ax.set_ylabel("fraction of frames ≤ x")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    out = _save(fig, path)
    plt.close(fig)
    return out
