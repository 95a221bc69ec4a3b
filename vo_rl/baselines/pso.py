"""PSO: the best single static parameter set for a whole run, optimised on the training split.

The paper ("Baselines") compares the image-conditioned policy with static parameter selection:
*PSO* optimises one (FAST threshold, patch size, RANSAC threshold) over the same reward as the RL
policy on the training split, and the *OpenVINS* presets are the values OpenVINS ships.

PSO library: nevergrad's ``ConfiguredPSO`` (Meta, maintained, an SPSO-2011 style PSO). It has an
ask/tell interface, so the evaluations of one swarm generation run in our own process pool, and
it draws every random number from the parametrization's seeded ``RandomState`` (same seed, same
swarm). pyswarms has had no release since 2021; pymoo's PSO drives its own evaluation loop.

The swarm moves in the action space [-1, 1]^3; an action becomes frontend parameters only through
:func:`vo_rl.scoring.params.params_from_action` (the one mapping, shared with the env and the export),
so the PSO result is a grid point of the paper's Table I. Because the grid is finite, many actions
map to the same parameters: :func:`maximize_pso` memoises evaluations by a key (the grid indices
for the reward objective), so a repeated grid point costs no second frontend run.

The static presets it is compared with live in :mod:`vo_rl.baselines.presets`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Hashable, Mapping, Sequence

import nevergrad as ng
import numpy as np

from vo_data import atomic, lock
from vo_data import store as vstore
from vo_data.config import check_range, config_to_dict, json_digest, read_yaml_mapping
from vo_data.errors import UserError
from vo_data.pool import process_pool
from vo_data.progress import progress_bar
from vo_rl import __version__
from vo_rl.frontend.config import FrontendParams
from vo_rl.rl.env import play_settings
from vo_rl.rl.rollout import StaticController, mean_reward, play
from vo_rl.rl.train import load_train_config
from vo_rl.scoring.params import index_from_action, params_from_action
from vo_rl.streams.splits import data_fingerprint, resolve_split

# --------------------------------------------------------------------------------------------
# PSO over [-1, 1]^3
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PSOConfig:
    """Particle swarm settings.

    Attributes:
        budget: objective evaluations the swarm may ask for (memoised repeats included).
        particles: swarm size; one generation is ``particles`` evaluations run in parallel.
        seed: seeds the swarm (initial positions, speeds, and the random factors of every move).
        workers: processes evaluating a generation in parallel (1: in this process).
        omega, phip, phig: inertia and cognitive/social factors (nevergrad's SPSO-2011 defaults).
    """

    budget: int = 120
    particles: int = 12
    seed: int = 0
    workers: int = 2
    omega: float = 0.5 / math.log(2.0)
    phip: float = 0.5 + math.log(2.0)
    phig: float = 0.5 + math.log(2.0)

    def __post_init__(self) -> None:
        check_range("particles", self.particles, 2, 10_000)
        check_range("budget", self.budget, self.particles, 10_000_000)
        check_range("workers", self.workers, 1, 1024)
        check_range("seed", self.seed, 0, 2**32 - 1)
        for name in ("omega", "phip", "phig"):
            check_range(name, getattr(self, name), 0.0, 10.0)


@dataclass(frozen=True)
class PSOResult:
    """Outcome of :func:`maximize_pso`.

    Attributes:
        best_action: (3,) float64 in [-1, 1], the best evaluated action.
        best_reward: its objective value.
        initial_best_reward, initial_mean_reward: best and mean over the initial swarm
            (the first ``particles`` evaluations).
        actions: (n, 3) every evaluated action in ask order.
        rewards: (n,) their objective values.
        n_unique: distinct memoisation keys the swarm visited (evaluated now or replayed from
            ``known``).
    """

    best_action: np.ndarray
    best_reward: float
    initial_best_reward: float
    initial_mean_reward: float
    actions: np.ndarray = field(repr=False)
    rewards: np.ndarray = field(repr=False)
    n_unique: int = 0


def _call(objective: Callable[[np.ndarray], float], action: np.ndarray) -> float:
    return float(objective(action))


def maximize_pso(objective: Callable[[np.ndarray], float], cfg: PSOConfig, *,
                 key: Callable[[np.ndarray], Hashable] | None = None,
                 progress: Callable[[int, int, float], None] | None = None,
                 known: Mapping[Hashable, float] | None = None,
                 evaluated: Callable[[dict[Hashable, float]], None] | None = None) -> PSOResult:
    """Maximise ``objective`` over [-1, 1]^3 with nevergrad's PSO, a generation at a time.

    Args:
        objective: action (3,) float64 -> value (higher is better). With ``cfg.workers > 1`` it
            must pickle (a module-level function or a dataclass instance) and is called in
            spawned processes.
        cfg: swarm settings.
        key: memoisation key of an action (e.g. its grid indices); equal keys are evaluated once.
        progress: called after each generation with (evaluations done, budget, best so far).
        known: objective values already computed, by ``key`` (a journal of an earlier run with the
            same objective and seed). The swarm's moves depend only on the seed and the values it
            is told, so replaying them gives the same swarm as computing them again: an interrupted
            run continues where it stopped, and a larger budget continues a smaller one.
        evaluated: called after each generation with the values it computed (not the known ones).

    Returns:
        The best action seen (the objective is deterministic, so the best evaluation is exact).
    """
    # Initial swarm uniform over the box (full-range sampling), initial speeds ~ N(0, 1/3) per axis,
    # moves clipped to the box (so the grid's extreme values stay reachable).
    param = ng.p.Array(shape=(3,)).set_mutation(sigma=1.0 / 3.0).set_bounds(
        -1.0, 1.0, method="clipping", full_range_sampling=True)
    param.random_state = np.random.RandomState(cfg.seed)
    optimizer = ng.optimizers.ConfiguredPSO(popsize=cfg.particles, omega=cfg.omega, phip=cfg.phip,
                                            phig=cfg.phig)(parametrization=param, budget=cfg.budget,
                                                           num_workers=cfg.particles)
    key = key or (lambda a: tuple(np.asarray(a, dtype=np.float64).tolist()))
    cache: dict[Hashable, float] = dict(known or {})
    visited: set[Hashable] = set()
    actions: list[np.ndarray] = []
    rewards: list[float] = []
    pool = None
    if cfg.workers > 1:
        pool = process_pool(cfg.workers)
    try:
        while len(actions) < cfg.budget:
            n = min(cfg.particles, cfg.budget - len(actions))
            cands = [optimizer.ask() for _ in range(n)]
            acts = [np.clip(np.asarray(c.value, dtype=np.float64), -1.0, 1.0) for c in cands]
            keys = [key(a) for a in acts]
            todo: dict[Hashable, np.ndarray] = {}
            for k, a in zip(keys, acts):
                if k not in cache and k not in todo:
                    todo[k] = a
            if pool is None:
                values = [_call(objective, a) for a in todo.values()]
            else:
                values = list(pool.map(_call, [objective] * len(todo), list(todo.values())))
            for k, v in zip(todo, values):
                if not math.isfinite(v):
                    raise ValueError(f"objective returned {v} at action {todo[k].tolist()}")
                cache[k] = v
            if evaluated is not None and todo:
                evaluated({k: cache[k] for k in todo})
            visited.update(keys)
            for c, a, k in zip(cands, acts, keys):
                optimizer.tell(c, -cache[k])  # nevergrad minimises
                actions.append(a)
                rewards.append(cache[k])
            if progress is not None:
                progress(len(actions), cfg.budget, max(rewards))
    finally:
        if pool is not None:
            pool.shutdown()
    r = np.asarray(rewards)
    best = int(np.argmax(r))  # first of ties: deterministic
    init = r[: cfg.particles]
    return PSOResult(best_action=actions[best], best_reward=float(r[best]),
                     initial_best_reward=float(init.max()), initial_mean_reward=float(init.mean()),
                     actions=np.stack(actions), rewards=r, n_unique=len(visited))


# --------------------------------------------------------------------------------------------
# Static presets
# --------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------
# PSO over the training split's reward
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrainingReward:
    """The PSO objective: mean reward of one static action over the training split.

    Every evaluation plays the same frames with the same seeded regime schedule
    (:func:`vo_rl.rl.rollout.play`, the env's loop), so two actions are compared on equal terms.
    Picklable (plain data), so evaluations run in spawned processes.

    Attributes:
        refs: the training split's trajectories.
        env_cfg: ``EnvConfig`` (its ``reward.s`` is the constraint multiplier optimised for).
        seed: regime-schedule seed.
    """

    refs: tuple[Any, ...]
    env_cfg: Any
    seed: int = 0

    def __call__(self, action: np.ndarray) -> float:
        _single_thread()
        params = params_from_action(np.asarray(action, dtype=np.float64))
        return mean_reward(play(self.refs, self.env_cfg, self.seed, StaticController(params)))


def _single_thread() -> None:
    try:
        import cv2

        cv2.setNumThreads(1)  # one evaluation per core
    except ImportError:  # pragma: no cover
        pass


def grid_key(action: np.ndarray) -> tuple[int, int, int]:
    """Memoisation key of an action: its grid indices (equal indices, equal parameters)."""
    return index_from_action(action)


class EvaluationJournal:
    """The objective values a PSO run computed, kept beside its result so that the run resumes.

    ``<out stem>.evaluations/<key>.jsonl``, one file per request; ``<key>`` is the first 16 hex
    digits of the request's key (everything the values depend on: data and its fingerprint, split,
    s, env settings, swarm size and seed; not the budget). A header line holds the whole key, then
    one line per evaluated grid point, ``{"grid": [i, j, k], "reward": r}``. It is rewritten
    atomically after each generation, so a kill leaves the last complete generation. Journals of
    other requests (another seed or swarm size) stay beside it, untouched. The folder carries the
    writer lock: two PSO runs into the same ``--out`` are refused rather than mixed.
    """

    def __init__(self, folder: Path, request_key: str) -> None:
        self.path = folder / f"{request_key[:16]}.jsonl"
        self.request_key = request_key
        self.values: dict[Hashable, float] = {}

    @staticmethod
    def folder_of(out: Path) -> Path:
        return out.with_suffix(".evaluations")

    def load(self) -> dict[Hashable, float]:
        """The values of this request already journaled."""
        self.values = {}
        try:
            lines = self.path.read_text().splitlines()
        except FileNotFoundError:
            return {}
        except OSError as e:
            raise UserError(f"{self.path}: cannot read the PSO journal ({e.strerror}); expected a "
                            "readable file (or delete it to start over)") from None
        try:
            head = json.loads(lines[0]) if lines else {}
            if head.get("request") != self.request_key:
                return {}
            for line in lines[1:]:
                row = json.loads(line)
                self.values[tuple(int(i) for i in row["grid"])] = float(row["reward"])
        except (ValueError, KeyError, TypeError, AttributeError):
            raise UserError(f"{self.path}: not a PSO journal (a line is not "
                            '{"grid": [i, j, k], "reward": r}); expected the file vo-rl pso writes '
                            "(or delete it to start over)") from None
        return dict(self.values)

    def add(self, values: Mapping[Hashable, float]) -> None:
        """Record a generation's values (the whole journal is rewritten atomically)."""
        self.values.update(values)
        lines = [json.dumps({"request": self.request_key, "producer": f"vo-adapt {__version__}"})]
        lines += [json.dumps({"grid": [int(i) for i in k], "reward": v}) for k, v in self.values.items()]
        atomic.write_text(self.path, "\n".join(lines) + "\n")


def optimise_static(stores: Sequence[str], config: str, section: str, split: str, s: float | None,
                    pso: PSOConfig, out: str | Path, *, progress: bool = True) -> dict[str, Any]:
    """``vo-rl pso``: PSO of one static parameter set on ``split``; writes the result YAML.

    A rerun whose ``out`` already answers the same request (data, split, s, budget, swarm, seed,
    env settings) returns that result without optimising again. Every value computed is kept in
    :class:`EvaluationJournal` beside ``out``: a run that was stopped continues where it stopped,
    and a rerun with a larger ``--budget`` replays the smaller run's evaluations and pays only for
    the new ones (the swarm is the same either way).

    Args:
        stores: stores holding the split.
        config, section: train.yaml and section (splits, env: reward, runtime model, schedule).
        split: "train" (the paper) or "test".
        s: constraint multiplier (None: the config's ``env.reward.s``).
        pso: swarm settings (``pso.seed`` also seeds the regime schedule).
        out: result YAML path.

    Returns:
        The mapping written to ``out``.
    """
    out = Path(out)
    if out.suffix not in (".yaml", ".yml"):
        raise UserError(f"--out {out}: expected a .yaml path")
    lock.check_output_file(out, "PSO result (--out)")
    tc = load_train_config(config, section)
    env_cfg = tc.env
    if s is not None:
        env_cfg = dataclasses.replace(env_cfg, reward=dataclasses.replace(env_cfg.reward, s=float(s)))
    stores = vstore.canonical_urls(stores)
    refs = resolve_split(stores, tc.splits, split, env_cfg.loader.schedule.regimes)
    request = {"s": float(env_cfg.reward.s), "budget": pso.budget, "particles": pso.particles,
               "seed": pso.seed, "data": list(stores), "split": split,
               "trajectories": [r.name for r in refs], "env": play_settings(env_cfg),
               "data_fingerprint": data_fingerprint(refs, [r.array_path for r in env_cfg.loader.schedule.regimes]
                                                    + ["flow_px", "flow_mask"])}
    if out.is_file():  # an identical request was answered already: idempotent rerun, no work
        done = read_yaml_mapping(out)
        if all(done.get(k) == v for k, v in request.items()):
            return done
    folder = EvaluationJournal.folder_of(out)
    with lock.writer_lock(folder, "PSO journal folder"):
        return _optimise(refs, request, env_cfg, pso, out, folder, config, section, progress)


def _optimise(refs: Sequence[Any], request: dict[str, Any], env_cfg: Any, pso: PSOConfig, out: Path,
              folder: Path, config: str, section: str, progress: bool) -> dict[str, Any]:
    key = {k: v for k, v in request.items() if k != "budget"}
    journal = EvaluationJournal(folder, json_digest(key))
    known = journal.load()
    objective = TrainingReward(tuple(refs), env_cfg, pso.seed)
    cb = None
    bar = None
    if progress:
        bar = progress_bar("pso", unit="evaluations", fields=("best {task.fields[best]:.4f}",))
        task = bar.add_task("pso", total=pso.budget, best=float("nan"))
        cb = lambda done, total, best: bar.update(task, completed=done, best=best)  # noqa: E731
    try:
        if bar is not None:
            bar.start()
        res = maximize_pso(objective, pso, key=grid_key, progress=cb, known=known, evaluated=journal.add)
    finally:
        if bar is not None:
            bar.stop()
    p = params_from_action(res.best_action)
    result = {
        "method": "PSO",
        "params": {"fast_threshold": p.fast_threshold, "patch_size": p.patch_size,
                   "ransac_px": p.ransac_px},
        "action": [float(v) for v in res.best_action],
        "reward": res.best_reward,
        "initial_swarm": {"best_reward": res.initial_best_reward, "mean_reward": res.initial_mean_reward},
        **request, "workers": pso.workers, "evaluations_unique": res.n_unique,
        "evaluations_replayed": len(set(known) & {grid_key(a) for a in res.actions}),
        "journal": str(journal.path),
        "n_frames": int(sum(r.n_frames for r in refs)), "config": f"{config}:{section}",
        "optimizer": f"nevergrad {ng.__version__} ConfiguredPSO(omega={pso.omega:.4f}, "
                     f"phip={pso.phip:.4f}, phig={pso.phig:.4f})",
        "producer": f"vo-adapt {__version__}",
    }
    atomic.write_yaml(out, result)
    return result
