"""Encoder pretraining on the paper's surrogate contextual bandit ("CNN Encoder Training"), with SAC.

One bandit round per frame pair (t-1, t) of the regime stream (:class:`vo_rl.streams.loader.RegimeStream`,
so the encoder sees all three appearance regimes):

* context: frame t-1 as a grey image plus a FAST threshold drawn uniformly from the grid of
  :mod:`vo_rl.scoring.params`, given normalised (the action value at the centre of its grid bin, in (-1, 1));
* action: the KLT patch size, one value in [-1, 1] mapped through :mod:`vo_rl.scoring.params`;
* reward: minus the average feature drift: a fresh frontend detects on frame t-1 at that FAST
  threshold and tracks into frame t with that patch size (RANSAC threshold fixed at
  ``ransac_px``); the drift is the endpoint error of each track against the ground-truth flow
  (:func:`vo_rl.scoring.reward.update_metrics`), capped at ``epe_cap_px`` (20 px, the cap the paper's
  quality term uses) so one lost track cannot dominate; no valid track gives ``-epe_cap_px``.

Every round is its own episode (terminated after one step) and SAC runs with gamma = 0. The image
encoder is the SAC feature extractor (:class:`BanditExtractor`: encoder(image) concatenated with the
FAST threshold, followed by SB3's small MLPs, as the paper describes). Actor and critic each have
one (``share_features_extractor=False``); we keep the *critic's* encoder: with gamma = 0 the critic
regresses the reward itself, drift as a function of image, threshold and patch size, a dense
supervised signal about how appearance affects tracking, while the actor's extractor only receives
the gradient of Q through the action. The kept encoder is frozen and saved with
:func:`vo_rl.encoder.model.save_encoder`.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.utils import set_random_seed

from vo_data import lock
from vo_data import store as vstore
from vo_data.config import check_range, config_to_dict, load_config, read_yaml_mapping
from vo_data.errors import UserError
from vo_data.progress import progress_bar
from vo_rl.encoder.model import EMBED_DIM, ImageEncoder, freeze, read_encoder_meta, save_encoder
from vo_rl.frontend import KLTFrontend
from vo_rl.frontend.config import FrontendConfig
from vo_rl.scoring import params as P
from vo_rl.scoring.reward import correspondences, update_metrics
from vo_rl.streams.loader import LoaderConfig, LoaderFrame, RegimeStream
from vo_rl.streams.splits import SplitConfig, TrajRef, resolve_split


@dataclass(frozen=True)
class PretrainConfig:
    """Settings of ``vo-rl pretrain-encoder`` (the ``pretrain:`` section of configs/train.yaml).

    Attributes:
        steps: bandit rounds (frame pairs) = SAC environment steps.
        seed: seed of the stream, the FAST draws and torch.
        buffer_size: replay capacity in rounds; memory is about 2 x buffer_size x H x W bytes
            (SB3 stores observation and next observation): 1.6 GB at 640x640 for 2048.
        batch_size, learning_rate, learning_starts, gradient_steps: SAC settings.
        net_arch: the small MLPs after [embedding, FAST threshold].
        ransac_px: fixed RANSAC threshold of the bandit's frontend (snapped to the grid).
        epe_cap_px: per-track drift cap in the reward.
        device: torch device ("auto", "cpu", "cuda").
        torch_threads: intra-op CPU threads (0: torch's default). One by default: with two
            threads on a 2-core machine that is doing anything else, OpenMP spin-waiting made the
            small convolutions and batch norms of this CNN 10-20x slower (measured).
        splits: which trajectories to use (the train split).
        loader: regime schedule of the stream.
        frontend: fixed frontend settings.
    """

    steps: int = 20000
    seed: int = 0
    buffer_size: int = 2048
    batch_size: int = 64
    learning_rate: float = 3e-4
    learning_starts: int = 256
    gradient_steps: int = 1
    net_arch: tuple[int, ...] = (64, 64)
    ransac_px: float = 2.0
    epe_cap_px: float = 20.0
    device: str = "auto"
    torch_threads: int = 1
    splits: SplitConfig = field(default_factory=SplitConfig)
    loader: LoaderConfig = field(default_factory=LoaderConfig)
    frontend: FrontendConfig = field(default_factory=FrontendConfig)

    def __post_init__(self) -> None:
        check_range("steps", self.steps, 1, 10**10)
        check_range("seed", self.seed, 0, 2**32 - 1)
        check_range("buffer_size", self.buffer_size, 1, 10**8)
        check_range("batch_size", self.batch_size, 1, 10**6)
        check_range("learning_rate", self.learning_rate, 0.0, 1.0, lo_open=True)
        check_range("learning_starts", self.learning_starts, 0, 10**10)
        check_range("gradient_steps", self.gradient_steps, 1, 1000)
        check_range("ransac_px", self.ransac_px, 0.0, 3.0)
        check_range("epe_cap_px", self.epe_cap_px, 0.0, 1e4, lo_open=True)
        check_range("torch_threads", self.torch_threads, 0, 4096)


def load_pretrain_config(path: str | Path, overrides: dict[str, Any] | None = None) -> PretrainConfig:
    """The ``pretrain:`` section of a training YAML; ``splits`` default to the ``train:`` section's
    (so the encoder never sees test trajectories); ``overrides`` (None values skipped) go on top."""
    data = read_yaml_mapping(path)
    section = dict(data.get("pretrain") or {})
    if "splits" not in section and isinstance(data.get("train"), dict) and "splits" in data["train"]:
        section["splits"] = data["train"]["splits"]
    section.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return load_config(PretrainConfig, section, f"{path}:pretrain")


def drift_reward(update: Any, flow_px: np.ndarray, flow_mask: np.ndarray, cap_px: float) -> float:
    """Minus the mean capped endpoint error of an update's tracks (``-cap_px`` without any)."""
    epe = update_metrics(*correspondences(update), flow_px, flow_mask).valid_epe_px
    return -float(np.mean(np.minimum(epe, cap_px))) if epe.size else -float(cap_px)


class PatchSizeBandit(gym.Env):
    """The surrogate contextual bandit (see the module docstring); one step per episode.

    Observation ``{"image": (1, H, W) uint8, "fast": (1,) float32}``; action (1,) in [-1, 1].
    ``info`` carries ``fast_threshold``, ``patch_size``, ``regime``, ``trajectory``, ``frame``.
    """

    metadata = {"render_modes": []}

    def __init__(self, refs: Sequence[TrajRef], cfg: PretrainConfig = PretrainConfig(),
                 seed: int | Sequence[int] = 0) -> None:
        super().__init__()
        sizes = {(r.height, r.width) for r in refs}
        if len(sizes) != 1:
            raise UserError(f"pretrain-encoder: trajectories of different image sizes {sorted(sizes)}; "
                            "expected one size (pass stores of one resolution)")
        (h, w), = sizes
        self.cfg = cfg
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (1, h, w), np.uint8),
            "fast": spaces.Box(-1.0, 1.0, (1,), np.float32),
        })
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._stream = RegimeStream(refs, cfg.loader, seed, with_flow=True)
        self._fast_rng = np.random.default_rng(np.random.SeedSequence(
            [int(s) for s in np.atleast_1d(seed)] + [0xFA57]))
        self._i_ransac = P.index_from_params(P.FrontendParams(20, 15, cfg.ransac_px))[2]
        self._frontends: dict[tuple, Any] = {}
        self._pair: tuple[LoaderFrame, LoaderFrame] | None = None
        self._i_fast = 0

    def _next_pair(self) -> tuple[LoaderFrame, LoaderFrame]:
        prev = self._stream.next()
        cur = self._stream.next()
        while cur.new_sequence:
            prev, cur = cur, self._stream.next()
        return prev, cur

    def _frontend(self, ref: TrajRef):
        key = ref.K
        if key not in self._frontends:
            self._frontends[key] = KLTFrontend(self.cfg.frontend, np.asarray(ref.K, dtype=np.float64))
        return self._frontends[key]

    def _obs(self) -> dict[str, np.ndarray]:
        fast = P.action_from_index(self._i_fast, 0, 0)[0]
        return {"image": np.asarray(self._pair[0].gray)[None].copy(),
                "fast": np.array([fast], np.float32)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._stream.reseed(seed)
            self._fast_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xFA57]))
        self._pair = self._next_pair()
        self._i_fast = int(self._fast_rng.integers(P.GRID_SIZES[0]))
        return self._obs(), {}

    def step(self, action: np.ndarray):
        prev, cur = self._pair
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        i_patch = P.index_from_action(np.array([0.0, a[0], 0.0]))[1]
        params = P.params_from_index(self._i_fast, i_patch, self._i_ransac)
        frontend = self._frontend(cur.ref)
        frontend.reset()
        frontend.update(prev.gray, params)
        update = frontend.update(cur.gray, params)
        reward = drift_reward(update, cur.flow_px, cur.flow_mask, self.cfg.epe_cap_px)
        info = {"fast_threshold": params.fast_threshold, "patch_size": params.patch_size,
                "regime": prev.regime.value, "trajectory": cur.ref.key, "frame": cur.frame}
        return self._obs(), reward, True, False, info

    def close(self) -> None:
        self._stream.close()
        super().close()


def _extractor_class():
    """:class:`BanditExtractor`, defined lazily so importing this module does not import SB3."""

    class BanditExtractor(BaseFeaturesExtractor):
        """{"image": (B, 1, H, W) in [0, 1] (SB3 divides uint8 by 255), "fast": (B, 1)} -> (B, 129)."""

        def __init__(self, observation_space: spaces.Dict) -> None:
            super().__init__(observation_space, features_dim=EMBED_DIM + 1)
            self.encoder = ImageEncoder()

        def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
            return torch.cat([self.encoder(obs["image"].float()), obs["fast"].float()], dim=1)

    return BanditExtractor


def pretrain_encoder(stores: Sequence[str], cfg: PretrainConfig, out_dir: str | Path,
                     progress: bool = True) -> str:
    """Train the encoder on the bandit with SAC, freeze and save it; returns the encoder id.

    ``out_dir`` is held by one writer at a time (a second pretraining into it is refused)."""
    out = lock.check_output_dir(out_dir, "encoder directory (--out)", create=False)
    with lock.writer_lock(out, "encoder directory"):
        return _pretrain_encoder(stores, cfg, out, progress)


def _pretrain_encoder(stores: Sequence[str], cfg: PretrainConfig, out: Path, progress: bool) -> str:
    stores = vstore.canonical_urls(stores)
    if (out / "encoder.json").is_file():
        done = read_encoder_meta(out)
        trained = done.get("training", {})
        if trained.get("config") == config_to_dict(cfg) and trained.get("stores") == stores:
            return done["encoder_id"]  # same request: nothing to redo (idempotent rerun)
        raise UserError(f"{out}: already holds an encoder trained with other settings or stores; "
                        "expected a new --out directory")
    refs = resolve_split(stores, cfg.splits, "train", cfg.loader.schedule.regimes)
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    set_random_seed(cfg.seed)
    env = PatchSizeBandit(refs, cfg, seed=(cfg.seed,))
    model = SAC("MultiInputPolicy", env, gamma=0.0, buffer_size=cfg.buffer_size,
                batch_size=cfg.batch_size, learning_rate=cfg.learning_rate,
                learning_starts=cfg.learning_starts, gradient_steps=cfg.gradient_steps,
                train_freq=1, seed=cfg.seed, device=cfg.device, verbose=0,
                policy_kwargs=dict(features_extractor_class=_extractor_class(),
                                   share_features_extractor=False, net_arch=list(cfg.net_arch)))

    model.set_logger(Logger(None, []))  # no SB3 temp log folder
    callback = _progress_callback(cfg.steps) if progress else None
    model.learn(cfg.steps, callback=callback)
    encoder = copy.deepcopy(model.policy.critic.features_extractor.encoder).to("cpu")
    rewards = list(callback.rewards) if callback is not None else []
    env.close()
    enc_id = save_encoder(freeze(encoder), out, training={
        "task": "surrogate contextual bandit (patch size | frame, FAST threshold), SAC gamma 0",
        "stores": stores, "trajectories": [r.key for r in refs], "config": config_to_dict(cfg),
        "mean_reward_first_10pct": float(np.mean(rewards[: max(1, len(rewards) // 10)])) if rewards else None,
        "mean_reward_last_10pct": float(np.mean(rewards[-max(1, len(rewards) // 10):])) if rewards else None,
        "torch": torch.__version__})
    return enc_id


def _progress_callback(total: int):
    class _Progress(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.rewards: list[float] = []
            self._bar = None

        def _on_training_start(self) -> None:
            self._bar = progress_bar("pretrain-encoder", unit="rounds", fields=("drift {task.fields[drift]}",),
                                     transient=False)
            self._bar.start()
            self._task = self._bar.add_task("pretrain", total=total, drift="-")

        def _on_step(self) -> bool:
            self.rewards.extend(float(r) for r in self.locals["rewards"])
            if self.num_timesteps % 50 == 0 or self.num_timesteps == total:
                recent = self.rewards[-200:]
                self._bar.update(self._task, completed=self.num_timesteps,
                                 drift=f"{-np.mean(recent):.2f} px")
            return True

        def _on_training_end(self) -> None:
            self._bar.update(self._task, completed=self.num_timesteps)
            self._bar.stop()

    return _Progress()
