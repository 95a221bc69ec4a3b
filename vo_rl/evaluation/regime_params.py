"""The parameters each method chose, per appearance regime: what an adaptive policy changes with the image.

From the per-update records of ``vo-rl evaluate`` (every method played on the same frames and
regime schedule), the mean, standard deviation and count of FAST threshold, KLT patch size and
RANSAC threshold per (s, rate, run, regime). A static method shows one value in every regime; a
policy that adapts shows different ones. ``evaluate``'s ``plots/params_s*_*hz.png`` draw the same
parameters over time; this is their per-regime summary (``params_by_regime.csv`` and one figure per s).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from vo_data import atomic
from vo_rl.evaluation.plots import PARAM_PANELS, REGIME_LINE_COLOURS, _pyplot, _save

PARAMS = tuple(k for k, _ in PARAM_PANELS)
REGIME_ORDER = ("nominal", "blur", "blur_noise")


def regime_stats(records: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """``regime -> {"n": count, "<param>_mean": ..., "<param>_std": ...}`` over ``records``
    (population standard deviation, ddof = 0)."""
    by: dict[str, list[Mapping[str, Any]]] = {}
    for r in records:
        by.setdefault(str(r.get("regime")), []).append(r)
    out = {}
    for regime in sorted(by, key=lambda g: (REGIME_ORDER.index(g) if g in REGIME_ORDER else 99, g)):
        recs = by[regime]
        row: dict[str, Any] = {"n": len(recs)}
        for p in PARAMS:
            v = np.array([float(r[p]) for r in recs if r.get(p) is not None])
            row[f"{p}_mean"] = float(v.mean()) if v.size else None
            row[f"{p}_std"] = float(v.std()) if v.size else None
        out[regime] = row
    return out


#: One entry of the summary: (s, rate_hz, method, run) -> regime_stats
Key = tuple[float, float, str, str]


def csv_text(stats: Mapping[Key, dict[str, dict[str, Any]]]) -> str:
    """params_by_regime.csv: one row per (s, rate, method, run, regime)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["s", "rate_hz", "method", "run", "regime", "n"]
               + [f"{p}_{m}" for p in PARAMS for m in ("mean", "std")])
    num = lambda v: str(int(v)) if float(v).is_integer() else repr(float(v))  # noqa: E731
    for (s, rate, method, run), per in stats.items():
        for regime, row in per.items():
            w.writerow([num(s), num(rate), method, run, regime, row["n"]]
                       + ["" if row[f"{p}_{m}"] is None else repr(row[f"{p}_{m}"])
                          for p in PARAMS for m in ("mean", "std")])
    return buf.getvalue()


def plot_by_regime(stats: Mapping[Key, dict[str, dict[str, Any]]], s: float, path: str | Path) -> Path:
    """One figure for ``s``: rows = parameters, columns = rates; per regime, each run's mean ± std."""
    plt = _pyplot()
    mine = {k: v for k, v in stats.items() if k[0] == s}
    rates = sorted({k[1] for k in mine})
    runs = list(dict.fromkeys((k[2], k[3]) for k in mine))
    fig, axes = plt.subplots(len(PARAMS), len(rates), figsize=(3.8 * len(rates), 2.4 * len(PARAMS)),
                             squeeze=False, sharex=True)
    width = 0.8 / max(len(runs), 1)
    cmap = plt.get_cmap("tab10")
    for j, rate in enumerate(rates):
        for i, (param, label) in enumerate(PARAM_PANELS):
            ax = axes[i][j]
            for k, (method, run) in enumerate(runs):
                per = mine.get((s, rate, method, run), {})
                regs = [g for g in REGIME_ORDER if g in per]
                x = np.array([REGIME_ORDER.index(g) for g in regs]) + (k - (len(runs) - 1) / 2) * width
                ax.errorbar(x, [per[g][f"{param}_mean"] for g in regs],
                            yerr=[per[g][f"{param}_std"] for g in regs], fmt="o", ms=4, capsize=2,
                            color=cmap(k % 10), label=method if method == run else f"{method} [{run}]")
            for g, name in enumerate(REGIME_ORDER):
                ax.axvspan(g - 0.45, g + 0.45, color=REGIME_LINE_COLOURS[name], alpha=0.06, lw=0)
            ax.set_xticks(range(len(REGIME_ORDER)), REGIME_ORDER, fontsize=8)
            if j == 0:
                ax.set_ylabel(label)
            if i == 0:
                ax.set_title(f"{rate:g} Hz", fontsize=10)
    handles, labels = axes[0][0].get_legend_handles_labels()
    # title and legend get their own band above the panels (inches -> figure fraction), so a long
    # legend never covers the rate titles
    ncol = max(1, min(len(labels), 4))
    h = fig.get_figheight()
    top = 1.0 - (0.45 + 0.2 * -(-len(labels) // ncol)) / h
    fig.tight_layout(rect=(0, 0, 1, top))
    fig.legend(handles, labels, loc="lower center", ncol=ncol, fontsize=8, bbox_to_anchor=(0.5, top),
               frameon=False)
    fig.suptitle(f"Parameters chosen per regime (mean ± std over updates), s = {s:g}", y=1.0 - 0.08 / h,
                 va="top")
    out = _save(fig, path)
    plt.close(fig)
    return out


def write_regime_params(records_of: Mapping[Key, Sequence[Mapping[str, Any]]],
                        out_dir: str | Path) -> dict[str, Path]:
    """params_by_regime.csv and params_by_regime_s<S>.png into ``out_dir``."""
    out = Path(out_dir)
    stats = {k: regime_stats(v) for k, v in records_of.items()}
    paths = {"params_by_regime.csv": atomic.write_text(out / "params_by_regime.csv", csv_text(stats))}
    for s in sorted({k[0] for k in stats}):
        name = "params_by_regime_s" + f"{s:g}".replace(".", "p") + ".png"
        paths[name] = plot_by_regime(stats, s, out / name)
    return paths
