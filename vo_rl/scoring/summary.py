"""Summary statistics of per-frame records, with the columns of the seed paper's Table IV.

One function, :func:`summarize`, used by ``vo-rl track`` and by evaluation, so that a table is
always recomputable from its per-frame records. Statistics are over frames: mean and median of
the per-frame values. Endpoint error and feature age exclude frames without valid
correspondences (their per-frame value is None), as in the paper; the EPE's per-frame value is the
frame's mean EPE (``epe_px_mean``), so ``epe_px_median`` is the median over frames of it. ``n_fts_lt8`` / ``n_fts_lt20``
count frames whose raw frontend feature count is below 8 / 20.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping

import numpy as np

#: Keys of every per-frame record (one JSON Lines record per frontend update).
RECORD_KEYS = ("frame", "n_features", "n_tracked", "epe_px_mean", "epe_px_median", "coverage",
               "feature_age_mean", "n_klt", "n_ransac", "N_ransac", "runtime_model_ms",
               "runtime_measured_ms", "over_budget", "reward", "fast_threshold", "patch_size",
               "ransac_px")

#: Keys of :func:`summarize`'s result, in table order.
SUMMARY_KEYS = ("n_frames", "runtime_ms_mean", "runtime_ms_median", "runtime_measured_ms_mean",
                "runtime_measured_ms_median", "epe_px_mean", "epe_px_median", "coverage_mean",
                "coverage_median", "feature_age_mean", "feature_age_median", "n_fts_lt8",
                "n_fts_lt20", "over_budget_frames", "reward_mean")


def _values(records: list[Mapping[str, Any]], key: str) -> np.ndarray:
    vals = [r.get(key) for r in records]
    return np.array([float(v) for v in vals if v is not None and math.isfinite(float(v))])


def _mean(v: np.ndarray) -> float | None:
    return float(v.mean()) if v.size else None


def _median(v: np.ndarray) -> float | None:
    return float(np.median(v)) if v.size else None


def summarize(records: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Table IV statistics of per-frame records (see :data:`RECORD_KEYS`).

    Returns:
        A dict with :data:`SUMMARY_KEYS`; ``runtime_ms_*`` is the runtime model's estimate and
        ``runtime_measured_ms_*`` the measured wall time, both in ms; undefined values are None.
    """
    recs = list(records)
    runtime = _values(recs, "runtime_model_ms")
    measured = _values(recs, "runtime_measured_ms")
    epe = _values(recs, "epe_px_mean")
    cov = _values(recs, "coverage")
    age = _values(recs, "feature_age_mean")
    reward = _values(recs, "reward")
    n_fts = np.array([int(r["n_features"]) for r in recs])
    return {
        "n_frames": len(recs),
        "runtime_ms_mean": _mean(runtime), "runtime_ms_median": _median(runtime),
        "runtime_measured_ms_mean": _mean(measured),
        "runtime_measured_ms_median": _median(measured),
        "epe_px_mean": _mean(epe), "epe_px_median": _median(epe),
        "coverage_mean": _mean(cov), "coverage_median": _median(cov),
        "feature_age_mean": _mean(age), "feature_age_median": _median(age),
        "n_fts_lt8": int((n_fts < 8).sum()), "n_fts_lt20": int((n_fts < 20).sum()),
        "over_budget_frames": int(sum(bool(r["over_budget"]) for r in recs)),
        "reward_mean": _mean(reward),
    }
