"""The evaluation table (seed paper, Table IV): one row per (s, rate, method), from per-frame records.

Each run (one method, one trained seed, one s, one rate) is summarised by
:func:`vo_rl.scoring.summary.summarize` over its per-frame records, the same function ``vo-rl track``
prints, so every number is recomputable from the records on disk. A method with several runs
(e.g. RL policies trained with seeds 0, 1, 2) gets the mean of its runs' summaries and their
spread (sample standard deviation, ddof = 1) across seeds: a single seed proves nothing.

Best-of-row marking: within each (s, rate) block, each column's best value is marked (bold in
markdown; lower is better for runtime, EPE, low-feature and over-budget counts, higher for
coverage, feature age and reward; ties are all marked). The paper bolds RL against PSO only;
``among`` restricts the comparison to given methods (``vo-rl evaluate --bold-among RL PSO``),
by default it is the best over all methods of the block.

Files: ``table.csv`` has exactly :data:`TABLE_COLUMNS` (method means across seeds);
``table_std.csv`` the same columns holding the spread across seeds (empty for one run);
``table_runs.csv`` one row per run (``run`` column added); ``table.md`` the paper's layout,
``mean / median`` per cell, ``± std`` where a method has several seeds.

Change rows (:func:`change_rows`): per (s, rate) block, each column's change of one method's mean
against another's (the paper: RL vs PSO) in %, ``100 (a - b) / |b|``: negative means RL is lower,
so for runtime, EPE and the counts negative is better, for coverage, feature age and reward
positive is. A count that is 0 for both is a 0 % change; against a baseline of 0 it is undefined.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from vo_data import atomic
from vo_data.errors import UserError
from vo_rl.scoring.summary import summarize

#: Columns of table.csv, in order.
TABLE_COLUMNS = ("s", "rate_hz", "method", "runtime_ms_mean", "runtime_ms_median", "epe_px_mean",
                 "epe_px_median", "coverage_mean", "coverage_median", "feature_age_mean",
                 "feature_age_median", "n_fts_lt8", "n_fts_lt20", "over_budget_frames",
                 "reward_mean")
#: The statistics columns (what is averaged over seeds and marked best).
METRIC_COLUMNS = TABLE_COLUMNS[3:]
#: +1: higher is better, -1: lower is better.
DIRECTION = {"runtime_ms_mean": -1, "runtime_ms_median": -1, "epe_px_mean": -1,
             "epe_px_median": -1, "coverage_mean": +1, "coverage_median": +1,
             "feature_age_mean": +1, "feature_age_median": +1, "n_fts_lt8": -1, "n_fts_lt20": -1,
             "over_budget_frames": -1, "reward_mean": +1}
COUNT_COLUMNS = ("n_fts_lt8", "n_fts_lt20", "over_budget_frames")


@dataclass(frozen=True)
class RunSummary:
    """One run's statistics: ``values`` maps :data:`METRIC_COLUMNS` to a number or None."""

    s: float
    rate_hz: float
    method: str
    run: str
    n_frames: int
    values: dict[str, float | None]


@dataclass(frozen=True)
class TableRow:
    """One (s, rate, method) row: mean and spread over its runs (None where undefined)."""

    s: float
    rate_hz: float
    method: str
    runs: tuple[str, ...]
    mean: dict[str, float | None]
    std: dict[str, float | None] = field(default_factory=dict)

    @property
    def n_runs(self) -> int:
        return len(self.runs)


def summarize_run(records: Iterable[Mapping[str, Any]], *, s: float, rate_hz: float, method: str,
                  run: str) -> RunSummary:
    """:func:`vo_rl.scoring.summary.summarize` of one run's records, restricted to the table's columns."""
    summary = summarize(records)
    return RunSummary(s=float(s), rate_hz=float(rate_hz), method=method, run=run,
                      n_frames=int(summary["n_frames"]),
                      values={c: summary[c] for c in METRIC_COLUMNS})


def aggregate(runs: Sequence[RunSummary], method_order: Sequence[str] | None = None) -> list[TableRow]:
    """Group run summaries into (s, rate, method) rows, sorted by s, rate, then method order.

    Args:
        runs: one summary per run.
        method_order: method order inside a block (default: first appearance in ``runs``).

    Returns:
        Rows with the mean over runs per column (None if no run defines it) and the sample
        standard deviation (None with fewer than two defined values).
    """
    order = list(dict.fromkeys(method_order or [])) + [r.method for r in runs]
    rank = {m: i for i, m in reversed(list(enumerate(order)))}
    groups: dict[tuple[float, float, str], list[RunSummary]] = {}
    for r in runs:
        groups.setdefault((r.s, r.rate_hz, r.method), []).append(r)
    rows = []
    for (s, rate, method), members in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1],
                                                                             rank[kv[0][2]])):
        mean: dict[str, float | None] = {}
        std: dict[str, float | None] = {}
        for c in METRIC_COLUMNS:
            v = np.array([m.values[c] for m in members if m.values[c] is not None], dtype=np.float64)
            mean[c] = float(v.mean()) if v.size else None
            std[c] = float(v.std(ddof=1)) if v.size >= 2 else None
        rows.append(TableRow(s=s, rate_hz=rate, method=method, runs=tuple(m.run for m in members),
                             mean=mean, std=std))
    return rows


def best_cells(rows: Sequence[TableRow], among: Sequence[str] | None = None) -> set[tuple[int, str]]:
    """(row index, column) of each column's best value within every (s, rate) block.

    Args:
        rows: table rows.
        among: compare only these methods (the paper: RL and PSO); None compares all.
    """
    best: set[tuple[int, str]] = set()
    blocks: dict[tuple[float, float], list[int]] = {}
    for i, r in enumerate(rows):
        if among is None or r.method in among:
            blocks.setdefault((r.s, r.rate_hz), []).append(i)
    for idx in blocks.values():
        if len(idx) < 2:
            continue  # nothing to compare against
        for c in METRIC_COLUMNS:
            vals = [(i, rows[i].mean[c]) for i in idx if rows[i].mean[c] is not None]
            if not vals:
                continue
            target = max(DIRECTION[c] * v for _, v in vals)
            best.update((i, c) for i, v in vals if math.isclose(DIRECTION[c] * v, target,
                                                                rel_tol=1e-12, abs_tol=1e-12))
    return best


@dataclass(frozen=True)
class ChangeRow:
    """One (s, rate) block's change of ``method`` against ``baseline``: column -> % (None: undefined)."""

    s: float
    rate_hz: float
    method: str
    baseline: str
    pct: dict[str, float | None]

    @property
    def label(self) -> str:
        return f"{self.method} vs {self.baseline} [%]"


def pct_change(value: float | None, baseline: float | None) -> float | None:
    """``100 (value - baseline) / |baseline|``; 0 when both are 0, None when undefined."""
    if value is None or baseline is None:
        return None
    if baseline == 0:
        return 0.0 if value == 0 else None
    return 100.0 * (float(value) - float(baseline)) / abs(float(baseline))


def change_rows(rows: Sequence[TableRow], method: str = "RL", baseline: str = "PSO") -> list[ChangeRow]:
    """The change of ``method`` against ``baseline`` in every (s, rate) block holding both."""
    by_block: dict[tuple[float, float], dict[str, TableRow]] = {}
    for r in rows:
        by_block.setdefault((r.s, r.rate_hz), {})[r.method] = r
    out = []
    for (s, rate), block in by_block.items():
        if method in block and baseline in block:
            a, b = block[method].mean, block[baseline].mean
            out.append(ChangeRow(s=s, rate_hz=rate, method=method, baseline=baseline,
                                 pct={c: pct_change(a[c], b[c]) for c in METRIC_COLUMNS}))
    return out


# --- writers ----------------------------------------------------------------------------------

def _num(v: float | None, column: str) -> str:
    if v is None:
        return ""
    if column in COUNT_COLUMNS and float(v).is_integer():
        return str(int(v))
    return repr(float(v))


def _key(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else repr(float(v))


def csv_text(rows: Sequence[TableRow], which: str = "mean", changes: Sequence[ChangeRow] = ()) -> str:
    """table.csv (``which="mean"``) or table_std.csv (``"std"``) as text; ``changes`` add one row
    per block after its methods, method ``"RL vs PSO [%]"``, holding the changes in %."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(TABLE_COLUMNS)
    for item in _interleave(rows, changes):
        if isinstance(item, ChangeRow):
            w.writerow([_key(item.s), _key(item.rate_hz), item.label]
                       + ["" if item.pct[c] is None else repr(item.pct[c]) for c in METRIC_COLUMNS])
            continue
        vals = item.mean if which == "mean" else item.std
        w.writerow([_key(item.s), _key(item.rate_hz), item.method]
                   + [_num(vals.get(c), c) for c in METRIC_COLUMNS])
    return buf.getvalue()


def _interleave(rows: Sequence[TableRow], changes: Sequence[ChangeRow]) -> list[Any]:
    """Rows in order, each block's change row after the block's last row."""
    pending = {(c.s, c.rate_hz): c for c in changes}
    out: list[Any] = []
    for i, r in enumerate(rows):
        out.append(r)
        last = i + 1 == len(rows) or (rows[i + 1].s, rows[i + 1].rate_hz) != (r.s, r.rate_hz)
        if last and (r.s, r.rate_hz) in pending:
            out.append(pending.pop((r.s, r.rate_hz)))
    return out


def runs_csv_text(runs: Sequence[RunSummary]) -> str:
    """table_runs.csv as text: one row per run, columns ``s, rate_hz, method, run, n_frames, ...``."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(TABLE_COLUMNS[:3] + ("run", "n_frames") + METRIC_COLUMNS)
    for r in runs:
        w.writerow([_key(r.s), _key(r.rate_hz), r.method, r.run, r.n_frames]
                   + [_num(r.values[c], c) for c in METRIC_COLUMNS])
    return buf.getvalue()


def read_runs_csv(path: str | Path) -> list[RunSummary]:
    """The runs of a table_runs.csv (as :func:`runs_csv_text` writes it; values round-trip exactly).

    Raises:
        UserError: a missing file, or a header without the table's columns.
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such file; expected table_runs.csv written by `vo-rl evaluate`")
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        want = TABLE_COLUMNS[:3] + ("run", "n_frames") + METRIC_COLUMNS
        missing = [c for c in want if c not in (reader.fieldnames or ())]
        if missing:
            raise UserError(f"{path}: columns {missing} missing; expected the header {list(want)}")
        return [RunSummary(s=float(r["s"]), rate_hz=float(r["rate_hz"]), method=r["method"], run=r["run"],
                           n_frames=int(r["n_frames"]),
                           values={c: float(r[c]) if r[c] != "" else None for c in METRIC_COLUMNS})
                for r in reader]


def _fmt(v: float | None, column: str) -> str:
    if v is None:
        return "–"
    if column in COUNT_COLUMNS:
        return str(int(v)) if float(v).is_integer() else f"{v:.1f}"
    return f"{v:.3f}"


def _cell(row: TableRow, column: str, bold: bool) -> str:
    text = _fmt(row.mean[column], column)
    if row.std.get(column) is not None:
        sd = row.std[column]
        text += f" ± {sd:.1f}" if column in COUNT_COLUMNS else f" ± {_fmt(sd, column)}"
    return f"**{text}**" if bold else text


#: Markdown headers: (title, columns shown as mean / median).
_MD_GROUPS = (("Runtime [ms] ↓", ("runtime_ms_mean", "runtime_ms_median")),
              ("Endpoint error [px] ↓", ("epe_px_mean", "epe_px_median")),
              ("Coverage ↑", ("coverage_mean", "coverage_median")),
              ("Feature age [frames] ↑", ("feature_age_mean", "feature_age_median")),
              ("N_fts < 8 ↓", ("n_fts_lt8",)), ("N_fts < 20 ↓", ("n_fts_lt20",)),
              ("Over budget frames ↓", ("over_budget_frames",)), ("Reward ↑", ("reward_mean",)))


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{v:+.1f} %"


def markdown_text(rows: Sequence[TableRow], best: set[tuple[int, str]] | None = None,
                  note: str = "", changes: Sequence[ChangeRow] = ()) -> str:
    """table.md as text: the paper's layout, best-of-row values in bold, ``changes`` as an italic
    row after each block's methods."""
    best = best_cells(rows) if best is None else best
    head = ["s", "Rate", "Method", "Seeds"] + [g for g, _ in _MD_GROUPS]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 3 + ["---:"] * (len(head) - 3)) + "|"]
    index = {id(r): i for i, r in enumerate(rows)}
    for item in _interleave(rows, changes):
        if isinstance(item, ChangeRow):
            cells = [_key(item.s), f"{_key(item.rate_hz)} Hz", f"*{item.label}*", ""]
            cells += [" / ".join(_pct(item.pct[c]) for c in cols) for _, cols in _MD_GROUPS]
            lines.append("| " + " | ".join(cells) + " |")
            continue
        i, r = index[id(item)], item
        cells = [_key(r.s), f"{_key(r.rate_hz)} Hz", r.method, str(r.n_runs)]
        for _, cols in _MD_GROUPS:
            cells.append(" / ".join(_cell(r, c, (i, c) in best) for c in cols))
        lines.append("| " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    if note:
        text += "\n" + note.strip() + "\n"
    return text


def write_tables(out_dir: str | Path, runs: Sequence[RunSummary], rows: Sequence[TableRow],
                 among: Sequence[str] | None = None) -> dict[str, Path]:
    """Write table.csv, table_std.csv, table_runs.csv and table.md into ``out_dir``.

    Returns:
        The written paths by name.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    best = best_cells(rows, among)
    how = ("RL vs PSO style: best among " + ", ".join(among)) if among else "best over all methods"
    note = (f"Bold: {how} at the same s and rate. Cells are mean / median over frames; "
            "`± x` is the standard deviation across the seeds of a method. Runtime is the runtime "
            "model's estimate on the reference platform; EPE and feature age exclude frames "
            "without valid correspondences.")
    paths = {"table.csv": out / "table.csv", "table_std.csv": out / "table_std.csv",
             "table_runs.csv": out / "table_runs.csv", "table.md": out / "table.md"}
    atomic.write_text(paths["table_std.csv"], csv_text(rows, "std"))
    atomic.write_text(paths["table_runs.csv"], runs_csv_text(runs))
    atomic.write_text(paths["table.csv"], csv_text(rows, "mean"))
    atomic.write_text(paths["table.md"], markdown_text(rows, best, note))
    return paths
