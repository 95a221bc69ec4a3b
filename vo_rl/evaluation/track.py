"""``vo-rl track``: the frontend over one store trajectory at fixed parameters.

Three layers, kept apart:

- :func:`frame_record` turns one frontend update and its ground truth into the per-frame record
  (:data:`vo_rl.scoring.summary.RECORD_KEYS` plus the reward's terms), pure.
- :func:`track_frames` runs a frontend over an iterable of frames and yields records, pure
  apart from the wall clock the frontend reads.
- :func:`iter_frames` reads a trajectory chunk by chunk (never the whole trajectory) and
  :func:`run_track` ties it together: records to JSON Lines, the Table IV summary
  (:func:`vo_rl.scoring.summary.summarize`), a figure.

Frames: the regime stream ``images/<regime>`` when the store has it complete, else the OpenCV
grey of ``rgb`` (``cv2.COLOR_RGB2GRAY``, the same conversion the augment stage uses for nominal),
with a notice. Update ``t`` tracks frame ``t-1`` -> ``t`` and is scored against ``flow_px[t-1]``;
update 0 has nothing to track (no correspondences: Q = 0, F = 1, EPE and feature age null).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import cv2
import numpy as np

from vo_data import atomic, lock
from vo_data import store as vstore
from vo_data.errors import UserError
from vo_data.progress import progress_bar
from vo_data.regimes import Regime
from vo_data.store import ChunkReader
from vo_rl.frontend import KLTFrontend
from vo_rl.scoring.record import Frame, frame_record, write_jsonl
from vo_rl.scoring.reward import RewardConfig
from vo_rl.scoring.runtime_model import RuntimeModelConfig
from vo_rl.scoring.summary import summarize


def warm_up(frontend: Any, gray: np.ndarray, params: Any) -> None:
    """Run both update paths (detect-only and track) once on ``gray``, then reset the frontend.

    The first calls compile or load the numba kernels (hundreds of ms); without this the first
    measured runtimes would time the compiler, not the frontend.
    """
    frontend.reset()
    frontend.update(gray, params)
    frontend.update(gray, params)
    frontend.reset()


def track_frames(frontend: Any, frames: Iterable[Frame], params: Any, reward_cfg: RewardConfig,
                 runtime_cfg: RuntimeModelConfig,
                 params_at: Callable[[int], Any] | None = None,
                 observe: Callable[[Frame, dict, Any], None] | None = None) -> Iterator[tuple[dict, Any]]:
    """Run ``frontend`` (already reset) over ``frames``; yield (record, UpdateResult) per frame.

    ``params_at(frame_index)``, when given, chooses the parameters per frame instead of ``params``;
    ``observe(frame, record, update)``, when given, sees each update (the overlay video).
    """
    for f in frames:
        p = params_at(f.index) if params_at is not None else params
        upd = frontend.update(f.gray, p)
        rec = frame_record(f.index, upd, p, f.flow_px, f.flow_mask, f.gray.shape, reward_cfg, runtime_cfg)
        if observe is not None:
            observe(f, rec, upd)
        yield rec, upd


# ----------------------------------------------------------------------------- store reading
def image_source(group: Any, regime: Regime) -> str:
    """Path of the array the frames come from: ``images/<regime>`` if complete, else ``rgb``."""
    return regime.array_path if vstore.is_array_complete(group, regime.array_path) else "rgb"


def iter_frames(group: Any, source: str, start: int = 0, stop: int | None = None,
                prefetch: bool = True) -> Iterator[Frame]:
    """Frames ``start .. stop-1`` of a trajectory group, read one zarr chunk at a time.

    Args:
        group: a trajectory group (``vo_data.store.trajectory_group``).
        source: ``images/<regime>`` ((T,H,W) uint8) or ``rgb`` ((T,H,W,3), converted to grey).
        start, stop: frame range (stop None: to the end).
        prefetch: read the next chunk in a background thread.
    """

    n = int(group[source].shape[0])
    stop = n if stop is None else min(int(stop), n)
    if not (0 <= start <= stop):
        raise UserError(f"frames {start}..{stop}: expected 0 <= start <= stop <= {n}")
    ex = ThreadPoolExecutor(1, thread_name_prefix="vo-rl-track") if prefetch else None
    try:
        img = ChunkReader(group[source], ex)
        flow = ChunkReader(group["flow_px"], ex)
        mask = ChunkReader(group["flow_mask"], ex)
        for t in range(start, stop):
            for r, i in ((img, t), (flow, t - 1), (mask, t - 1)):
                if i >= 0 and i % r.chunk_len == 0:
                    r.request(r.chunk_of(i) + 1)
            g = img.row(t)
            if source == "rgb":
                g = cv2.cvtColor(np.ascontiguousarray(g), cv2.COLOR_RGB2GRAY)
            if t == 0:
                yield Frame(t, np.ascontiguousarray(g), None, None)
            else:
                yield Frame(t, np.ascontiguousarray(g), np.asarray(flow.row(t - 1)),
                            np.asarray(mask.row(t - 1)))
    finally:
        if ex is not None:
            ex.shutdown(wait=False, cancel_futures=True)


def intrinsics(group: Any) -> np.ndarray:
    """(3, 3) float64 K of a trajectory group."""
    return np.asarray(group.attrs["K"], dtype=np.float64).reshape(3, 3)


# ----------------------------------------------------------------------------- the command
@dataclass(frozen=True)
class TrackResult:
    """What :func:`run_track` produced."""

    records: list[dict[str, Any]]
    summary: dict[str, Any]
    source: str            # the array the frames came from
    rate_hz: float


def run_track(store: str, trajectory: str, regime: Regime, params: Any, frontend_cfg: Any,
              reward_cfg: RewardConfig = RewardConfig(),
              runtime_cfg: RuntimeModelConfig = RuntimeModelConfig(), *,
              max_frames: int | None = None, json_out: str | Path | None = None,
              plot_out: str | Path | None = None, video_out: str | Path | None = None,
              notice: Callable[[str], None] = print, progress: bool = True) -> TrackResult:
    """Run the frontend over one trajectory at fixed parameters; write records and a figure.

    Args:
        store: store path or URL.
        trajectory: ``ENV/DIFFICULTY/TRAJ``.
        regime: which image stream to use (falls back to grey of ``rgb`` with a notice).
        params: ``FrontendParams`` applied at every update.
        frontend_cfg: ``FrontendConfig``.
        reward_cfg, runtime_cfg: reward budget and runtime model.
        max_frames: only the first N frames.
        json_out: JSON Lines path, one record per update (written whole, then renamed).
        plot_out: PNG path for :func:`plot_track`.
        video_out: track-overlay video path (:mod:`vo_rl.evaluation.video`), one frame per update
            at the store's rate.
        notice: where notices go (the fallback to ``rgb``).
        progress: show a rich progress bar.
    """
    for path, what in ((json_out, "--json"), (plot_out, "--plot")):
        if path is not None:
            lock.check_output_file(path, what)
    root = vstore.open_store(store, "r")
    group = vstore.trajectory_group(root, trajectory)
    if not vstore.is_complete(group):
        raise UserError(f"{store}: trajectory {trajectory} is not complete; expected a finished "
                        "`vo-data convert` (rerun it)")
    source = image_source(group, regime)
    if source == "rgb":
        notice(f"notice: {trajectory} has no complete {regime.array_path}; using the OpenCV grey "
               "of rgb instead (nominal images; run `vo-data augment` for the regime streams)")
    rate_hz = float(group.attrs["rate_hz"])
    n = int(group[source].shape[0]) if max_frames is None else min(int(max_frames),
                                                                    int(group[source].shape[0]))
    budget_ms = reward_cfg.budget_ms / (reward_cfg.s * runtime_cfg.beta0)
    video = None
    if video_out is not None:
        from vo_rl.evaluation.video import TrackVideo

        video = TrackVideo(video_out, int(group.attrs["width"]), int(group.attrs["height"]), rate_hz,
                           (frontend_cfg.grid_x, frontend_cfg.grid_y), budget_ms,
                           title=f"{trajectory} [{source}]")
    frontend = KLTFrontend(frontend_cfg, intrinsics(group))
    if n > 0:
        warm_up(frontend, next(iter_frames(group, source, 0, 1, prefetch=False)).gray, params)
    extra = {"trajectory": trajectory, "regime": regime.value, "image_source": source,
             "rate_hz": rate_hz, "s": reward_cfg.s}
    records: list[dict[str, Any]] = []
    stamps = np.asarray(group["stamp_s"][:n], np.float64) if video is not None else None
    observe = (None if video is None else
               lambda f, rec, upd: video.add(f.gray, upd, rec, regime.value, float(stamps[f.index])))
    it = track_frames(frontend, iter_frames(group, source, 0, n), params, reward_cfg, runtime_cfg,
                      observe=observe)
    try:
        if progress:
            with progress_bar(f"track {trajectory} [{source}]", unit="frames") as bar:
                task = bar.add_task(f"track {trajectory} [{source}]", total=n)
                for rec, _ in it:
                    records.append({**rec, **extra})
                    bar.advance(task)
        else:
            records = [{**rec, **extra} for rec, _ in it]
    except BaseException:
        if video is not None:
            video.abort()
        raise
    if video is not None:
        video.close()
    summary = summarize(records)
    if json_out is not None:
        write_jsonl(json_out, records)
    if plot_out is not None:
        plot_track(records, plot_out, title=f"{trajectory} [{source}] {rate_hz:g} Hz",
                   budget_ms=budget_ms)
    return TrackResult(records=records, summary=summary, source=source, rate_hz=rate_hz)


def plot_track(records: Sequence[dict[str, Any]], path: str | Path, title: str = "",
               budget_ms: float | None = None) -> Path:
    """Features, EPE and runtime over frames (matplotlib, Agg), written as PNG.

    ``budget_ms`` draws the budget on the runtime model's platform (B / (s beta0)).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def col(key):
        return np.array([np.nan if r.get(key) is None else float(r[key]) for r in records])

    t = col("frame")
    fig, ax = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    ax[0].plot(t, col("n_features"), label="features (raw)")
    ax[0].plot(t, col("n_tracked"), label="tracked")
    ax[0].plot(t, col("n_valid"), label="valid GT correspondences", lw=0.8)
    for y in (8, 20):
        ax[0].axhline(y, color="grey", ls=":", lw=0.8)
    ax[0].set_ylabel("count")
    ax[0].legend(loc="upper right", fontsize=8)
    ax[1].plot(t, col("epe_px_mean"), label="EPE mean")
    ax[1].plot(t, col("epe_px_median"), label="EPE median")
    ax[1].set_yscale("log")
    ax[1].set_ylabel("EPE [px]")
    ax[1].legend(loc="upper right", fontsize=8)
    ax[2].plot(t, col("runtime_model_ms"), label="runtime model")
    ax[2].plot(t, col("runtime_measured_ms"), label="measured", lw=0.8)
    if budget_ms is not None:
        ax[2].axhline(budget_ms, color="red", ls="--", lw=0.8, label="budget (model platform)")
    ax[2].set_ylabel("runtime [ms]")
    ax[2].set_xlabel("frame")
    ax[2].legend(loc="upper right", fontsize=8)
    if title:
        ax[0].set_title(title)
    fig.tight_layout()
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
    return Path(path)


def summary_table(summary: dict[str, Any], title: str = "") -> Any:
    """A rich Table of the paper's Table IV columns, one row per column (mean / median)."""
    from rich.table import Table

    def f(v: Any, fmt: str = "{:.3f}") -> str:
        return "—" if v is None else fmt.format(v)

    tab = Table(title=title or None)
    tab.add_column("Table IV column")
    tab.add_column("mean", justify="right")
    tab.add_column("median", justify="right")
    for label, key in (("Runtime, model (ms)", "runtime_ms"),
                       ("Runtime, measured (ms)", "runtime_measured_ms"),
                       ("Endpoint error (px)", "epe_px"), ("Coverage", "coverage"),
                       ("Feature age (frames)", "feature_age")):
        tab.add_row(label, f(summary.get(f"{key}_mean")), f(summary.get(f"{key}_median")))
    for label, key in (("Frames with N_fts < 8", "n_fts_lt8"), ("Frames with N_fts < 20", "n_fts_lt20"),
                       ("Over-budget frames", "over_budget_frames"), ("Frames", "n_frames")):
        tab.add_row(label, str(summary[key]), "")
    tab.add_row("Reward", f(summary.get("reward_mean")), "")
    return tab
