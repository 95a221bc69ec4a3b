"""``vo-rl calibrate-runtime``: fit the paper's runtime model (Table II) on this machine.

The frontend runs over stretches of the store's trajectories, each with one random parameter
setting (FAST threshold, patch size, RANSAC threshold drawn uniformly from their Table I grids)
and a random available image stream; every update gives one sample: the counters
``n_klt, w, n_ransac, N_ransac`` and the measured wall time (total and per section). The model
is fitted to the total update time by non-negative least squares
(:func:`vo_rl.runtime_model.fit_runtime_model`); the KLT and RANSAC sections are also fitted on
their own terms, when the frontend reports those sections, to show how well each term explains
its own section. Timings are taken on whatever else the machine is doing: run it on a quiet one.
"""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from vo_data.config import check_range, config_to_dict
from vo_data.errors import UserError
from vo_data.regimes import Regime
from vo_rl import params as action_params
from vo_rl import runtime_model as rm
from vo_rl.runtime_model import RuntimeFit, RuntimeModelConfig

#: Section-name fragments of ``UpdateResult.timings_s`` that hold the KLT and RANSAC work.
KLT_SECTION = "klt"
RANSAC_SECTION = "ransac"


@dataclass(frozen=True)
class CalibrationConfig:
    """Settings of a calibration run.

    Attributes:
        frames: consecutive frontend updates per parameter setting.
        settings: number of random parameter settings.
        seed: seeds the settings, trajectories, start frames and streams.
        warmup_frames: untimed updates first (numba compilation, caches).
        beta0: slowdown from this machine to the target hardware, saved with the fit.
    """

    frames: int = 40
    settings: int = 30
    seed: int = 0
    warmup_frames: int = 5
    beta0: float = 10.0

    def __post_init__(self) -> None:
        check_range("frames", self.frames, 2, 10**6)
        check_range("settings", self.settings, 1, 10**6)
        check_range("warmup_frames", self.warmup_frames, 0, 10**6)
        check_range("beta0", self.beta0, 0.0, 1e6, lo_open=True)


@dataclass(frozen=True)
class Samples:
    """One row per frontend update; times in us."""

    n_klt: np.ndarray
    patch_size_px: np.ndarray
    n_ransac: np.ndarray
    N_ransac: np.ndarray
    total_us: np.ndarray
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
    samples: Samples
    config: RuntimeModelConfig


def _section(timings: dict[str, float], fragment: str) -> float | None:
    keys = [k for k in timings if fragment in k.lower() and k != "total"]
    return sum(float(timings[k]) for k in keys) if keys else None


def collect_samples(store: str, frontend_cfg: Any, cfg: CalibrationConfig,
                    progress: bool = True) -> Samples:
    """Run the frontend over random stretches of the store at random settings; time each update."""
    from vo_data import store as vstore
    from vo_rl.frontend import KLTFrontend
    from vo_rl.track import image_source, intrinsics, iter_frames, measured_ms

    root = vstore.open_store(store, "r")
    keys = vstore.list_trajectories(root, complete_only=True)
    if not keys:
        raise UserError(f"{store}: no complete trajectories; expected a store written by "
                        "`vo-data convert`")
    groups = {k: vstore.trajectory_group(root, k) for k in keys}
    rng = np.random.default_rng(cfg.seed)
    rows: list[tuple] = []

    def run(key: str, source: str, start: int, stop: int, p: Any, keep: bool) -> None:
        g = groups[key]
        fe = KLTFrontend(frontend_cfg, intrinsics(g))
        fe.reset()
        for f in iter_frames(g, source, start, stop):
            u = fe.update(f.gray, p)
            if keep:
                t = dict(u.timings_s)
                rows.append((u.n_klt, p.patch_size, u.n_ransac, u.N_ransac, 1e3 * measured_ms(u),
                             _section(t, KLT_SECTION), _section(t, RANSAC_SECTION)))

    warm_key = keys[0]
    run(warm_key, image_source(groups[warm_key], Regime.NOMINAL), 0,
        min(cfg.warmup_frames, int(groups[warm_key]["rgb"].shape[0])),
        action_params.params_from_index(20, 6, 80), keep=False)

    bar_ctx = None
    if progress:
        from rich.progress import Progress

        bar_ctx = Progress(transient=True)
        bar_ctx.start()
        task = bar_ctx.add_task("calibrate-runtime", total=cfg.settings)
    try:
        for _ in range(cfg.settings):
            key = keys[int(rng.integers(len(keys)))]
            g = groups[key]
            sources = sorted({image_source(g, r) for r in Regime})
            source = sources[int(rng.integers(len(sources)))]
            n = int(g[source].shape[0])
            length = min(cfg.frames, n)
            start = int(rng.integers(0, n - length + 1))
            idx = [int(rng.integers(k)) for k in action_params.GRID_SIZES]
            run(key, source, start, start + length, action_params.params_from_index(*idx), keep=True)
            if bar_ctx is not None:
                bar_ctx.advance(task)
    finally:
        if bar_ctx is not None:
            bar_ctx.stop()
    a = np.array([r[:5] for r in rows], dtype=np.float64)
    klt = None if any(r[5] is None for r in rows) else np.array([r[5] for r in rows]) * 1e6
    ran = None if any(r[6] is None for r in rows) else np.array([r[6] for r in rows]) * 1e6
    return Samples(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], klt, ran)


def fit_samples(samples: Samples, beta0: float = 10.0, platform_name: str | None = None) -> Calibration:
    """Fit the model to the total update time, and the KLT / RANSAC sections on their own terms."""
    X = samples.X
    total = rm.fit_runtime_model(X, samples.total_us)
    klt = rm.fit_runtime_model(X, samples.klt_us, columns=rm.KLT_TERMS) \
        if samples.klt_us is not None else None
    ransac = rm.fit_runtime_model(X, samples.ransac_us, columns=rm.RANSAC_TERMS) \
        if samples.ransac_us is not None else None
    paper = X @ RuntimeModelConfig().coefficients
    cfg = total.config(beta0=beta0, platform=platform_name or machine_name())
    return Calibration(total=total, klt=klt, ransac=ransac,
                       paper_r2=rm.r_squared(samples.total_us, paper * (samples.total_us.mean()
                                                                         / paper.mean())),
                       paper_ratio=float(samples.total_us.mean() / paper.mean()),
                       samples=samples, config=cfg)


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
    import yaml

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fit = {"r2": cal.total.r2, "rmse_us": cal.total.rmse_us,
           "mean_measured_us": cal.total.mean_measured_us, "n_samples": cal.total.n_samples,
           "klt_section_r2": None if cal.klt is None else cal.klt.r2,
           "ransac_section_r2": None if cal.ransac is None else cal.ransac.r2,
           "measured_over_paper_model": cal.paper_ratio, "store": str(store),
           "settings": config_to_dict(cfg), "date": time.strftime("%Y-%m-%dT%H:%M:%S")}
    text = ("# Runtime model fitted by `vo-rl calibrate-runtime` (least squares, non-negative).\n"
            "# Load with vo_data.config.load_yaml_config(RuntimeModelConfig, path, 'runtime_model').\n"
            + yaml.safe_dump({"runtime_model": config_to_dict(cal.config)}, sort_keys=False)
            + yaml.safe_dump({"calibration": fit}, sort_keys=False))
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
    return path


def calibrate_runtime(store: str, frontend_cfg: Any, cfg: CalibrationConfig,
                      out: str | Path | None = None, progress: bool = True,
                      report: Callable[[Calibration], None] | None = None) -> Calibration:
    """Collect samples, fit, optionally save the config; ``report`` prints the result."""
    samples = collect_samples(store, frontend_cfg, cfg, progress=progress)
    cal = fit_samples(samples, beta0=cfg.beta0)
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
    rows = [("total update (7 terms)", cal.total)]
    if cal.klt is not None:
        rows.append(("KLT section (nu1..nu3)", cal.klt))
    if cal.ransac is not None:
        rows.append(("RANSAC section (nu4..nu6)", cal.ransac))
    for name, f in rows:
        q.add_row(name, str(f.n_samples), f"{f.r2:.3f}", f"{f.rmse_us:.1f}", f"{f.mean_measured_us:.1f}")
    q.add_row("paper coefficients, rescaled", str(cal.total.n_samples), f"{cal.paper_r2:.3f}", "",
              f"x{cal.paper_ratio:.2f} of paper model")
    return [coef, q]
