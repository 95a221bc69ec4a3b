"""PPO training of the adaptive frontend (paper, "Training Details", Table III): ``vo-rl train``.

Stable-baselines3's PPO, unmodified, with :class:`vo_rl.rl.policy.PrivilegedCriticPolicy`, over
``n_envs`` :class:`vo_rl.rl.env.FrontendEnv` in ``workers`` spawned processes, each stepping its
group of envs per round trip (:class:`vo_rl.rl.vec.GroupedSubprocVecEnv`; a ``DummyVecEnv`` when
``n_envs == 1`` or ``vec_env: dummy``), wrapped in ``VecMonitor``. The
learning rate decays linearly from ``lr_start`` to ``lr_end`` over ``total_steps`` transitions.

Run directory (``--out runs/NAME``), the contract that evaluation and export read::

    runs/NAME/
      config.yaml        the resolved TrainConfig (YAML section + CLI overrides), absolute paths
      run.json           {"argv", "version", "git_commit", "git_dirty", "started_utc",
                          "data", "init_action": null or {"spec", "action", "params"},
                          "resumes": [{"argv", "num_timesteps", "utc"}]}
      split.json         the resolved train split: [{store, key, n_frames, rate_hz, width,
                          height, K, offset}, ...] (the split index the critic saw)
      env.json           what a deployment needs to rebuild observations: {"obs_dim",
                          "obs_layout" (slices), "priv_dim", "fourier_bands", "env" (EnvConfig
                          as a dict), "encoder_id", "encoder_dir": "encoder", "action":
                          "vo_rl.scoring.params: action in [-1, 1]^3 -> (fast_threshold,
                          patch_size, ransac_px)"}
      encoder/           copy of the frozen encoder (encoder.pt + encoder.json)
      checkpoints/       ckpt_<num_timesteps>_steps.zip  (PPO.save: policy, optimiser, step count)
      tb/                tensorboard logs (PPO_1/...; a resume appends to the same run)
      model.zip          the final model (PPO.save), written last
      final.json         {"num_timesteps", "wall_s", "transitions_per_s"}, written after model.zip

Load the policy with ``PPO.load("runs/NAME/model.zip")`` (or :func:`load_run`); the deterministic
actor is ``vo_rl.rl.policy.DeterministicActor(model.policy)`` over ``obs["obs"]``.

Resume: ``--resume`` loads the newest checkpoint and continues until ``total_steps``
(``num_timesteps`` carries on, the learning-rate schedule continues where it was; the env streams
are reseeded with ``(seed, env_index, num_timesteps)``, so a resumed run is not bit-identical to an
uninterrupted one). Checkpoints are taken at the start of a rollout, after the previous update,
so no collected transition is counted without having been learned from.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import os
import pickle
import re
import shutil
import subprocess
import sys
import time
import zipfile
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import cv2
import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.utils import LinearSchedule, set_random_seed
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

from vo_data import atomic, lock
from vo_data import store as vstore
from vo_data.config import check_choice, check_range, config_to_dict, load_config, read_yaml_mapping
from vo_data.errors import UserError
from vo_rl import __version__
from vo_rl.baselines.presets import load_pso_result, static_params
from vo_rl.encoder.model import read_encoder_meta
from vo_rl.rl import env as venv
from vo_rl.rl.callbacks import CheckpointOnRollout, RewardTermsLogger, RichProgress, TorchThreads
from vo_rl.rl.env import EnvConfig, FrontendEnv
from vo_rl.rl.policy import ACTIVATIONS, PrivilegedCriticPolicy
from vo_rl.rl.vec import GroupedSubprocVecEnv
from vo_rl.scoring.params import action_from_params, params_from_action
from vo_rl.streams.splits import SplitConfig, TrajRef, resolve_split

CHECKPOINT_RE = re.compile(r"ckpt_(\d+)_steps\.zip$")
#: What ``ppo.init_action`` may be (the one-line error of a bad spec).
INIT_ACTION_EXPECTED = ("expected '' (the centre of the action space), static:NAME, "
                        "static:FAST,PATCH,RANSAC or a `vo-rl pso` result .yaml")
#: Config keys a --resume may change (they do not change what is learned).
RESUMABLE_CHANGES = ("total_steps", "device", "vec_env", "workers", "torch_threads",
                     "checkpoint_every", "keep_checkpoints")


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (defaults: the paper's Table III and "Training Details").

    Attributes:
        gamma, gae_lambda, n_epochs, clip_range, ent_coef: Table III.
        n_steps: rollout steps per environment (128).
        batch_size: minibatch size (2048).
        lr_start, lr_end: learning rate, linear from lr_start to lr_end over training.
        vf_coef, max_grad_norm: SB3 defaults (the paper does not state them).
        net_pi, net_vf: actor and critic MLP sizes ([256, 256] each).
        activation: "tanh" (SB3's default for PPO; the paper does not state it) or "relu".
        log_std_init: initial log std of the Gaussian policy (SB3 default 0).
        init_action: where the actor's mean action starts. ``""`` (SB3's): the centre of the
            action space (FAST 105, patch 23 px, RANSAC 0.77 px), the action head's weights
            orthogonal with gain 0.01. Otherwise a static setting, ``static:NAME`` /
            ``static:FAST,PATCH,RANSAC`` (as ``vo-rl evaluate --policy``) or the path of a ``vo-rl
            pso`` result: the head's bias is that setting's action (grid-bin centre) and its
            weights start at 0, so the untrained policy is exactly that static setting and PPO
            learns the adaptation around it (docs/training.md, "Where the policy starts").
    """

    gamma: float = 0.99
    gae_lambda: float = 0.95
    n_epochs: int = 5
    clip_range: float = 0.2
    ent_coef: float = 0.001
    n_steps: int = 128
    batch_size: int = 2048
    lr_start: float = 1e-4
    lr_end: float = 1e-5
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    net_pi: tuple[int, ...] = (256, 256)
    net_vf: tuple[int, ...] = (256, 256)
    activation: str = "tanh"
    log_std_init: float = 0.0
    init_action: str = ""

    def __post_init__(self) -> None:
        check_range("gamma", self.gamma, 0.0, 1.0)
        check_range("gae_lambda", self.gae_lambda, 0.0, 1.0)
        check_range("n_epochs", self.n_epochs, 1, 1000)
        check_range("clip_range", self.clip_range, 0.0, 10.0, lo_open=True)
        check_range("ent_coef", self.ent_coef, 0.0, 10.0)
        check_range("n_steps", self.n_steps, 2, 10**7)
        check_range("batch_size", self.batch_size, 2, 10**8)
        check_range("lr_start", self.lr_start, 0.0, 1.0, lo_open=True)
        check_range("lr_end", self.lr_end, 0.0, 1.0)
        check_range("vf_coef", self.vf_coef, 0.0, 100.0)
        check_range("max_grad_norm", self.max_grad_norm, 0.0, 1e6, lo_open=True)
        for name in ("net_pi", "net_vf"):
            for i, n in enumerate(getattr(self, name)):
                check_range(f"{name}[{i}]", n, 1, 65536)
        check_choice("activation", self.activation, ["tanh", "relu"])
        check_range("log_std_init", self.log_std_init, -20.0, 5.0)
        if self.init_action and not (self.init_action.startswith("static:")
                                     or self.init_action.endswith((".yaml", ".yml"))):
            raise UserError(f"ppo.init_action = {self.init_action!r}: {INIT_ACTION_EXPECTED}")
        # the setting itself is resolved when a run starts (train), not when a finished run's
        # config.yaml is read back elsewhere, where the PSO file need not exist


@dataclass(frozen=True)
class TrainConfig:
    """Everything ``vo-rl train`` needs besides the stores (the ``train:`` section of train.yaml).

    Attributes:
        total_steps: environment transitions to train for (paper: 5e7).
        n_envs: parallel environments (paper: 256).
        seed: seed of torch, the action noise and every env stream.
        device: torch device for PPO ("auto", "cpu", "cuda", "cuda:1", ...).
        vec_env: "subproc" (spawned workers) or "dummy" (all envs in this process).
        workers: worker processes for ``vec_env: subproc``; the ``n_envs`` envs are split into
            that many groups, each process steps its group back to back and answers a step in one
            round trip (:class:`vo_rl.rl.vec.GroupedSubprocVecEnv`). 0: one per usable core, at
            most ``n_envs``. More envs than workers is what keeps every core busy: the learner's
            forward then runs on ``n_envs`` observations at once (issue 13, docs/training.md).
        checkpoint_every: transitions between checkpoints (rounded up to whole rollouts).
        keep_checkpoints: how many newest checkpoints to keep (0: all).
        torch_threads: intra-op threads of the learner process during PPO updates (0: torch's
            default); rollouts always use 1, the policy's MLPs are tiny and the env workers need
            the cores (on 2 busy cores, 2 threads made a 128-sample update 10x slower, measured).
        encoder: directory of the frozen encoder (``vo-rl pretrain-encoder --out``).
        splits: train/test trajectory keys or patterns.
        env: environment settings (K, reward s, frontend, runtime model, regime schedule).
        ppo: PPO hyperparameters.
    """

    total_steps: int = 50_000_000
    n_envs: int = 256
    seed: int = 0
    device: str = "auto"
    vec_env: str = "subproc"
    workers: int = 0
    checkpoint_every: int = 1_000_000
    keep_checkpoints: int = 0
    torch_threads: int = 1
    encoder: str = ""
    splits: SplitConfig = field(default_factory=SplitConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)

    def __post_init__(self) -> None:
        check_range("total_steps", self.total_steps, 1, 10**13)
        check_range("n_envs", self.n_envs, 1, 100000)
        check_range("seed", self.seed, 0, 2**32 - 1)
        check_choice("vec_env", self.vec_env, ["subproc", "dummy"])
        check_range("workers", self.workers, 0, self.n_envs)
        check_range("checkpoint_every", self.checkpoint_every, 1, 10**13)
        check_range("keep_checkpoints", self.keep_checkpoints, 0, 10**6)
        check_range("torch_threads", self.torch_threads, 0, 4096)
        if not re.fullmatch(r"auto|cpu|cuda(:\d+)?|mps", self.device):
            raise UserError(f"device = {self.device!r} is not allowed; expected auto, cpu, cuda or cuda:N")
        rollout = self.n_envs * self.ppo.n_steps
        if self.ppo.batch_size > rollout:
            raise UserError(f"ppo.batch_size = {self.ppo.batch_size} is larger than a rollout "
                            f"(n_envs {self.n_envs} x ppo.n_steps {self.ppo.n_steps} = {rollout}); "
                            "expected batch_size <= n_envs * n_steps")


def _deep_merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def load_train_config(path: str | Path, section: str = "train",
                      overrides: Mapping[str, Any] | None = None) -> TrainConfig:
    """Load a TrainConfig from YAML.

    ``section`` "train" is the base; any other section (e.g. "demo") is a partial mapping merged
    over it. ``overrides`` (CLI options, None values skipped) go on top.
    """
    data = read_yaml_mapping(path)
    if not isinstance(data.get("train", {}), Mapping):
        raise UserError(f"{path}: expected a mapping with a 'train' section")
    merged = dict(data.get("train") or {})
    if section != "train":
        if section not in data or not isinstance(data[section], Mapping):
            raise UserError(f"{path}: no section {section!r}; expected one of {sorted(data)}")
        merged = _deep_merge(merged, data[section])
    merged = _deep_merge(merged, {k: v for k, v in (overrides or {}).items() if v is not None})
    return load_config(TrainConfig, merged, f"{path}:{section}")


# ----------------------------------------------------------------------------- run directory
def git_version() -> tuple[str | None, bool | None]:
    """(HEAD commit, dirty: tracked files other than results/ changed) of the checkout holding this
    code; (None, None) outside a git checkout."""
    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                                text=True, timeout=10).stdout.strip() or None
        # results/ is output (results/experiment/ is tracked), not code: it does not make the code dirty
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".",
                                     ":(exclude)results"], cwd=root, capture_output=True, text=True,
                                    timeout=10).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        return None, None
    return commit, (dirty if commit else None)


def _utc() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _write_json(path: Path, obj: Any) -> None:
    atomic.write_json(path, obj, indent=2, sort_keys=True)


def checkpoints(run_dir: str | Path) -> list[Path]:
    """The checkpoints in ``run_dir/checkpoints``, newest (most steps) first."""
    ck = Path(run_dir) / "checkpoints"
    found = [(int(m.group(1)), p) for p in ck.glob("ckpt_*_steps.zip") if (m := CHECKPOINT_RE.search(p.name))]
    return [p for _, p in sorted(found, reverse=True)]


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The checkpoint with the most steps in ``run_dir/checkpoints`` (None if there is none)."""
    found = checkpoints(run_dir)
    return found[0] if found else None


def _load_ppo(path: Path, **kwargs: Any) -> PPO:
    """``PPO.load`` with a one-line UserError for an unreadable (truncated, corrupt) zip."""
    try:
        return PPO.load(str(path), custom_objects=_POLICY_CLASS, **kwargs)
    except (zipfile.BadZipFile, EOFError, KeyError, ValueError, RuntimeError, OSError,
            pickle.UnpicklingError) as e:
        raise UserError(f"{path}: unreadable SB3 model ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
                        "expected a complete model.zip or checkpoint written by `vo-rl train`") from None


def load_newest_checkpoint(run_dir: str | Path, warn: Callable[[str], None], **kwargs: Any) -> tuple[PPO, Path] | None:
    """The newest checkpoint of a run that loads, and its path; a corrupt newest one is skipped
    with a warning (the previous one is used). None when there is no checkpoint at all."""
    found = checkpoints(run_dir)
    for i, path in enumerate(found):
        try:
            return _load_ppo(path, **kwargs), path
        except UserError as e:
            if i + 1 == len(found):
                raise
            warn(f"warning: {e}; falling back to {found[i + 1].name}")
    return None


def env_spec(cfg: TrainConfig, encoder_id: str) -> dict[str, Any]:
    """The ``env.json`` record (observation layout and settings) of a run."""
    def sl(s: slice) -> list[int]:
        return [s.start, s.stop]

    layout = {"embedding": sl(venv.SLICE_EMBED), "counts": sl(venv.SLICE_COUNTS),
              "last_action": sl(venv.SLICE_PARAMS), "new_sequence": venv.INDEX_NEW_SEQUENCE,
              "first_step": venv.INDEX_FIRST_STEP}
    if cfg.env.frontend_state:
        layout["frontend_state"] = sl(venv.SLICE_STATE)
    return {"obs_dim": venv.obs_dim(cfg.env), "priv_dim": 2 * cfg.env.fourier_bands,
            "fourier_bands": cfg.env.fourier_bands,
            "obs_layout": layout,
            "count_scale": cfg.env.frontend.num_pts,
            "env": config_to_dict(cfg.env), "encoder_id": encoder_id, "encoder_dir": "encoder",
            "action": "vo_rl.scoring.params: action in [-1, 1]^3 -> (fast_threshold, patch_size, ransac_px)"}


#: The policy class by reference, not from the zip's pickle: runs saved before vo_rl's subpackages
#: (``vo_rl.policy``) load as well as new ones.
_POLICY_CLASS = {"policy_class": PrivilegedCriticPolicy}


def load_run(run_dir: str | Path, device: str = "cpu") -> tuple[Any, dict[str, Any]]:
    """(PPO model from ``model.zip`` or the newest checkpoint, env.json) of a run directory."""
    run = Path(run_dir)
    path = run / "model.zip" if (run / "final.json").is_file() else latest_checkpoint(run)
    if path is None or not Path(path).is_file() or not (run / "env.json").is_file():
        raise UserError(f"{run}: no trained model; expected a run directory written by `vo-rl train`")
    return _load_ppo(Path(path), device=device), json.loads((run / "env.json").read_text())


# ----------------------------------------------------------------------------- envs
def _make_env(refs: Sequence[TrajRef], env_cfg: EnvConfig, seed: tuple[int, ...], encoder_dir: str,
              encoder_id: str, single_thread: bool):
    """Env factory (top level, so spawned workers can unpickle it)."""
    if single_thread:
        cv2.setNumThreads(1)
        try:
            import torch

            torch.set_num_threads(1)
        except ImportError:  # pragma: no cover
            pass

    return FrontendEnv(refs, env_cfg, seed=seed, encoder_dir=encoder_dir, encoder_id=encoder_id)


def make_vec_env(refs: Sequence[TrajRef], cfg: TrainConfig, encoder_dir: str, encoder_id: str,
                 stream_seed: Sequence[int] = ()):
    """``VecMonitor`` over ``cfg.n_envs`` envs; env i's stream is seeded ``(seed, i, *stream_seed)``."""
    subproc = cfg.vec_env == "subproc" and cfg.n_envs > 1
    fns = [partial(_make_env, list(refs), cfg.env, (cfg.seed, i, *stream_seed), encoder_dir,
                   encoder_id, subproc) for i in range(cfg.n_envs)]
    if subproc:
        vec = GroupedSubprocVecEnv(fns, n_workers(cfg), start_method="spawn")
    else:
        vec = DummyVecEnv(fns)
    return VecMonitor(vec)


def usable_cores() -> int:
    """CPU cores this process may run on (affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def n_workers(cfg: TrainConfig) -> int:
    """Worker processes of a subproc run: ``cfg.workers``, or one per usable core (<= n_envs)."""
    return cfg.workers or max(1, min(usable_cores(), cfg.n_envs))


# ----------------------------------------------------------------------------- training
def ppo_kwargs(cfg: TrainConfig) -> dict[str, Any]:
    """Keyword arguments of ``PPO(...)`` from the config."""

    p = cfg.ppo
    return dict(
        learning_rate=LinearSchedule(p.lr_start, p.lr_end, 1.0), n_steps=p.n_steps,
        batch_size=p.batch_size, n_epochs=p.n_epochs, gamma=p.gamma, gae_lambda=p.gae_lambda,
        clip_range=p.clip_range, ent_coef=p.ent_coef, vf_coef=p.vf_coef,
        max_grad_norm=p.max_grad_norm,
        policy_kwargs=dict(net_arch=dict(pi=list(p.net_pi), vf=list(p.net_vf)),
                           activation_fn=ACTIVATIONS[p.activation], log_std_init=p.log_std_init),
    )


def initial_action(spec: str) -> np.ndarray:
    """The action (3,) of ``ppo.init_action`` ``spec``: ``static:...`` or a ``vo-rl pso`` result path."""
    if spec.startswith("static:"):
        params = static_params(spec[len("static:"):])
    elif spec.endswith((".yaml", ".yml")):
        params = load_pso_result(spec)["frontend_params"]
    else:
        raise UserError(f"ppo.init_action = {spec!r}: {INIT_ACTION_EXPECTED}")
    return action_from_params(params)


def start_policy_at(policy: PrivilegedCriticPolicy, action: np.ndarray) -> None:
    """Make the untrained actor's mean exactly ``action`` for every observation (bias = action,
    weights 0; the gradient still reaches the weights, so the next update starts learning)."""
    with torch.no_grad():
        policy.action_net.weight.zero_()
        policy.action_net.bias.copy_(torch.as_tensor(action, dtype=policy.action_net.bias.dtype))


def _prepare_run_dir(out: Path, cfg: TrainConfig, resume: bool, argv: Sequence[str],
                     stores: Sequence[str]) -> bool:
    """Create or check the run directory; returns whether a finished run is already there."""
    if out.exists() and any(p.name != lock.LOCK_NAME for p in out.iterdir()) and not resume:
        raise UserError(f"{out}: run directory exists and is not empty; expected a new --out or --resume")
    if resume and (out / "run.json").is_file():
        before = json.loads((out / "run.json").read_text()).get("data")
        if before is not None and list(before) != list(stores):
            raise UserError(f"{out}: --resume with other --data ({list(stores)}); the run was trained on "
                            f"{before}; expected the same stores (or a new --out)")
    if resume and (out / "config.yaml").is_file():
        old = read_yaml_mapping(out / "config.yaml")
        new = config_to_dict(cfg)
        changed = sorted(k for k in new if k not in RESUMABLE_CHANGES and old.get(k) != new.get(k))
        if changed:
            raise UserError(f"{out}: --resume with a different config ({changed} differ from "
                            f"{out / 'config.yaml'}); expected the same config (only "
                            f"{list(RESUMABLE_CHANGES)} may change)")
        done = (out / "final.json").is_file() and json.loads((out / "final.json").read_text()).get(
            "num_timesteps", 0) >= cfg.total_steps
        return done
    out.mkdir(parents=True, exist_ok=True)
    commit, dirty = git_version()

    start = None
    if cfg.ppo.init_action:  # what the policy started as, readable where the PSO file is not
        action = initial_action(cfg.ppo.init_action)
        start = {"spec": cfg.ppo.init_action, "action": action.tolist(),
                 "params": dataclasses.asdict(params_from_action(action))}
    _write_json(out / "run.json", {"argv": list(argv), "version": f"vo-adapt {__version__}",
                                   "git_commit": commit, "git_dirty": dirty, "started_utc": _utc(),
                                   "data": list(stores), "init_action": start, "resumes": []})
    return False


def train(stores: Sequence[str], cfg: TrainConfig, out_dir: str | Path, *, resume: bool = False,
          argv: Sequence[str] = (), progress: bool = True,
          notice: Callable[[str], None] = lambda m: print(m, file=sys.stderr)) -> Path:
    """Train a policy; returns the run directory (layout in the module docstring).

    Args:
        stores: store paths/URLs holding the split's trajectories (regime streams needed).
        cfg: the resolved training config.
        out_dir: run directory.
        resume: continue from the newest checkpoint of ``out_dir`` that loads (a corrupt newest one
            is skipped with a warning; with none at all it says so and starts fresh); the stores
            must be the run's own.
        argv: the command line, recorded in run.json.
        progress: show a rich progress bar.
        notice: where warnings and notices go (default stderr).

    The run directory is held by one writer at a time: a second ``train`` into it is refused.
    """
    out = lock.check_output_dir(out_dir, "run directory (--out)", create=False)
    with lock.writer_lock(out, "run directory"):
        return _train(stores, cfg, out, resume=resume, argv=argv, progress=progress, notice=notice)


def _train(stores: Sequence[str], cfg: TrainConfig, out: Path, *, resume: bool, argv: Sequence[str],
           progress: bool, notice: Callable[[str], None]) -> Path:
    if not cfg.encoder:
        raise UserError("encoder: no encoder directory; expected `encoder:` in the config or "
                        "--encoder DIR (make one with `vo-rl pretrain-encoder`)")
    enc_src = Path(cfg.encoder)
    encoder_id = read_encoder_meta(enc_src)["encoder_id"]
    cfg = dataclasses.replace(cfg, encoder=str(enc_src.resolve()))
    if cfg.ppo.init_action.endswith((".yaml", ".yml")) and not cfg.ppo.init_action.startswith("static:"):
        cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(
            cfg.ppo, init_action=str(Path(cfg.ppo.init_action).resolve())))
    if cfg.ppo.init_action and not resume:
        initial_action(cfg.ppo.init_action)  # an unknown preset or a missing file: one line, before any work
    stores = vstore.canonical_urls(stores)
    refs = resolve_split(stores, cfg.splits, "train", cfg.env.loader.schedule.regimes)
    if _prepare_run_dir(out, cfg, resume, argv, stores):
        return out
    # config, split, encoder copy and env spec: rewritten identically on resume
    atomic.write_yaml(out / "config.yaml", config_to_dict(cfg))
    _write_json(out / "split.json", [dataclasses.asdict(r) for r in refs])
    enc_dst = out / "encoder"
    if not (enc_dst / "encoder.json").is_file():
        shutil.copytree(enc_src, enc_dst, dirs_exist_ok=True)
    _write_json(out / "env.json", env_spec(cfg, encoder_id))
    return _learn(refs, cfg, out, str(enc_dst.resolve()), encoder_id, resume, argv, progress, notice)


def _learn(refs: list[TrajRef], cfg: TrainConfig, out: Path, encoder_dir: str, encoder_id: str,
           resume: bool, argv: Sequence[str], progress: bool, notice: Callable[[str], None]) -> Path:
    loaded = load_newest_checkpoint(out, notice, device=cfg.device, tensorboard_log=str(out / "tb")) \
        if resume else None
    if resume and loaded is None:
        notice(f"{out}: --resume found no checkpoint in {out / 'checkpoints'}; starting fresh")
    model, ckpt = loaded if loaded is not None else (None, None)
    done_steps = int(CHECKPOINT_RE.search(ckpt.name).group(1)) if ckpt is not None else 0
    if done_steps > cfg.total_steps:
        raise UserError(f"{ckpt}: checkpoint at {done_steps} transitions is past total_steps = "
                        f"{cfg.total_steps}; expected total_steps >= {done_steps} to resume")
    vec = make_vec_env(refs, cfg, encoder_dir, encoder_id, (done_steps,) if ckpt else ())
    try:
        set_random_seed(cfg.seed + done_steps)
        if model is not None:
            model.set_env(vec)  # the envs are fresh: set_env clears the last observation, learn() resets
            run = json.loads((out / "run.json").read_text())
            run["resumes"].append({"argv": list(argv), "num_timesteps": int(model.num_timesteps),
                                   "checkpoint": ckpt.name, "utc": _utc()})
            _write_json(out / "run.json", run)
        else:
            model = PPO(PrivilegedCriticPolicy, vec, device=cfg.device, tensorboard_log=str(out / "tb"),
                        verbose=0, **ppo_kwargs(cfg))
            if cfg.ppo.init_action:
                start_policy_at(model.policy, initial_action(cfg.ppo.init_action))
        model.action_space.seed(cfg.seed + done_steps)
        remaining = cfg.total_steps - int(model.num_timesteps)
        start = time.perf_counter()
        steps0 = int(model.num_timesteps)
        if remaining > 0:
            callbacks = [CheckpointOnRollout(out / "checkpoints", cfg.checkpoint_every, cfg.keep_checkpoints),
                         RewardTermsLogger(), TorchThreads(cfg.torch_threads)]
            if progress:
                callbacks.append(RichProgress(cfg.total_steps))
            model.learn(remaining, callback=CallbackList(callbacks), reset_num_timesteps=False,
                        tb_log_name="PPO")
        wall = time.perf_counter() - start
        with atomic.atomic_path(out / "model.zip") as tmp:
            model.save(str(tmp))
        n = int(model.num_timesteps)
        _write_json(out / "final.json", {"num_timesteps": n, "wall_s": wall,
                                         "transitions_per_s": (n - steps0) / wall if wall > 0 else None})
    finally:
        vec.close()
    return out
