"""``vo-rl calibrate-runtime``: fit the paper's runtime model (Table II) on this machine.

The frontend runs over stretches of the store's trajectories, each with one random parameter
setting (FAST threshold, patch size, RANSAC threshold drawn uniformly from their Table I grids)
and a random available image stream; every update gives one sample: the counters
``n_klt, w, n_ransac, N_ransac`` and the measured wall time (total and per section). The model
is fitted to the total update time by non-negative least squares, leaving out timing outliers
(pre-emption spikes on a shared machine; :func:`vo_rl.scoring.runtime_model.fit_trimmed`); the KLT and RANSAC sections are also fitted on
their own terms, when the frontend reports those sections, to show how well each term explains
its own section. Timings are taken on whatever else the machine is doing: run it on a quiet one.
"""

from __future__ import annotations

import enum
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import yaml

from vo_data import atomic, lock
from vo_data import store as vstore
from vo_data.config import check_range, config_to_dict
from vo_data.errors import UserError
from vo_data.progress import progress_bar
from vo_data.regimes import Regime
from vo_rl.evaluation.track import image_source, intrinsics, iter_frames, warm_up
from vo_rl.frontend import KLTFrontend
from vo_rl.scoring import params as action_params
from vo_rl.scoring import runtime_model as rm
from vo_rl.scoring.record import measured_ms
from vo_rl.scoring.runtime_model import RuntimeFit, RuntimeModelConfig

#: Section-name fragments of ``UpdateResult.timings_s`` that hold the KLT and RANSAC work.
KLT_SECTION = "klt"
RANSAC_SECTION = "ransac"


class Clock(str, enum.Enum):
    """Which time the total-update fit uses."""

    CPU = "cpu"     # process CPU time around the update: not inflated by waiting for a core
    WALL = "wall"   # the frontend's own wall-clock ``total`` section


@dataclass(frozen=True)
class CalibrationConfig:
    """Settings of a calibration run.

    Attributes:
        frames: consecutive frontend updates per parameter setting.
        settings: number of random parameter settings.
        seed: seeds the settings, trajectories, start frames and streams.
        warmup_frames: untimed updates first (numba compilation, caches), in pairs.
        beta0: slowdown from this machine to the target hardware, saved with the fit.
        clock: time fitted for the total update (see :class:`Clock`); sections are wall time.
    """

    frames: int = 40
    settings: int = 30
    seed: int = 0
    warmup_frames: int = 5
    beta0: float = 10.0
    clock: Clock = Clock.CPU

    def __post_init__(self) -> None:
        check_range("frames", self.frames, 2, 10**6)
        check_range("settings", self.settings, 1, 10**6)
        check_range("warmup_frames", self.warmup_frames, 0, 10**6)
        check_range("beta0", self.beta0, 0.0, 1e6, lo_open=True)
        if not isinstance(self.clock, Clock):
            raise UserError(f"clock = {self.clock!r} is not allowed; expected one of "
                            f"{[c.value for c in Clock]}")


@dataclass(frozen=True)
class Samples:
    """One row per frontend update; times in us."""

    n_klt: np.ndarray
    patch_size_px: np.ndarray
    n_ransac: np.ndarray
    N_ransac: np.ndarray
    total_us: np.ndarray          # wall time of the whole update (frontend's ``total``)
    cpu_us: np.ndarray            # process CPU time of the update
    klt_us: np.ndarray | None     # None when the frontend reports no KLT section
    ransac_us: np.ndarray | None

    @property
    def X(self) -> np.ndarray:
        return rm.design_matrix(self.n_klt, self.patch_size_px, self.n_ransac, self.N_ransac)


@dataclass(frozen=True)
class Calibration:
    """Fits of a calibration run."""

    total: RuntimeFit
    klt: RuntimeFit | None
    ransac: RuntimeFit | None
    paper_r2: float            # R^2 of the paper's coefficients on these samples (scale-free check)
    paper_ratio: float         # measured mean / paper-model mean on these samples
    all_r2: float              # R^2 of the fit on all samples, dropped outliers included
    n_dropped: int             # samples left out as timing outliers
    samples: Samples
    config: RuntimeModelConfig
    clock: Clock
    other_clock: RuntimeFit     # the same fit on the other clock, for comparison


def _section(timings: dict[str, float], fragment: str) -> float | None:
    keys = [k for k in timings if fragment in k.lower() and k != "total"]
    return sum(float(timings[k]) for k in keys) if keys else None


def _timed_run(frontend: Any, frames: Any, p: Any) -> list[tuple]:
    """One sample per update: (n_klt, w, n_ransac, N_ransac, wall us, cpu us, klt s, ransac s)."""
    rows = []
    for f in frames:
        c0 = time.process_time()
        u = frontend.update(f.gray, p)
        cpu_s = time.process_time() - c0
        t = dict(u.timings_s)
        rows.append((u.n_klt, p.patch_size, u.n_ransac, u.N_ransac, 1e3 * measured_ms(u),
                     1e6 * cpu_s, _section(t, KLT_SECTION), _section(t, RANSAC_SECTION)))
    return rows


def collect_samples(store: str, frontend_cfg: Any, cfg: CalibrationConfig,
                    progress: bool = True) -> Samples:
    """Run the frontend over random stretches of the store at random settings; time each update.

    OpenCV runs single-threaded meanwhile (restored afterwards): the paper's beta0 compares
    single-thread performance, and OpenCV's worker pool would add its spin-waiting to the process
    CPU time. Frames are read without a prefetch thread, so the process CPU time around an update
    is that update's alone.
    """

    root = vstore.open_store(store, "r")
    keys = vstore.list_trajectories(root, complete_only=True)
    if not keys:
        raise UserError(f"{store}: no complete trajectories; expected a store written by "
                        "`vo-data convert`")
    groups = {k: vstore.trajectory_group(root, k) for k in keys}
    rng = np.random.default_rng(cfg.seed)
    rows: list[tuple] = []
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    bar = None
    try:
        first = groups[keys[0]]
        warm = next(iter_frames(first, image_source(first, Regime.NOMINAL), 0, 1, prefetch=False))
        for _ in range(max(1, cfg.warmup_frames // 2)):
            warm_up(KLTFrontend(frontend_cfg, intrinsics(first)), warm.gray,
                    action_params.params_from_index(20, 6, 80))
        if progress:
            bar = progress_bar("calibrate-runtime", unit="settings")
            bar.start()
            task = bar.add_task("calibrate-runtime", total=cfg.settings)
        for _ in range(cfg.settings):
            key = keys[int(rng.integers(len(keys)))]
            g = groups[key]
            sources = sorted({image_source(g, r) for r in Regime})
            source = sources[int(rng.integers(len(sources)))]
            n = int(g[source].shape[0])
            length = min(cfg.frames, n)
            start = int(rng.integers(0, n - length + 1))
            p = action_params.params_from_index(*[int(rng.integers(k)) for k in action_params.GRID_SIZES])
            fe = KLTFrontend(frontend_cfg, intrinsics(g))
            rows += _timed_run(fe, iter_frames(g, source, start, start + length, prefetch=False), p)
            if bar is not None:
                bar.advance(task)
    finally:
        cv2.setNumThreads(threads)
        if bar is not None:
            bar.stop()
    a = np.array([r[:6] for r in rows], dtype=np.float64)
    klt = None if any(r[6] is None for r in rows) else np.array([r[6] for r in rows]) * 1e6
    ran = None if any(r[7] is None for r in rows) else np.array([r[7] for r in rows]) * 1e6
    return Samples(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5], klt, ran)


def fit_samples(samples: Samples, beta0: float = 10.0, platform_name: str | None = None,
                trim: bool = True, clock: Clock = Clock.CPU) -> Calibration:
    """Fit the model to the total update time, and the KLT / RANSAC sections on their own terms.

    The section fits get an intercept (column ``tau_c``) for their fixed overhead, so their R^2
    says how well the section's terms explain its variation. With ``trim``, timing outliers are
    left out (:func:`vo_rl.scoring.runtime_model.fit_trimmed`).
    """
    X = samples.X

    def fit(y: np.ndarray, cols: tuple[int, ...]) -> tuple[RuntimeFit, np.ndarray]:
        if trim:
            return rm.fit_trimmed(X, y, columns=cols)
        return rm.fit_runtime_model(X, y, columns=cols), np.ones(y.size, dtype=bool)

    y_all = samples.cpu_us if clock is Clock.CPU else samples.total_us
    total, keep = fit(y_all, tuple(range(7)))
    other, _ = fit(samples.total_us if clock is Clock.CPU else samples.cpu_us, tuple(range(7)))
    klt = fit(samples.klt_us, (0,) + rm.KLT_TERMS)[0] if samples.klt_us is not None else None
    ransac = (fit(samples.ransac_us, (0,) + rm.RANSAC_TERMS)[0]
              if samples.ransac_us is not None else None)
    y = y_all[keep]
    paper = X[keep] @ RuntimeModelConfig().coefficients
    cfg = total.config(beta0=beta0, platform=platform_name or machine_name())
    return Calibration(total=total, klt=klt, ransac=ransac,
                       paper_r2=rm.r_squared(y, paper * (y.mean() / paper.mean())),
                       paper_ratio=float(y.mean() / paper.mean()),
                       all_r2=rm.r_squared(y_all, X @ cfg.coefficients),
                       n_dropped=int((~keep).sum()), samples=samples, config=cfg, clock=clock,
                       other_clock=other)


def machine_name() -> str:
    """CPU model (from /proc/cpuinfo where there is one) and OS, for the config's record."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu} ({platform.system()}, vo-adapt numba frontend)"


def save_config(path: str | Path, cal: Calibration, cfg: CalibrationConfig, store: str) -> Path:
    """Write the fitted config (``runtime_model:`` section, loadable by the reward) and the fit."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fit = {"clock": cal.clock.value, "r2": cal.total.r2, "r2_other_clock": cal.other_clock.r2, "r2_all_samples": cal.all_r2, "n_dropped_outliers": cal.n_dropped,
           "rmse_us": cal.total.rmse_us,
           "mean_measured_us": cal.total.mean_measured_us, "n_samples": cal.total.n_samples,
           "klt_section_r2": None if cal.klt is None else cal.klt.r2,
           "ransac_section_r2": None if cal.ransac is None else cal.ransac.r2,
           "measured_over_paper_model": cal.paper_ratio, "store": str(store),
           "settings": config_to_dict(cfg), "date": time.strftime("%Y-%m-%dT%H:%M:%S")}
    text = ("# Runtime model fitted by `vo-rl calibrate-runtime` (least squares, non-negative).\n"
            "# Load with vo_data.config.load_yaml_config(RuntimeModelConfig, path, 'runtime_model').\n"
            + yaml.safe_dump({"runtime_model": config_to_dict(cal.config)}, sort_keys=False)
            + yaml.safe_dump({"calibration": fit}, sort_keys=False))
    return atomic.write_text(path, text)


def calibrate_runtime(store: str, frontend_cfg: Any, cfg: CalibrationConfig,
                      out: str | Path | None = None, progress: bool = True,
                      report: Callable[[Calibration], None] | None = None) -> Calibration:
    """Collect samples, fit, optionally save the config; ``report`` prints the result."""
    if out is not None:
        lock.check_output_file(out, "calibration (--out)")
    samples = collect_samples(store, frontend_cfg, cfg, progress=progress)
    cal = fit_samples(samples, beta0=cfg.beta0, clock=cfg.clock)
    if out is not None:
        save_config(out, cal, cfg, store)
    if report is not None:
        report(cal)
    return cal


def report_tables(cal: Calibration) -> list[Any]:
    """Rich tables: coefficients (this machine vs the paper) and fit quality per section."""
    from rich.table import Table

    paper = RuntimeModelConfig().coefficients
    coef = Table(title="Runtime model coefficients (us units, Table II)")
    for c in ("term", "fitted", "paper", "unit", "mean contribution [us]", "share"):
        coef.add_column(c, justify="right" if c not in ("term", "unit") else "left")
    total_mean = sum(cal.total.term_mean_us) or 1.0
    for (name, v, unit, contrib), p, term in zip(cal.total.coefficient_rows(), paper, rm.TERM_NAMES):
        coef.add_row(term, f"{v:.4g}", f"{p:.4g}", unit, f"{contrib:.1f}",
                     f"{100 * contrib / total_mean:.1f} %")
    q = Table(title="Fit quality")
    for c in ("fit", "samples", "R^2", "RMSE [us]", "mean measured [us]"):
        q.add_column(c, justify="right" if c != "fit" else "left")
    other = Clock.WALL if cal.clock is Clock.CPU else Clock.CPU
    rows = [(f"total update, {cal.clock.value} time (saved)", cal.total),
            (f"total update, {other.value} time", cal.other_clock)]
    if cal.klt is not None:
        rows.append(("KLT section (1, nu1..nu3)", cal.klt))
    if cal.ransac is not None:
        rows.append(("RANSAC section (1, nu4..nu6)", cal.ransac))
    for name, f in rows:
        q.add_row(name, str(f.n_samples), f"{f.r2:.3f}", f"{f.rmse_us:.1f}", f"{f.mean_measured_us:.1f}")
    y = cal.samples.cpu_us if cal.clock is Clock.CPU else cal.samples.total_us
    q.add_row(f"saved fit on all samples ({cal.n_dropped} outliers incl.)", str(y.size),
              f"{cal.all_r2:.3f}", "", f"{y.mean():.1f}")
    q.add_row("paper coefficients, rescaled", str(cal.total.n_samples), f"{cal.paper_r2:.3f}", "",
              f"x{cal.paper_ratio:.2f} of paper model")
    return [coef, q]
