"""``vo-rl headroom``: how much an adaptive policy could gain over the best static setting.

Before training anything, score a grid of static parameter sets on a split and ask: if one knew
the best setting per regime (or per trajectory and regime, or per frame), how much reward would
that buy over the best single static setting? If the answer is "almost nothing", no policy can
pay on that data and budget.

Play (choice, documented): every grid point is played with :func:`vo_rl.rl.rollout.play` and a
:class:`~vo_rl.rl.rollout.StaticController`: the split's trajectories of one rate in split order,
one seeded regime schedule (``--seed``, not shuffled), the frontend reset at each trajectory's
start -- exactly what ``vo-rl evaluate`` and the PSO objective do. So every grid point sees the
same frames in the same regimes, a per-regime comparison uses exactly the frames each setting saw,
and the best static setting here is scored the way PSO scores its candidates. The regimes switch
inside a trajectory while the frontend carries its tracks over, as in training; playing each
regime stream whole would instead measure settings on regimes no policy ever meets alone.

One job per (grid point, rate) plays once, independent of ``s``: ``s`` only enters the reward's
compute term, so the job keeps each update's s-free columns (``r_track``, ``r_cov``, the runtime
model's ``runtime_model_ms``, ...) and :func:`rescore` adds ``r_comp`` and ``over_budget`` for
every requested s with :func:`vo_rl.scoring.reward.budget_terms`, the function the records are
made with (the test compares it with a play at that s). Jobs are written to
``jobs/<point>__<rate>hz.npz`` with a sidecar ``.json`` holding the job's key
(:func:`make_job`: the parameters, the env settings with s fixed, the seed, the trajectories
and the :func:`~vo_rl.streams.splits.data_fingerprint` of the streams and flow read, computed once
per rate); a rerun with the same inputs does no frontend work, a rebuilt store is replayed.

What is reported per (rate, s) block, on the frames of the split at that rate, with R[g, t] the
reward of grid point g at frame t:

* **best static**: the g maximising the mean of R[g, :] over all frames (ties: first in grid
  order); its three best neighbours in that ranking give the **spread** (best minus third best
  mean reward): headroom below a few spreads is within selection noise;
* **regime oracle**: per regime the g maximising its mean over that regime's frames -- the best
  a policy that only recognises the regime could do with these settings;
* **trajectory x regime oracle**: the same per (trajectory, regime) -- a policy that also knows
  the scene;
* **per-frame oracle** (optimistic): max over g of R[g, t] per frame. It is not attainable: the
  frontend's state (its tracks) depends on the settings of earlier frames, and each R[g, t] was
  measured after frames 0..t-1 at g, not after the oracle's mix;
* **headroom** of each over the best static, in reward and in % of the best static reward, pooled
  and per regime, and the same comparison on the paper's Table IV columns
  (:func:`vo_rl.scoring.summary.summarize` over the frames each level chose, through
  :mod:`vo_rl.evaluation.table`);
* **references** (``--reference``, default OpenVINS defaults): static presets or ``vo-rl pso``
  results scored on the same frames, outside the grid (they choose no oracle), for scale.

``--pooled`` makes one block of every requested rate together (the trajectories in split order,
``rate_hz`` 0): with the rates covering the split and PSO's seed this is PSO's objective exactly, so
a PSO result as a reference is held against the grid's best static setting on its own frames.

Outputs in ``--out``: ``headroom.md`` (the report), ``headroom.csv`` (one row per block, level and
regime), ``grid.csv`` (mean reward of every grid point per block and regime), ``table.csv`` /
``table.md`` (Table IV columns per level), ``headroom.json`` (everything above, the settings and
each job's measured cost), ``plots/heatmap_*.png`` and ``plots/optima_*.png``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from vo_data import atomic, lock, pool
from vo_data import store as vstore
from vo_data.config import config_to_dict, json_digest, read_yaml_mapping
from vo_data.errors import UserError
from vo_data.regimes import Regime
from vo_rl import __version__
from vo_rl.baselines.presets import static_params
from vo_rl.baselines.presets import load_pso_result
from vo_rl.evaluation import table as T
from vo_rl.evaluation.evaluate import check_play_options, refs_by_rate
from vo_rl.frontend.config import FrontendParams
from vo_rl.rl.env import play_settings
from vo_rl.rl.rollout import StaticController, play
from vo_rl.rl.train import TrainConfig, load_train_config
from vo_rl.scoring import params as grid
from vo_rl.scoring.reward import RewardConfig, budget_terms
from vo_rl.streams.splits import data_fingerprint, resolve_split

#: Default coarse grid (6 x 5 x 5 = 150 points), every value on the paper's action grid
#: (:mod:`vo_rl.scoring.params`): FAST thresholds log-spaced around OpenVINS's 20, patch sizes
#: 7..31 px around its 15, RANSAC thresholds at grid indices 0, 40, 57, 81, 99 (0, 0.49, 0.99,
#: 2.01, 3 px). Index 0 is the action space's bound, 0 px: OpenCV's fallback threshold, so no
#: track is rejected (a distinct mode that PSO found at s = 3; without it the grid's "best static"
#: misses it).
DEFAULT_FAST = (5, 10, 20, 40, 80, 160)
DEFAULT_PATCH = (7, 11, 15, 21, 31)
DEFAULT_RANSAC = tuple(float(grid.RANSAC_PX[i]) for i in (0, 40, 57, 81, 99))

#: s-independent per-update columns a job keeps (float64; NaN where a record holds None).
COLUMNS = ("split_index", "frame", "n_features", "epe_px_mean", "coverage", "feature_age_mean",
           "runtime_model_ms", "runtime_measured_ms", "r_track", "r_cov")
#: The levels of the report, in order.
LEVELS = ("static", "regime_oracle", "trajectory_regime_oracle", "frame_oracle")
LEVEL_NAMES = {"static": "best static", "regime_oracle": "regime oracle",
               "trajectory_regime_oracle": "trajectory x regime oracle",
               "frame_oracle": "per-frame oracle (optimistic)"}
#: Table IV columns compared between levels (change in % against the best static).
COMPARED = ("runtime_ms_mean", "runtime_ms_median", "epe_px_mean", "epe_px_median", "n_fts_lt20",
            "over_budget_frames", "reward_mean")
#: The rate key of a pooled block (``--pooled``: every requested rate played together).
POOLED = 0.0
#: s at which jobs play (s enters only the compute term, added back by :func:`rescore`).
PLAY_S = 1.0
#: Spreads below this are ties (equal rewards up to rounding): no headroom / spread ratio.
SPREAD_TOL = 1e-9


# --------------------------------------------------------------------------------------------
# The grid
# --------------------------------------------------------------------------------------------

def _numbers(text: str, what: str, kind: type) -> list:
    out = []
    for tok in text.split(","):
        tok = tok.strip()
        try:
            v = kind(tok) if kind is float else int(tok)
        except ValueError:
            raise UserError(f"--grid: {what} value {tok!r} is not a number; expected e.g. "
                            "--grid 10,20,40:11,15,21:1.0,2.0") from None
        out.append(v)
    return out


def product_grid(fast: Sequence[int], patch: Sequence[int], ransac: Sequence[float]) -> list[FrontendParams]:
    """Every (FAST, patch, RANSAC) combination, FAST outermost; duplicates removed."""
    pts = [FrontendParams(fast_threshold=int(f), patch_size=int(p), ransac_px=float(r))
           for f, p, r in itertools.product(fast, patch, ransac)]
    return list(dict.fromkeys(pts))


def default_grid() -> list[FrontendParams]:
    """The default 150-point coarse grid (:data:`DEFAULT_FAST` x :data:`DEFAULT_PATCH` x :data:`DEFAULT_RANSAC`)."""
    return product_grid(DEFAULT_FAST, DEFAULT_PATCH, DEFAULT_RANSAC)


def parse_grid(spec: str) -> list[FrontendParams]:
    """The grid of ``--grid``: empty for the default, ``FAST:PATCH:RANSAC`` comma lists, or a YAML file.

    YAML: a mapping (optionally under ``grid:``) with ``fast_threshold``, ``patch_size`` and
    ``ransac_px`` lists (their product) and/or ``points: [[FAST, PATCH, RANSAC], ...]``.
    """
    spec = (spec or "").strip()
    if not spec:
        return default_grid()
    if spec.endswith((".yaml", ".yml")):
        data = read_yaml_mapping(spec)
        data = data.get("grid", data)
        if not isinstance(data, dict):
            raise UserError(f"--grid {spec}: `grid:` is not a mapping; expected fast_threshold, "
                            "patch_size, ransac_px lists and/or points")
        axes = [data.get(k) for k in ("fast_threshold", "patch_size", "ransac_px")]
        pts: list[FrontendParams] = []
        if any(a is not None for a in axes):
            if not all(isinstance(a, list) and a for a in axes):
                raise UserError(f"--grid {spec}: fast_threshold, patch_size and ransac_px must all be "
                                "non-empty lists; expected e.g. fast_threshold: [10, 20]")
            pts += _checked(spec, lambda: product_grid(*axes))
        for i, p in enumerate(data.get("points") or []):
            if not (isinstance(p, list) and len(p) == 3):
                raise UserError(f"--grid {spec}: points[{i}] = {p!r}; expected [FAST, PATCH, RANSAC]")
            pts += _checked(spec, lambda: [FrontendParams(p[0], p[1], float(p[2]))])
        if not pts:
            raise UserError(f"--grid {spec}: no grid points; expected fast_threshold, patch_size, "
                            "ransac_px lists or points")
        return list(dict.fromkeys(pts))
    parts = spec.split(":")
    if len(parts) != 3:
        raise UserError(f"--grid {spec!r}: expected FAST:PATCH:RANSAC comma lists (e.g. "
                        "10,20,40:11,15:1.0,2.0) or a .yaml file")
    f, p, r = (_numbers(parts[0], "FAST", int), _numbers(parts[1], "patch", int),
               _numbers(parts[2], "RANSAC", float))
    return _checked(spec, lambda: product_grid(f, p, r))


def _checked(spec: str, make: Callable[[], list[FrontendParams]]) -> list[FrontendParams]:
    try:
        return make()
    except UserError as e:
        raise UserError(f"--grid {spec}: {e}") from None


def point_label(p: FrontendParams) -> str:
    """``f20_p15_r2.0`` (job file names): the exact values, so distinct points never share a file."""
    return f"f{p.fast_threshold}_p{p.patch_size}_r{p.ransac_px!r}"


# --------------------------------------------------------------------------------------------
# Settings and jobs
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class HeadroomConfig:
    """``vo-rl headroom`` settings.

    Attributes:
        data: stores holding the split (any rates).
        out: output directory.
        split: "test" or "train".
        rates_hz: rates scored (each needs trajectories of that rate in the split).
        s: constraint multipliers scored.
        grid: ``--grid`` spec (:func:`parse_grid`; empty: the default 150-point grid).
        references: static presets scored for scale (``static:NAME`` specs without the prefix).
        seed: regime-schedule seed, the same for every grid point.
        config, section: train.yaml for the splits and env settings (default: built-in defaults).
        workers: processes running (grid point, rate) jobs.
        plots: write the figures.
        pooled: one block over the trajectories of every requested rate together, in split order
            (``vo-rl pso``'s play when the rates cover the split: the same frames and schedule).
    """

    data: tuple[str, ...]
    out: str
    split: str = "test"
    rates_hz: tuple[float, ...] = (20.0,)
    s: tuple[float, ...] = (1.0, 3.0)
    grid: str = ""
    references: tuple[str, ...] = ("openvins",)
    seed: int = 0
    config: str = ""
    section: str = "train"
    workers: int = 2
    plots: bool = True
    pooled: bool = False

    def __post_init__(self) -> None:
        check_play_options(self, rates_example="20", split=self.split)


@dataclass(frozen=True)
class Job:
    """One (setting, rate) play; ``kind`` is "grid" or "reference"."""

    params: FrontendParams
    name: str
    kind: str
    rate_hz: float
    refs: tuple[Any, ...]
    env_cfg: Any
    seed: int
    path: str
    key: str = field(default="")


def _fmt_num(v: float) -> str:
    return f"{v:g}".replace(".", "p")


def _play_env(env_cfg: Any) -> Any:
    return dataclasses.replace(env_cfg, reward=dataclasses.replace(env_cfg.reward, s=PLAY_S))


def data_key(refs: Sequence[Any], env_cfg: Any) -> str:
    """:func:`vo_rl.streams.splits.data_fingerprint` of what a job reads: the regime streams and
    the flow of ``refs`` (computed once per rate; every job of that rate reads the same arrays)."""
    arrays = [r.array_path for r in env_cfg.loader.schedule.regimes] + ["flow_px", "flow_mask"]
    return data_fingerprint(refs, arrays)


def make_job(params: FrontendParams, name: str, kind: str, rate_hz: float, refs: Sequence[Any],
             env_cfg: Any, seed: int, out: Path, data: str | None = None) -> Job:
    """The job of one setting at one rate; ``data``: :func:`data_key` of ``refs`` (computed if None).

    Its key is a SHA-256 over the parameters, the rate, the trajectories, the env settings with
    s fixed to :data:`PLAY_S`, the seed, the package version and ``data``, so a rebuilt store, another
    schedule or another frontend setting replays it, and a reference equal to a grid point
    shares that point's job.
    """
    env = _play_env(env_cfg)
    payload = {"params": dataclasses.asdict(params), "rate_hz": float(rate_hz),
               "refs": [dataclasses.asdict(r) for r in refs], "env": play_settings(env), "seed": int(seed),
               "version": __version__, "data": data if data is not None else data_key(refs, env_cfg)}
    key = json_digest(payload)
    rate = "pooled-" + "-".join(sorted({_fmt_num(r.rate_hz) for r in refs})) if rate_hz == POOLED else _fmt_num(rate_hz)
    path = out / "jobs" / f"{point_label(params)}__{rate}hz.npz"
    return Job(params=params, name=name, kind=kind, rate_hz=float(rate_hz), refs=tuple(refs),
               env_cfg=env, seed=seed, path=str(path), key=key)


def records_to_columns(records: Sequence[dict[str, Any]]) -> dict[str, np.ndarray]:
    """A job's records as arrays: :data:`COLUMNS` (float64, None as NaN), trajectory and regime names."""
    cols = {c: np.array([np.nan if r.get(c) is None else float(r[c]) for r in records], np.float64)
            for c in COLUMNS}
    cols["trajectory"] = np.array([f"{r['store']}::{r['trajectory']}" for r in records], dtype=str)
    cols["regime"] = np.array([str(r["regime"]) for r in records], dtype=str)
    return cols


def run_job(job: Job, progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Play one job, write its columns (atomically, then the sidecar key); returns the sidecar."""
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass
    t0 = time.perf_counter()
    records = play(job.refs, job.env_cfg, job.seed, StaticController(job.params), progress=progress)
    wall = time.perf_counter() - t0
    path = Path(job.path)
    sidecar = path.with_suffix(".json")
    if sidecar.exists():
        sidecar.unlink()
    cols = records_to_columns(records)
    with atomic.atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **cols)
    meta = {"key": job.key, "n_records": len(records), "wall_s": wall,
            "params": dataclasses.asdict(job.params), "rate_hz": job.rate_hz}
    atomic.write_json(sidecar, meta)
    return meta


def job_done(job: Job) -> bool:
    """Whether ``job``'s columns exist and were made from the same inputs."""
    sidecar = Path(job.path).with_suffix(".json")
    if not (sidecar.is_file() and Path(job.path).is_file()):
        return False
    try:
        return json.loads(sidecar.read_text()).get("key") == job.key
    except json.JSONDecodeError:
        return False


def load_job(job: Job) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """(columns, sidecar) of a finished job."""
    with np.load(job.path, allow_pickle=False) as z:
        cols = {k: z[k] for k in z.files}
    return cols, json.loads(Path(job.path).with_suffix(".json").read_text())


def run_jobs(jobs: Sequence[Job], workers: int, progress: bool) -> None:
    """Run ``jobs`` (in a pool whose workers die with this process when ``workers > 1``)."""
    pool.run_jobs(run_job, jobs, lambda j: sum(r.n_frames for r in j.refs), workers=workers,
                  label=f"headroom {len(jobs)} settings", progress=progress)


# --------------------------------------------------------------------------------------------
# Scoring: rewards at each s, the levels
# --------------------------------------------------------------------------------------------

def rescore(cols: dict[str, np.ndarray], s: float, reward_cfg: RewardConfig,
            runtime_cfg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(reward, over_budget) per update at constraint multiplier ``s``, from a job's s-free columns.

    ``reward = r_track + r_cov + r_comp(runtime_model_ms, s)`` as
    :func:`vo_rl.scoring.record.frame_record` computes it (same function, same order of sums).
    """
    rc = dataclasses.replace(reward_cfg, s=float(s))
    reward = np.empty(cols["r_track"].shape, np.float64)
    over = np.empty(reward.shape, bool)
    for i, (rt, rv, tau) in enumerate(zip(cols["r_track"], cols["r_cov"], cols["runtime_model_ms"])):
        _, r_comp, ob = budget_terms(float(tau), rc, runtime_cfg)
        reward[i] = float(rt) + float(rv) + r_comp
        over[i] = ob
    return reward, over


def regime_order(regime: np.ndarray) -> list[str]:
    """The regimes present, in :class:`vo_data.regimes.Regime` order (nominal, blur, blur_noise)."""
    present = set(regime.tolist())
    return [r.value for r in Regime if r.value in present] + sorted(present - {r.value for r in Regime})


def _argmax(v: np.ndarray) -> int:
    """First index of the maximum (grid order breaks ties)."""
    return int(np.argmax(v))


@dataclass
class Block:
    """Everything scored at one (rate, s): the reward matrix and each level's choice per frame."""

    rate_hz: float
    s: float
    reward: np.ndarray            # (G, T)
    over: np.ndarray              # (G, T) bool
    regime: np.ndarray            # (T,) str
    trajectory: np.ndarray        # (T,) str
    choice: dict[str, np.ndarray]  # level -> (T,) grid index


def choose(reward: np.ndarray, regime: np.ndarray, trajectory: np.ndarray) -> dict[str, np.ndarray]:
    """Each level's grid index per frame (see the module docstring), from the (G, T) rewards."""
    g, t = reward.shape
    mean = reward.mean(axis=1)
    out = {"static": np.full(t, _argmax(mean), np.int64)}
    reg = np.empty(t, np.int64)
    for r in dict.fromkeys(regime.tolist()):
        m = regime == r
        reg[m] = _argmax(reward[:, m].mean(axis=1))
    out["regime_oracle"] = reg
    tr = np.empty(t, np.int64)
    for key in dict.fromkeys(zip(trajectory.tolist(), regime.tolist())):
        m = (trajectory == key[0]) & (regime == key[1])
        tr[m] = _argmax(reward[:, m].mean(axis=1))
    out["trajectory_regime_oracle"] = tr
    out["frame_oracle"] = np.argmax(reward, axis=0).astype(np.int64)
    return out


def picked(values: np.ndarray, choice: np.ndarray) -> np.ndarray:
    """(T,) values[choice[t], t]."""
    return values[choice, np.arange(values.shape[1])]


def level_records(cols: Sequence[dict[str, np.ndarray]], block: Block, choice: np.ndarray) -> list[dict[str, Any]]:
    """Per-frame records (the keys :func:`vo_rl.scoring.summary.summarize` reads) of the settings
    ``choice`` picked, with rewards and over-budget flags at the block's s."""
    reward = picked(block.reward, choice)
    over = picked(block.over, choice)

    def val(c, g, i):
        v = float(cols[g][c][i])
        return None if math.isnan(v) else v

    out = []
    for i, g in enumerate(choice.tolist()):
        out.append({"n_features": int(cols[g]["n_features"][i]), "epe_px_mean": val("epe_px_mean", g, i),
                    "coverage": val("coverage", g, i), "feature_age_mean": val("feature_age_mean", g, i),
                    "runtime_model_ms": val("runtime_model_ms", g, i),
                    "runtime_measured_ms": val("runtime_measured_ms", g, i),
                    "over_budget": bool(over[i]), "reward": float(reward[i]),
                    "regime": str(block.regime[i])})
    return out


def top_spread(mean: np.ndarray, k: int = 3) -> tuple[list[int], float]:
    """(indices of the k best grid points, best minus k-th best mean reward); 0 for one point."""
    order = sorted(range(mean.size), key=lambda i: (-mean[i], i))[:k]
    return order, float(mean[order[0]] - mean[order[-1]])


def _pct(delta: float, base: float) -> float | None:
    return 100.0 * delta / abs(base) if base not in (0.0, None) else None


# --------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class HeadroomResult:
    """What :func:`headroom` produced: the report as data and the written paths."""

    report: dict[str, Any]
    paths: dict[str, Path]
    jobs_run: int
    jobs_reused: int


def load_settings(cfg: HeadroomConfig) -> tuple[Any, Any, str]:
    """(SplitConfig, EnvConfig, where they came from)."""
    if cfg.config:
        tc = load_train_config(cfg.config, cfg.section)
        return tc.splits, tc.env, f"{cfg.config}:{cfg.section}"
    tc = TrainConfig()
    return tc.splits, tc.env, "defaults"


def headroom(cfg: HeadroomConfig, *, progress: bool = True) -> HeadroomResult:
    """Score the grid on the split at every rate and s; write the report into ``cfg.out`` (held by
    one writer at a time: a second headroom into the same folder is refused, naming the holder)."""
    lock.check_output_dir(cfg.out, "results directory (--out)", create=False)
    with lock.writer_lock(cfg.out, "results directory"):
        return _headroom(cfg, progress=progress)


def _headroom(cfg: HeadroomConfig, *, progress: bool) -> HeadroomResult:
    points = parse_grid(cfg.grid)
    refs_params = [reference_params(spec) for spec in cfg.references]
    splits, env_cfg, settings_from = load_settings(cfg)
    if env_cfg.updates_per_step != 1:
        raise UserError(f"{settings_from}: env.updates_per_step = {env_cfg.updates_per_step}; "
                        "headroom scores one decision per update, expected 1")
    stores = vstore.canonical_urls(cfg.data)
    refs = resolve_split(stores, splits, cfg.split, env_cfg.loader.schedule.regimes)
    by_rate = refs_by_rate(refs, cfg.rates_hz, cfg.data, cfg.split)
    if cfg.pooled:   # one block, the trajectories of every requested rate in split order
        chosen = {r.name for rr in by_rate.values() for r in rr}
        by_rate = {POOLED: [r for r in refs if r.name in chosen]}
    out = Path(cfg.out)
    (out / "jobs").mkdir(parents=True, exist_ok=True)
    grid_jobs: dict[float, list[Job]] = {}
    ref_jobs: dict[float, list[Job]] = {}
    for rate, rrefs in by_rate.items():
        data = data_key(rrefs, env_cfg)
        grid_jobs[rate] = [make_job(p, point_label(p), "grid", rate, rrefs, env_cfg, cfg.seed, out, data)
                           for p in points]
        ref_jobs[rate] = [make_job(p, name, "reference", rate, rrefs, env_cfg, cfg.seed, out, data)
                          for name, p in refs_params]
    every = [j for r in by_rate for j in grid_jobs[r] + ref_jobs[r]]
    unique = list({j.path: j for j in every}.values())   # a reference equal to a grid point runs once
    todo = [j for j in unique if not job_done(j)]
    run_jobs(todo, cfg.workers, progress)

    report: dict[str, Any] = {"config": config_to_dict(cfg), "settings_from": settings_from,
                              "env": config_to_dict(env_cfg), "split": cfg.split,
                              "grid": [dataclasses.asdict(p) for p in points],
                              "trajectories": {str(r): [x.name for x in rr] for r, rr in by_rate.items()},
                              "blocks": [], "cost": {}}
    blocks: list[tuple[Block, list[dict], list[dict]]] = []
    walls, frames = [], []
    for rate in by_rate:
        loaded = [load_job(j) for j in grid_jobs[rate]]
        cols = [c for c, _ in loaded]
        _check_aligned(cols, grid_jobs[rate])
        rcols = [load_job(j)[0] for j in ref_jobs[rate]]
        walls += [m["wall_s"] for _, m in loaded]
        frames += [m["n_records"] for _, m in loaded]
        for s in cfg.s:
            scored = [rescore(c, s, env_cfg.reward, env_cfg.runtime_model) for c in cols]
            rew = np.stack([r for r, _ in scored])
            over = np.stack([o for _, o in scored])
            regime, traj = cols[0]["regime"], cols[0]["trajectory"]
            block = Block(rate_hz=rate, s=float(s), reward=rew, over=over, regime=regime,
                          trajectory=traj, choice=choose(rew, regime, traj))
            blocks.append((block, cols, rcols))
            report["blocks"].append(_block_report(block, cols, rcols, points, ref_jobs[rate], env_cfg))
    report["cost"] = {"grid_points": len(points), "jobs": len(unique), "jobs_run": len(todo),
                      "job_wall_s_mean": float(np.mean(walls)) if walls else None,
                      "ms_per_update": (1e3 * float(np.sum(walls)) / float(np.sum(frames))
                                        if frames and np.sum(frames) else None),
                      "updates_per_grid_point": {str(r): sum(x.n_frames for x in rr)
                                                 for r, rr in by_rate.items()},
                      "load_1min": os.getloadavg()[0],
                      "note": "wall time of each job's play (frontend + reward + reads) as measured "
                              "when it ran, in its worker; reused jobs keep their first measurement"}
    paths = _write(out, cfg, report, blocks, points)
    return HeadroomResult(report=report, paths=paths, jobs_run=len(todo), jobs_reused=len(unique) - len(todo))


def reference_params(spec: str) -> tuple[str, FrontendParams]:
    """(name, parameters) of a ``--reference``: a ``vo-rl pso`` result YAML (name: its file stem) or
    a static preset spec (:func:`vo_rl.baselines.presets.static_params`)."""
    if spec.endswith((".yaml", ".yml")) and Path(spec).is_file():
        data = read_yaml_mapping(spec)
        if "budget" in data and "s" in data:
            res = load_pso_result(spec)
            return f"{Path(spec).stem} (PSO, s = {float(res['s']):g})", res["frontend_params"]
    return spec, static_params(spec)


def rate_text(rate_hz: float) -> str:
    """``20 Hz``, or ``all rates`` for a pooled block."""
    return "all rates" if rate_hz == POOLED else f"{rate_hz:g} Hz"


def _check_aligned(cols: Sequence[dict[str, np.ndarray]], jobs: Sequence[Job]) -> None:
    """Every grid point must have played the same frames in the same regimes (same schedule)."""
    ref = cols[0]
    for c, j in zip(cols[1:], jobs[1:]):
        if not (np.array_equal(c["split_index"], ref["split_index"])
                and np.array_equal(c["regime"], ref["regime"])
                and np.array_equal(c["trajectory"], ref["trajectory"])):
            raise RuntimeError(f"{j.path}: frames or regimes differ from {jobs[0].path}; "
                               "the schedule is not the same (delete the jobs/ folder and rerun)")


def _stats(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    return T.summarize_run(records, s=0.0, rate_hz=0.0, method="", run="").values


def _block_report(block: Block, cols: Sequence[dict], rcols: Sequence[dict], points: Sequence[FrontendParams],
                  ref_jobs: Sequence[Job], env_cfg: Any) -> dict[str, Any]:
    mean = block.reward.mean(axis=1)
    top, spread = top_spread(mean)
    best = int(block.choice["static"][0])
    base = float(mean[best])
    regimes = regime_order(block.regime)
    levels: dict[str, Any] = {}
    for lv in LEVELS:
        ch = block.choice[lv]
        r = picked(block.reward, ch)
        per_regime = {}
        for reg in regimes:
            m = block.regime == reg
            b = float(mean_at(block.reward, best, m))
            v = float(r[m].mean())
            per_regime[reg] = {"n_frames": int(m.sum()), "reward_mean": v, "headroom": v - b,
                               "headroom_pct": _pct(v - b, b)}
            if lv in ("static", "regime_oracle"):
                per_regime[reg]["params"] = dataclasses.asdict(points[int(ch[m][0])])
        v = float(r.mean())
        entry = {"reward_mean": v, "headroom": v - base, "headroom_pct": _pct(v - base, base),
                 "headroom_over_spread": ((v - base) / spread) if spread > SPREAD_TOL else None,
                 "per_regime": per_regime,
                 "table": _stats(level_records(cols, block, ch))}
        if lv == "static":
            entry["params"] = dataclasses.asdict(points[best])
        if lv == "trajectory_regime_oracle":
            entry["per_trajectory_regime"] = [
                {"trajectory": t, "regime": reg, "n_frames": int(m.sum()),
                 "params": dataclasses.asdict(points[int(ch[m][0])]),
                 "reward_mean": float(r[m].mean()), "static_reward_mean": float(mean_at(block.reward, best, m))}
                for t, reg in dict.fromkeys(zip(block.trajectory.tolist(), block.regime.tolist()))
                for m in [(block.trajectory == t) & (block.regime == reg)]]
        levels[lv] = entry
    references = {}
    for j, c in zip(ref_jobs, rcols):
        rew, over = rescore(c, block.s, env_cfg.reward, env_cfg.runtime_model)
        if not np.array_equal(c["split_index"], cols[0]["split_index"]):
            raise RuntimeError(f"{j.path}: frames differ from the grid's; delete jobs/ and rerun")
        recs = level_records([{**c}], Block(block.rate_hz, block.s, rew[None], over[None], block.regime,
                                            block.trajectory, {}), np.zeros(rew.size, np.int64))
        v = float(rew.mean())
        references[j.name] = {"params": dataclasses.asdict(j.params), "reward_mean": v,
                              "vs_best_static": v - base, "vs_best_static_pct": _pct(v - base, base),
                              "per_regime": {reg: {"reward_mean": float(rew[block.regime == reg].mean()),
                                                   "over_budget_frames": int(over[block.regime == reg].sum()),
                                                   "n_frames": int((block.regime == reg).sum())}
                                             for reg in regimes},
                              "table": _stats(recs)}
    grid_rows = []
    for g, p in enumerate(points):
        row = {"params": dataclasses.asdict(p), "reward_mean": float(mean[g]),
               "per_regime": {reg: float(block.reward[g, block.regime == reg].mean()) for reg in regimes}}
        grid_rows.append(row)
    return {"rate_hz": block.rate_hz, "s": block.s, "n_frames": int(block.reward.shape[1]),
            "regimes": regimes, "best_static": dataclasses.asdict(points[best]),
            "top3": [{"params": dataclasses.asdict(points[i]), "reward_mean": float(mean[i])} for i in top],
            "spread_top3": spread, "levels": levels, "references": references, "grid": grid_rows}


def mean_at(reward: np.ndarray, g: int, mask: np.ndarray) -> float:
    """Mean reward of grid point ``g`` over the frames of ``mask``."""
    return float(reward[g, mask].mean())


# --------------------------------------------------------------------------------------------
# Writing: csv, markdown, json, plots
# --------------------------------------------------------------------------------------------

CSV_COLUMNS = ("rate_hz", "s", "level", "regime", "n_frames", "reward_mean", "headroom",
               "headroom_pct", "headroom_over_spread", "spread_top3", "fast_threshold", "patch_size",
               "ransac_px")


def _key(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else repr(float(v))


def _cell(v: Any) -> str:
    if v is None:
        return ""
    return repr(float(v)) if isinstance(v, float) else str(v)


def csv_text(report: dict[str, Any]) -> str:
    """headroom.csv: per block, level (and reference) and regime ("all" pooled)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for b in report["blocks"]:
        for lv in LEVELS:
            e = b["levels"][lv]
            p = e.get("params") or {}
            w.writerow([_key(b["rate_hz"]), _key(b["s"]), lv, "all", b["n_frames"], _cell(e["reward_mean"]),
                        _cell(e["headroom"]), _cell(e["headroom_pct"]), _cell(e["headroom_over_spread"]),
                        _cell(b["spread_top3"]), p.get("fast_threshold", ""), p.get("patch_size", ""),
                        _cell(p.get("ransac_px"))])
            for reg, pr in e["per_regime"].items():
                p = pr.get("params") or {}
                w.writerow([_key(b["rate_hz"]), _key(b["s"]), lv, reg, pr["n_frames"], _cell(pr["reward_mean"]),
                            _cell(pr["headroom"]), _cell(pr["headroom_pct"]), "", "",
                            p.get("fast_threshold", ""), p.get("patch_size", ""), _cell(p.get("ransac_px"))])
        for name, e in b["references"].items():
            p = e["params"]
            w.writerow([_key(b["rate_hz"]), _key(b["s"]), f"reference:{name}", "all", b["n_frames"],
                        _cell(e["reward_mean"]), _cell(e["vs_best_static"]), _cell(e["vs_best_static_pct"]),
                        "", "", p["fast_threshold"], p["patch_size"], _cell(p["ransac_px"])])
    return buf.getvalue()


def grid_csv_text(report: dict[str, Any]) -> str:
    """grid.csv: the mean reward of every grid point per block, pooled and per regime."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    regimes = list(dict.fromkeys(r for b in report["blocks"] for r in b["regimes"]))
    w.writerow(["rate_hz", "s", "fast_threshold", "patch_size", "ransac_px", "reward_mean"]
               + [f"reward_{r}" for r in regimes])
    for b in report["blocks"]:
        for g in b["grid"]:
            p = g["params"]
            w.writerow([_key(b["rate_hz"]), _key(b["s"]), p["fast_threshold"], p["patch_size"],
                        _cell(p["ransac_px"]), _cell(g["reward_mean"])]
                       + [_cell(g["per_regime"].get(r)) for r in regimes])
    return buf.getvalue()


def _p(p: dict[str, Any]) -> str:
    return f"FAST {p['fast_threshold']}, patch {p['patch_size']}, RANSAC {p['ransac_px']:.3g}"


def _f(v: Any, fmt: str = "{:.4f}") -> str:
    return "–" if v is None else fmt.format(v)


def _signed(v: Any, fmt: str = "{:+.4f}") -> str:
    return "–" if v is None else fmt.format(v)


def table_rows(report: dict[str, Any]) -> tuple[list[T.RunSummary], list[str]]:
    """One :class:`~vo_rl.evaluation.table.RunSummary` per (block, level or reference)."""
    runs, names = [], []
    for b in report["blocks"]:
        items = [(LEVEL_NAMES[lv], b["levels"][lv]["table"]) for lv in LEVELS]
        items += [(f"{name} (reference)", e["table"]) for name, e in b["references"].items()]
        for name, vals in items:
            runs.append(T.RunSummary(s=b["s"], rate_hz=b["rate_hz"], method=name, run=name,
                                     n_frames=b["n_frames"], values=dict(vals)))
            names.append(name)
    return runs, list(dict.fromkeys(names))


def markdown_text(report: dict[str, Any], cost_line: str) -> str:
    """headroom.md: verdicts first, then per block the levels, the regimes and the Table IV columns."""
    lines = [f"# Headroom: what adapting the frontend could gain on the {report['split']} split", ""]
    lines += ["Each grid point is played over the same frames with the same seeded regime schedule "
              "(`vo-rl evaluate`'s and PSO's play). *Headroom* is a level's mean reward minus the best "
              "static setting's; *spread* is the best minus the third-best static mean reward (headroom "
              "of a few spreads or less is selection noise). The per-frame oracle is **optimistic**: "
              "the frontend's tracks depend on the settings of earlier frames, which it ignores.", ""]
    lines += ["| s | Rate | Frames | Best static | Reward | Spread (top 3) | Regime oracle | "
              "Headroom | % | / spread | Traj x regime | % | Per-frame (optimistic) | % |",
              "|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for b in report["blocks"]:
        lv = b["levels"]
        lines.append(
            f"| {b['s']:g} | {rate_text(b['rate_hz'])} | {b['n_frames']} | {_p(b['best_static'])} | "
            f"{lv['static']['reward_mean']:.4f} | {b['spread_top3']:.4f} | {lv['regime_oracle']['reward_mean']:.4f} | "
            f"{_signed(lv['regime_oracle']['headroom'])} | {_signed(lv['regime_oracle']['headroom_pct'], '{:+.2f}')} | "
            f"{_f(lv['regime_oracle']['headroom_over_spread'], '{:.1f}')} | "
            f"{lv['trajectory_regime_oracle']['reward_mean']:.4f} | "
            f"{_signed(lv['trajectory_regime_oracle']['headroom_pct'], '{:+.2f}')} | "
            f"{lv['frame_oracle']['reward_mean']:.4f} | {_signed(lv['frame_oracle']['headroom_pct'], '{:+.2f}')} |")
    lines.append("")
    for b in report["blocks"]:
        lv = b["levels"]
        lines += [f"## s = {b['s']:g}, {rate_text(b['rate_hz'])} ({b['n_frames']} frames)", ""]
        lines.append("Three best static settings: " + "; ".join(
            f"{_p(t['params'])} ({t['reward_mean']:.4f})" for t in b["top3"]) + ".")
        lines += ["", "| Regime | Frames | Best static | Best setting in this regime | Its reward | "
                  "Headroom | % | Traj x regime % | Per-frame % |", "|---|---:|---:|---|---:|---:|---:|---:|---:|"]
        for reg in b["regimes"]:
            st, ro = lv["static"]["per_regime"][reg], lv["regime_oracle"]["per_regime"][reg]
            lines.append(f"| {reg} | {st['n_frames']} | {st['reward_mean']:.4f} | {_p(ro['params'])} | "
                         f"{ro['reward_mean']:.4f} | {_signed(ro['headroom'])} | {_signed(ro['headroom_pct'], '{:+.2f}')} | "
                         f"{_signed(lv['trajectory_regime_oracle']['per_regime'][reg]['headroom_pct'], '{:+.2f}')} | "
                         f"{_signed(lv['frame_oracle']['per_regime'][reg]['headroom_pct'], '{:+.2f}')} |")
        if b["references"]:
            lines += ["", "References (scored on the same frames, not part of the grid):"]
            for name, e in b["references"].items():
                ob = ", ".join(f"{reg} {v['over_budget_frames']}/{v['n_frames']}" for reg, v in e["per_regime"].items())
                lines.append(f"- {name} ({_p(e['params'])}): reward {e['reward_mean']:.4f} "
                             f"({_signed(e['vs_best_static_pct'], '{:+.2f}')} % vs best static); "
                             f"over budget: {ob}")
        lines += ["", "Table IV columns of the frames each level chose (change vs best static in %):", "",
                  "| Level | " + " | ".join(COMPARED) + " |", "|---|" + "---:|" * len(COMPARED)]
        base = lv["static"]["table"]
        rows = [(LEVEL_NAMES[k], lv[k]["table"]) for k in LEVELS]
        rows += [(f"{n} (reference)", e["table"]) for n, e in b["references"].items()]
        for name, t in rows:
            cells = []
            for c in COMPARED:
                v, b0 = t.get(c), base.get(c)
                txt = "–" if v is None else (str(int(v)) if c in T.COUNT_COLUMNS else f"{v:.4f}")
                if name != LEVEL_NAMES["static"] and v is not None and b0 is not None:
                    pct = _pct(v - b0, b0)
                    txt += "" if pct is None else f" ({pct:+.1f} %)"
                cells.append(txt)
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["## Cost", "", cost_line, "",
              "Files: headroom.csv (levels per block and regime), grid.csv (every grid point), "
              "table.md/table.csv (Table IV columns per level), headroom.json, plots/.", ""]
    return "\n".join(lines)


def _cost_line(report: dict[str, Any]) -> str:
    c = report["cost"]
    ms = c.get("ms_per_update")
    return (f"{c['grid_points']} grid points x {len(report['trajectories'])} rate(s): {c['jobs']} jobs "
            f"({c['jobs_run']} run now). Measured per job (one grid point, one rate, the whole split): "
            f"{_f(c['job_wall_s_mean'], '{:.1f}')} s mean, {_f(ms, '{:.2f}')} ms per frontend update; "
            f"updates per grid point: {c['updates_per_grid_point']}; load average (1 min) at the end: "
            f"{c['load_1min']:.1f}.")


def _write(out: Path, cfg: HeadroomConfig, report: dict[str, Any], blocks: Sequence[tuple],
           points: Sequence[FrontendParams]) -> dict[str, Path]:
    paths: dict[str, Path] = {}
    runs, order = table_rows(report)
    rows = T.aggregate(runs, order)
    atomic.write_text(out / "table.csv", T.csv_text(rows, "mean"))
    atomic.write_text(out / "table.md", T.markdown_text(rows, note=(
        "Bold: best over the levels of the block. The oracles pick settings with hindsight; the "
        "per-frame oracle is optimistic (frontend state depends on history).")))
    paths["table.csv"], paths["table.md"] = out / "table.csv", out / "table.md"
    if cfg.plots:
        for block, _, _ in blocks:
            tag = f"s{_fmt_num(block.s)}_" + ("pooled" if block.rate_hz == POOLED else f"{_fmt_num(block.rate_hz)}hz")
            title = f"s = {block.s:g}, {rate_text(block.rate_hz)}, {cfg.split} split"
            paths[f"plots/heatmap_{tag}.png"] = plot_heatmaps(block, points, out / "plots" / f"heatmap_{tag}.png", title)
            paths[f"plots/optima_{tag}.png"] = plot_optima(block, points, out / "plots" / f"optima_{tag}.png", title)
    atomic.write_text(out / "grid.csv", grid_csv_text(report))
    atomic.write_text(out / "headroom.csv", csv_text(report))
    atomic.write_json(out / "headroom.json", report, indent=1, default=str)
    atomic.write_text(out / "headroom.md", markdown_text(report, _cost_line(report)))
    for name in ("grid.csv", "headroom.csv", "headroom.json", "headroom.md"):
        paths[name] = out / name
    return paths


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    _pyplot().close(fig)
    return path


def heat_grid(values: np.ndarray, points: Sequence[FrontendParams]) -> tuple[np.ndarray, list, list, float]:
    """(FAST x patch mean rewards at the best point's RANSAC (NaN where the grid has no point),
    FAST values, patch values, that RANSAC)."""
    best = points[_argmax(values)]
    fast = sorted({p.fast_threshold for p in points})
    patch = sorted({p.patch_size for p in points})
    img = np.full((len(fast), len(patch)), np.nan)
    for g, p in enumerate(points):
        if p.ransac_px == best.ransac_px:
            img[fast.index(p.fast_threshold), patch.index(p.patch_size)] = values[g]
    return img, fast, patch, best.ransac_px


#: Reward range the heat maps' colours span below each panel's best (collapsed settings far below
#: would otherwise flatten the region that matters).
HEAT_RANGE = 0.1


def plot_heatmaps(block: Block, points: Sequence[FrontendParams], path: Path, title: str) -> Path:
    """Mean reward over FAST x patch at the best RANSAC, one panel per regime and one pooled,
    each cell's value written in it, the best cell outlined in red."""
    plt = _pyplot()
    regimes = regime_order(block.regime)
    panels = [("all frames", np.ones(block.regime.size, bool))] + [(r, block.regime == r) for r in regimes]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.8), squeeze=False)
    for ax, (name, m) in zip(axes[0], panels):
        vals = block.reward[:, m].mean(axis=1)
        img, fast, patch, rho = heat_grid(vals, points)
        top = float(np.nanmax(img))
        im = ax.imshow(img, origin="lower", aspect="auto", cmap="viridis",
                       vmin=max(float(np.nanmin(img)), top - HEAT_RANGE), vmax=top)
        ax.set_xticks(range(len(patch)), [str(p) for p in patch])
        ax.set_yticks(range(len(fast)), [str(f) for f in fast])
        for (i, j), v in np.ndenumerate(img):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.3f}", ha="center", va="center", fontsize=6,
                        color="black" if v > top - HEAT_RANGE / 2 else "white")
        i, j = np.unravel_index(np.nanargmax(img), img.shape)
        ax.add_patch(plt.Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, ec="red", lw=2))
        ax.set_xlabel("KLT patch [px]")
        ax.set_ylabel("FAST threshold")
        ax.set_title(f"{name} (n = {int(m.sum())})\nRANSAC {rho:.3g} px, best {top:.4f}", fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.85, extend="min", label="mean reward")
    fig.suptitle(f"Mean reward over the grid: {title} (colours clipped {HEAT_RANGE:g} below each "
                 "panel's best)", fontsize=10)
    return _save(fig, path)   # bbox_inches="tight" lays it out


def plot_optima(block: Block, points: Sequence[FrontendParams], path: Path, title: str) -> Path:
    """Mean reward per regime of each level, the regime's best setting written above its bar."""
    plt = _pyplot()
    regimes = regime_order(block.regime)
    groups = ["all"] + regimes
    fig, ax = plt.subplots(figsize=(2.2 + 2.0 * len(groups), 4.2))
    width = 0.8 / len(LEVELS)
    lo = np.inf
    for k, lv in enumerate(LEVELS):
        r = picked(block.reward, block.choice[lv])
        vals = [float(r.mean())] + [float(r[block.regime == g].mean()) for g in regimes]
        lo = min(lo, min(vals))
        x = np.arange(len(groups)) + (k - (len(LEVELS) - 1) / 2) * width
        ax.bar(x, vals, width, label=LEVEL_NAMES[lv])
        if lv == "regime_oracle":
            for xi, g in zip(x[1:], regimes):
                p = points[int(block.choice[lv][block.regime == g][0])]
                ax.annotate(f"F{p.fast_threshold}\nw{p.patch_size}\nρ{p.ransac_px:.2g}", (xi, vals[groups.index(g)]),
                            ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(groups)), groups)
    ax.set_ylim(bottom=max(0.0, lo - 0.05 * abs(lo)))
    ax.set_ylabel("mean reward")
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(f"Per-regime optima: {title}", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)
