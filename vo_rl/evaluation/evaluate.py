"""``vo-rl evaluate``: every method on the same frames and the same seeded regime schedule.

Methods (``--policy``, repeatable; ``LABEL=SPEC`` names the table row):

* ``runs/NAME`` -- an RL run of ``vo-rl train`` (model.zip, env.json, encoder/). Its actor mean
  (:class:`vo_rl.rl.policy.DeterministicActor`) is the deterministic policy. Method name: the run
  directory's name without a trailing ``_seed<N>``, so ``runs/rl_seed0`` and ``runs/rl_seed1``
  form one row ``rl`` with mean and spread across seeds.
* ``PATH.yaml`` -- a ``vo-rl pso`` result (method ``PSO``, or the file's ``method`` key).
* ``static:NAME`` -- a preset of :func:`vo_rl.baselines.presets.static_params` (method ``NAME``).

Play (:func:`play`): the split's trajectories of one rate are played once each, in split order,
from a :class:`vo_rl.streams.loader.RegimeStream` seeded with ``--seed`` and not shuffled, so every
method sees the same frames and regimes. It steps :class:`vo_rl.rl.env.FrontendEnv` itself (the
observation of frame t, one action for K updates, the frontend reset at each trajectory start)
through :meth:`~vo_rl.rl.env.FrontendEnv.step_params`, which takes the controller's
``FrontendParams`` as they are (static presets apply values off the action grid, such as
OpenVINS's 2.0 px RANSAC threshold) and returns every update's record; ``max_episode_steps`` is
ignored, each trajectory is played to its end. Records come from :func:`vo_rl.scoring.record.frame_record`
(per update; with K > 1 the reward of a record is that update's own).

Constraint s: the RL paper trains one policy per s. A run's training s is read from its
config; at each evaluated s the runs of a method trained at that s are used, and if there are
none, all its runs are used with a warning. A PSO file is treated the same way.

Outputs in ``--out``: ``records/<run>__s<S>__<RATE>hz.jsonl`` (one per run, s and rate, JSON
Lines, each record tagged with ``method, run, s, rate_hz, trajectory, regime``; a sidecar
``.json`` holds the job's key so a rerun reuses only records made with the same inputs), the
tables of :mod:`vo_rl.evaluation.table`, the figures of :mod:`vo_rl.evaluation.plots` in ``plots/``, and
``evaluation.json`` (config, methods, warnings).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import torch

from vo_data import atomic, lock
from vo_data import store as vstore
from vo_data.config import check_range, config_to_dict, json_digest, load_config, read_yaml_mapping
from vo_data.errors import UserError
from vo_data.pool import run_jobs
from vo_rl import __version__
from vo_rl.baselines.presets import static_params
from vo_rl.baselines.presets import load_pso_result
from vo_rl.evaluation import plots
from vo_rl.evaluation import table as T
from vo_rl.rl.env import play_settings
from vo_rl.rl.rollout import PolicyController, StaticController, play
from vo_rl.rl.train import TrainConfig, load_train_config
from vo_rl.scoring.record import read_jsonl, write_jsonl
from vo_rl.streams.loader import embed_path
from vo_rl.streams.splits import data_fingerprint, resolve_split

SEED_SUFFIX = re.compile(r"_seed\d+$")
RATE_TOL_HZ = 1e-6


# --------------------------------------------------------------------------------------------
# Methods
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MethodSpec:
    """One ``--policy`` argument, resolved.

    Attributes:
        name: table method name (runs of one name are grouped across seeds).
        run: unique run label (file names, table_runs.csv).
        kind: "rl", "pso" or "static".
        source: the argument as given.
        params: fixed parameters for "pso"/"static" (``FrontendParams``), None for "rl".
        trained_s: s the method was trained/optimised for (None for presets).
        run_dir: the RL run directory.
    """

    name: str
    run: str
    kind: str
    source: str
    params: Any = None
    trained_s: float | None = None
    run_dir: str | None = None


def _label(spec: str) -> tuple[str | None, str]:
    if "=" in spec and not spec.startswith("static:"):
        label, rest = spec.split("=", 1)
        if label and "/" not in label:
            return label, rest
    return None, spec


def parse_method(spec: str) -> MethodSpec:
    """Resolve one ``--policy`` argument (see the module docstring)."""

    label, body = _label(spec)
    if body.startswith("static:"):
        name = body[len("static:"):]
        params = static_params(name)
        return MethodSpec(name=label or Path(name).stem, run=label or Path(name).stem, kind="static",
                          source=spec, params=params)
    path = Path(body)
    if path.suffix in (".yaml", ".yml"):
        res = load_pso_result(path)
        return MethodSpec(name=label or res.get("method", "PSO"), run=path.stem, kind="pso",
                          source=spec, params=res["frontend_params"], trained_s=float(res["s"]))
    if path.is_dir():
        if not (path / "env.json").is_file() or not (path / "config.yaml").is_file():
            raise UserError(f"--policy {body}: not a run directory (no env.json/config.yaml); "
                            "expected a directory written by `vo-rl train`")
        cfg = read_yaml_mapping(path / "config.yaml")
        s = float(((cfg.get("env") or {}).get("reward") or {}).get("s", 1.0))
        name = label or cfg.get("name") or SEED_SUFFIX.sub("", path.resolve().name)
        return MethodSpec(name=name, run=path.resolve().name, kind="rl", source=spec, trained_s=s,
                          run_dir=str(path.resolve()))
    raise UserError(f"--policy {spec}: not a run directory, a PSO .yaml or static:NAME; expected "
                    "runs/NAME, pso.yaml or static:openvins")


def resolve_methods(specs: Sequence[str]) -> list[MethodSpec]:
    """Parse every ``--policy``; run labels must be unique."""
    if not specs:
        raise UserError("no --policy given; expected at least one (runs/NAME, pso.yaml, static:openvins)")
    methods = [parse_method(s) for s in specs]
    seen: dict[str, MethodSpec] = {}
    for m in methods:
        other = seen.get(file_label(m.run))
        if other is not None:
            same = "run label" if other.run == m.run else f"file name {file_label(m.run)!r} (from {other.run!r})"
            raise UserError(f"--policy {m.source}: {same} also used by {other.source}; "
                            "expected distinct runs (name one with LABEL=SPEC)")
        seen[file_label(m.run)] = m
    return methods


def runs_for_s(methods: Sequence[MethodSpec], s: float) -> tuple[list[MethodSpec], list[str]]:
    """The runs evaluated at ``s``: per method, those trained at s, else all (with a warning)."""
    chosen: list[MethodSpec] = []
    warnings: list[str] = []
    for name in dict.fromkeys(m.name for m in methods):
        group = [m for m in methods if m.name == name]
        trained = [m for m in group if m.trained_s is not None]
        if not trained:
            chosen += group
            continue
        match = [m for m in group if m.trained_s is None or math.isclose(m.trained_s, s)]
        if match:
            chosen += match
        else:
            chosen += group
            warnings.append(f"method {name}: no run trained at s = {s:g} (trained at "
                            f"{sorted({m.trained_s for m in trained})}); evaluating them at s = {s:g}")
    return chosen, warnings


# --------------------------------------------------------------------------------------------
# Controllers: what chooses the parameters at each decision step
# --------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------
# Play: the env over a split, once, recording every update
# --------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------
# The evaluation
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class EvalConfig:
    """``vo-rl evaluate`` settings.

    Attributes:
        data: stores holding the split (any rates).
        policies: ``--policy`` arguments.
        out: output directory.
        split: "test" (or "train").
        rates_hz: rates to evaluate (each needs trajectories of that rate in the split).
        s: constraint multipliers to evaluate.
        seed: regime-schedule seed, the same for every method.
        config: train.yaml for splits and env settings (default: the first RL run's config).
        section: section of ``config``.
        workers: processes running (run, s, rate) jobs in parallel.
        bold_among: compare only these methods for best-of-row (default: all).
        plots: write the figures.
        video: also write a track-overlay video of every trajectory per job
            (``videos/<run>__s<S>__<RATE>hz/<env>_<difficulty>_<traj>.mp4``).
    """

    data: tuple[str, ...]
    policies: tuple[str, ...]
    out: str
    split: str = "test"
    rates_hz: tuple[float, ...] = (10.0, 20.0, 40.0)
    s: tuple[float, ...] = (1.0, 3.0)
    seed: int = 0
    config: str = ""
    section: str = "train"
    workers: int = 2
    bold_among: tuple[str, ...] = ()
    plots: bool = True
    video: bool = False

    def __post_init__(self) -> None:
        check_play_options(self, rates_example="10 20 40")


def check_play_options(cfg: Any, rates_example: str, split: str | None = None) -> None:
    """The option checks ``vo-rl evaluate`` and ``vo-rl headroom`` share (``cfg`` has ``data``,
    ``rates_hz``, ``s``, ``seed``, ``workers``); ``split`` is checked too when given."""
    if not cfg.data:
        raise UserError("no --data given; expected at least one store")
    if split is not None and split not in ("train", "test"):
        raise UserError(f"--split {split}: expected train or test")
    if not cfg.rates_hz:
        raise UserError(f"no --rates given; expected e.g. --rates {rates_example}")
    if not cfg.s:
        raise UserError("no --s given; expected e.g. --s 1 3")
    for r in cfg.rates_hz:
        check_range("--rates", r, 0.0, 10000.0, lo_open=True)
    for s in cfg.s:
        check_range("--s", s, 0.0, 1000.0, lo_open=True)
    check_range("--seed", cfg.seed, 0, 2**32 - 1)
    check_range("--workers", cfg.workers, 1, 256)


def load_settings(cfg: EvalConfig, methods: Sequence[MethodSpec]) -> tuple[Any, Any, str]:
    """(SplitConfig, EnvConfig, where they came from): ``--config``, else the first RL run's."""
    if cfg.config:
        tc = load_train_config(cfg.config, cfg.section)
        return tc.splits, tc.env, f"{cfg.config}:{cfg.section}"
    for m in methods:
        if m.kind == "rl":
            path = Path(m.run_dir) / "config.yaml"
            tc = load_config(TrainConfig, read_yaml_mapping(path), str(path))
            return tc.splits, tc.env, str(path)
    tc = TrainConfig()
    return tc.splits, tc.env, "defaults"


def refs_by_rate(refs: Sequence[Any], rates_hz: Sequence[float], stores: Sequence[str],
                 split: str) -> dict[float, list[Any]]:
    """The split's trajectories of each requested rate (UserError for a rate without any)."""
    have = sorted({float(r.rate_hz) for r in refs})
    out: dict[float, list[Any]] = {}
    for rate in rates_hz:
        sel = [r for r in refs if abs(float(r.rate_hz) - float(rate)) < RATE_TOL_HZ]
        if not sel:
            raise UserError(f"--rates {rate:g}: the {split} split of {list(stores)} has no "
                            f"trajectories at {rate:g} Hz; expected one of {have} Hz (add a "
                            "store of that rate with --data, e.g. from `vo-data upsample`)")
        out[float(rate)] = sel
    return out


def _fmt_num(v: float) -> str:
    return f"{v:g}".replace(".", "p")


def record_path(out: Path, run: str, s: float, rate_hz: float) -> Path:
    """``records/<run>__s<S>__<RATE>hz.jsonl`` (dots in numbers written as ``p``)."""
    return out / "records" / f"{file_label(run)}__s{_fmt_num(s)}__{_fmt_num(rate_hz)}hz.jsonl"


def file_label(run: str) -> str:
    """The file-name form of a run label (runs whose labels map to one form are refused)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", run)


@dataclass(frozen=True)
class Job:
    """One (run, s, rate) evaluation; ``key`` identifies its inputs."""

    method: MethodSpec
    s: float
    rate_hz: float
    refs: tuple[Any, ...]
    env_cfg: Any
    seed: int
    path: str
    key: str = field(default="")
    video_dir: str = ""


def job_key(method: MethodSpec, s: float, rate_hz: float, refs: Sequence[Any], env_cfg: Any,
            seed: int) -> str:
    """SHA-256 over everything a job's records depend on: the method (an RL run's model bytes),
    the settings, and the identity of the data read (:func:`vo_rl.streams.splits.data_fingerprint`
    of the regime streams, the flow, and the run's embedding caches), so a rebuild upstream
    invalidates the records."""
    regimes = env_cfg.loader.schedule.regimes
    arrays = [r.array_path for r in regimes] + ["flow_px", "flow_mask"]
    payload = {"method": dataclasses.asdict(method) | {"params": repr(method.params)}, "s": s,
               "rate_hz": rate_hz, "refs": [dataclasses.asdict(r) for r in refs],
               "env": play_settings(env_cfg), "seed": seed, "version": __version__}
    if method.run_dir:
        model = Path(method.run_dir) / "model.zip"
        payload["model_sha256"] = (hashlib.sha256(model.read_bytes()).hexdigest() if model.is_file()
                                   else None)
        enc = json.loads((Path(method.run_dir) / "env.json").read_text()).get("encoder_id")
        arrays += [embed_path(enc, r) for r in regimes] if enc else []
    payload["data"] = data_fingerprint(refs, arrays)
    return json_digest(payload)


def run_job(job: Job, progress: Callable[[int], None] | None = None) -> str:
    """Play one job and write its records (atomically, then the sidecar key); returns the path."""
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass
    env_cfg = dataclasses.replace(job.env_cfg, reward=dataclasses.replace(job.env_cfg.reward, s=job.s))
    videos = nullcontext(None)
    if job.video_dir:
        from vo_rl.evaluation.video import TrajectoryVideos

        budget = env_cfg.reward.budget_ms / (env_cfg.reward.s * env_cfg.runtime_model.beta0)
        videos = TrajectoryVideos(job.video_dir, (env_cfg.frontend.grid_x, env_cfg.frontend.grid_y), budget,
                                  f"{job.method.name} s={job.s:g}")
    with videos as on_update:
        if job.method.kind == "rl":
            torch.set_num_threads(1)
            controller = PolicyController(job.method.run_dir)
            records = play(job.refs, env_cfg, job.seed, controller, encoder_id=controller.encoder_id,
                           embed=controller.embed, on_update=on_update, progress=progress)
        else:
            records = play(job.refs, env_cfg, job.seed, StaticController(job.method.params),
                           on_update=on_update, progress=progress)
    if job.video_dir:
        atomic.write_json(Path(job.video_dir) / "videos.json", {"key": job.key, "videos": [
            p.name for p in on_update.paths]})
    for r in records:
        r.update(method=job.method.name, run=job.method.run)
    path = Path(job.path)
    sidecar = path.with_suffix(".json")
    if sidecar.exists():
        sidecar.unlink()
    write_jsonl(path, records)
    atomic.write_json(sidecar, {"key": job.key, "n_records": len(records)})
    return str(path)


def _job_done(job: Job) -> bool:
    sidecar = Path(job.path).with_suffix(".json")
    if not (sidecar.is_file() and Path(job.path).is_file()):
        return False
    marks = [sidecar] + ([Path(job.video_dir) / "videos.json"] if job.video_dir else [])
    try:
        return all(m.is_file() and json.loads(m.read_text()).get("key") == job.key for m in marks)
    except json.JSONDecodeError:
        return False


def video_dir(out: Path, run: str, s: float, rate_hz: float) -> Path:
    """``videos/<run>__s<S>__<RATE>hz`` (named like the job's records)."""
    return out / "videos" / record_path(out, run, s, rate_hz).stem


@dataclass(frozen=True)
class EvalResult:
    """What :func:`evaluate` produced."""

    rows: list[Any]
    runs: list[Any]
    paths: dict[str, Path]
    warnings: list[str]


def evaluate(cfg: EvalConfig, *, progress: bool = True, warn: Callable[[str], None] = print) -> EvalResult:
    """Run every method at every (s, rate) and write records, tables and figures into ``cfg.out``
    (held by one writer at a time: a second evaluate into the same folder is refused)."""
    lock.check_output_dir(cfg.out, "results directory (--out)", create=False)
    with lock.writer_lock(cfg.out, "results directory"):
        return _evaluate(cfg, progress=progress, warn=warn)


def _evaluate(cfg: EvalConfig, *, progress: bool, warn: Callable[[str], None]) -> EvalResult:
    methods = resolve_methods(cfg.policies)
    splits, env_cfg, settings_from = load_settings(cfg, methods)
    stores = vstore.canonical_urls(cfg.data)
    refs = resolve_split(stores, splits, cfg.split, env_cfg.loader.schedule.regimes)
    by_rate = refs_by_rate(refs, cfg.rates_hz, cfg.data, cfg.split)
    out = Path(cfg.out)
    (out / "records").mkdir(parents=True, exist_ok=True)
    warnings: list[str] = []
    jobs: list[Job] = []
    for s in cfg.s:
        chosen, w = runs_for_s(methods, s)
        warnings += w
        for rate, rrefs in by_rate.items():
            for m in chosen:
                key = job_key(m, s, rate, rrefs, env_cfg, cfg.seed)
                jobs.append(Job(method=m, s=float(s), rate_hz=rate, refs=tuple(rrefs), env_cfg=env_cfg,
                                seed=cfg.seed, path=str(record_path(out, m.run, s, rate)), key=key,
                                video_dir=str(video_dir(out, m.run, s, rate)) if cfg.video else ""))
    for w in warnings:
        warn(f"warning: {w}")
    todo = [j for j in jobs if not _job_done(j)]
    _run_jobs(todo, cfg.workers, progress)

    runs, records_of = [], {}
    for j in jobs:
        recs = read_jsonl(j.path)
        records_of[(j.s, j.rate_hz, j.method.run)] = (j.method.name, recs)
        runs.append(T.summarize_run(recs, s=j.s, rate_hz=j.rate_hz, method=j.method.name, run=j.method.run))
    rows = T.aggregate(runs, [m.name for m in methods])
    among = list(cfg.bold_among) or None
    paths = T.write_tables(out, runs, rows, among)
    if cfg.plots:
        paths.update(_plots(out, cfg, rows, records_of))
    meta = {"config": config_to_dict(cfg), "settings_from": settings_from,
            "env": config_to_dict(env_cfg), "methods": [dataclasses.asdict(m) | {"params": repr(m.params)}
                                                        for m in methods],
            "warnings": warnings, "jobs_run": len(todo), "jobs_reused": len(jobs) - len(todo)}
    atomic.write_json(out / "evaluation.json", meta, indent=2, default=str)
    paths["evaluation.json"] = out / "evaluation.json"
    return EvalResult(rows=rows, runs=runs, paths=paths, warnings=warnings)


def _run_jobs(jobs: Sequence[Job], workers: int, progress: bool) -> None:
    run_jobs(run_job, jobs, lambda j: sum(r.n_frames for r in j.refs), workers=workers,
             label=f"evaluate {len(jobs)} runs", progress=progress)


def _plots(out: Path, cfg: EvalConfig, rows: Sequence[Any], records_of: dict) -> dict[str, Path]:
    paths = {"plots/bars.png": plots.plot_table_bars(rows, out / "plots" / "bars.png")}
    for s in cfg.s:
        for rate in cfg.rates_hz:
            by_method: dict[str, list] = {}
            for (js, jr, run), (name, recs) in records_of.items():
                if js == float(s) and jr == float(rate):
                    label = name if name == run else f"{name} [{run}]"
                    by_method[label] = recs
            if not by_method:
                continue
            tag = f"s{_fmt_num(s)}_{_fmt_num(rate)}hz"
            title = f"s = {s:g}, {rate:g} Hz, {cfg.split} split"
            paths[f"plots/params_{tag}.png"] = plots.plot_parameters(
                by_method, out / "plots" / f"params_{tag}.png", title)
            paths[f"plots/epe_{tag}.png"] = plots.plot_epe_distribution(
                by_method, out / "plots" / f"epe_{tag}.png", title)
    return paths
