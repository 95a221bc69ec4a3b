"""The gymnasium environment: one decision step = K frontend updates at one action.

Composition (each piece is its own module): :class:`vo_rl.streams.loader.RegimeStream` streams frames of a
split with switching regimes; :mod:`vo_rl.scoring.params` maps the action to frontend parameters;
:class:`vo_rl.frontend.KLTFrontend` tracks; :func:`vo_rl.scoring.reward.step_reward` scores the step; the
frozen encoder's embedding of the frame comes from the store's cache (``vo-rl embed``) or, where
there is none, from live inference (:func:`vo_rl.encoder.model.embed_gray`, the same numbers).

Timing of a step. The observation shows frame t (the next frame the frontend will process). The
action a_t (Box(-1, 1, (3,))) becomes frontend parameters; the frontend processes frames
t .. t+K-1 with them (K = ``updates_per_step``; a step stops early at a trajectory's end); the
reward is the paper's r = r_track + r_cov + r_comp over those K updates (runtime summed over them,
:mod:`vo_rl.scoring.reward`); the next observation shows frame t+K. On the first frame of a sequence the
frontend has nothing to track yet, so that update has no correspondences (Q = 0, F = 1, as the
paper defines them); the "new sequence" flag tells the policy and critic so.

Episodes. A trajectory's end truncates the episode (``truncated=True``: the world does not end
there, so PPO bootstraps from the last observation); the automatic reset then starts the next
trajectory of the stream. ``max_episode_steps > 0`` also truncates after that many steps; the
reset then carries on in the same trajectory with a fresh frontend. Regime switches never end an
episode and never reset the frontend. ``reset(seed=s)`` restarts the stream from seed ``s``;
``reset()`` without a seed continues it.

Observation (``Dict``, see :mod:`vo_rl.rl.policy`):
  * ``obs`` (135,) float32, what the actor sees, in this order:
    [0:128] image embedding of frame t; [128:130] tracked-feature counts after the final update
    of the previous and the one-before-previous decision step, divided by ``FrontendConfig.num_pts``
    (0 when there was no such step since the reset); [130:133] the parameters applied in the
    previous step, as the action at the centre of their grid bins (``params.action_from_params``,
    in (-1, 1); 0 after a reset); [133] 1 if frame t starts a new sequence; [134] 1 on the first
    step after a reset. That is the paper's observation (``OBS_DIM``).
  * with ``EnvConfig.frontend_state`` (beyond the paper; ``OBS_DIM_STATE`` = 139), four more
    entries describe the previous step's final update, all of them things the frontend knows on
    a robot (no ground truth): [135] its budget load ``s beta0 tau_hat K / B`` (the runtime
    model's estimate of that update, scaled to the step of K updates; above 1 is over budget,
    clipped to [0, 4]); [136] corners it detected / ``num_pts``; [137] the share of the points
    handed to KLT that KLT lost; [138] the share RANSAC rejected. All 0 after a reset. A policy
    trained without them reads the first 135 entries (:func:`actor_obs`).
  * ``priv`` (34,) float32, critic only: the split index of frame t as Fourier features,
    :func:`fourier_features`.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from vo_data.config import check_range, config_to_dict
from vo_data.errors import UserError
from vo_data.geometry import FlowMask
from vo_rl.encoder.model import EMBED_DIM, embed_gray, load_encoder
from vo_rl.frontend import KLTFrontend
from vo_rl.frontend.config import FrontendConfig
from vo_rl.scoring import params as action_params
from vo_rl.scoring import runtime_model
from vo_rl.scoring.record import frame_record
from vo_rl.scoring.reward import RewardConfig, StepReward, step_reward
from vo_rl.scoring.runtime_model import RuntimeModelConfig
from vo_rl.streams.loader import LoaderConfig, LoaderFrame, RegimeStream
from vo_rl.streams.splits import TrajRef

#: 17 bands resolve 2**17 = 131072 frames (the paper trains on 68000); see fourier_features.
FOURIER_BANDS = 17
N_COUNTS = 2
N_PARAMS = 3
N_FLAGS = 2
#: The paper's observation: embedding, counts, last action, flags.
OBS_DIM = EMBED_DIM + N_COUNTS + N_PARAMS + N_FLAGS
#: Frontend-state entries after the paper's (``EnvConfig.frontend_state``): budget load,
#: detected share, KLT-lost share, RANSAC-rejected share of the previous step's final update.
N_STATE = 4
OBS_DIM_STATE = OBS_DIM + N_STATE
#: Budget loads above this are clipped (4 x the budget is far past any useful setting).
MAX_BUDGET_LOAD = 4.0
#: Slices of ``obs`` (for evaluation/export and tests).
SLICE_EMBED = slice(0, EMBED_DIM)
SLICE_COUNTS = slice(EMBED_DIM, EMBED_DIM + N_COUNTS)
SLICE_PARAMS = slice(EMBED_DIM + N_COUNTS, EMBED_DIM + N_COUNTS + N_PARAMS)
INDEX_NEW_SEQUENCE = OBS_DIM - 2
INDEX_FIRST_STEP = OBS_DIM - 1
SLICE_STATE = slice(OBS_DIM, OBS_DIM_STATE)


def fourier_features(index: int | np.ndarray, bands: int = FOURIER_BANDS) -> np.ndarray:
    """Fourier features of a frame index (Tancik et al. 2020 positional encoding).

    With v = index / 2**bands, returns [sin(2^k pi v) for k < bands] + [cos(2^k pi v) for k <
    bands]: periods from 2**(bands+1) frames down to 4 frames, so every index below 2**bands
    gets a distinct code (larger ones wrap).

    Args:
        index: integer frame index (scalar or (N,)).
        bands: frequency bands.

    Returns:
        (2 * bands,) float32 for a scalar, (N, 2 * bands) for an array.
    """
    ang = np.asarray(index, dtype=np.float64)[..., None] * _angular_frequencies(bands)
    return np.concatenate([np.sin(ang), np.cos(ang)], axis=-1).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _angular_frequencies(bands: int) -> np.ndarray:
    """(bands,) pi 2^k / 2^bands, radians per frame."""
    return np.pi * (2.0 ** np.arange(bands)) / float(2 ** bands)


@dataclass(frozen=True)
class EnvConfig:
    """Environment settings.

    Attributes:
        updates_per_step: K, frontend updates per decision step (1 in training, 4 on real data).
        max_episode_steps: truncate episodes after this many steps (0: only at a trajectory's end).
        fourier_bands: bands of the privileged frame-index encoding.
        frontend: fixed frontend settings (OpenVINS defaults).
        reward: budget side of the reward (constraint multiplier ``s``, ``budget_ms``).
        runtime_model: runtime-model coefficients (the paper's Table II by default).
        loader: regime schedule and stream settings.
        frontend_state: also show the actor the previous step's frontend state (budget load,
            detected, KLT-lost and RANSAC-rejected shares; module docstring). Off: the paper's
            observation.
    """

    updates_per_step: int = 1
    max_episode_steps: int = 0
    fourier_bands: int = FOURIER_BANDS
    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    runtime_model: RuntimeModelConfig = field(default_factory=RuntimeModelConfig)
    loader: LoaderConfig = field(default_factory=LoaderConfig)
    frontend_state: bool = False

    def __post_init__(self) -> None:
        check_range("updates_per_step", self.updates_per_step, 1, 1000)
        check_range("max_episode_steps", self.max_episode_steps, 0, 10**12)
        check_range("fourier_bands", self.fourier_bands, 1, 30)


def obs_dim(cfg: EnvConfig) -> int:
    """Length of the actor's observation under ``cfg`` (``OBS_DIM`` or ``OBS_DIM_STATE``)."""
    return OBS_DIM_STATE if cfg.frontend_state else OBS_DIM


def actor_obs(obs: np.ndarray, dim: int) -> np.ndarray:
    """The first ``dim`` entries of an observation (of one or a batch): a policy trained on the
    paper's observation reads those of a longer one, since the extra entries come last."""
    if obs.shape[-1] < dim:
        raise ValueError(f"an observation of {obs.shape[-1]} entries; the policy expects {dim} "
                         "(was it trained with EnvConfig.frontend_state?)")
    return obs[..., :dim]


def play_settings(cfg: EnvConfig) -> dict[str, Any]:
    """``cfg`` as a dict without ``frontend_state``: what a play's records depend on, for the
    cache keys of PSO, headroom and evaluation jobs. The flag shapes only the observation a run
    is trained on, and a played run reads its own layout whatever the flag (:func:`actor_obs`,
    :func:`vo_rl.rl.rollout.play`), so results from before the flag existed stay valid."""
    out = config_to_dict(cfg)
    out.pop("frontend_state", None)
    return out


def observation_space(cfg: EnvConfig) -> spaces.Dict:
    """The Dict observation space of :class:`FrontendEnv`."""
    return spaces.Dict({
        "obs": spaces.Box(-np.inf, np.inf, (obs_dim(cfg),), np.float32),
        "priv": spaces.Box(-1.0, 1.0, (2 * cfg.fourier_bands,), np.float32),
    })


def _step_reward_fields() -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(StepReward))


_STEP_REWARD_FIELDS = _step_reward_fields()


def _tracked_count(result: Any) -> int:
    """Tracks that survived KLT and RANSAC in one update (carried from the previous frame)."""
    return int(result.n_tracked)


def frontend_state(result: Any, params: Any, load_scale: float, runtime_cfg: RuntimeModelConfig,
                   num_pts: int) -> np.ndarray:
    """(N_STATE,) float32 frontend-state entries of one update (module docstring, [135:139]).

    Args:
        result: the update (``UpdateResult``: ``n_klt``, ``n_ransac``, ``N_ransac``,
            ``n_detected``, ``n_features``, ``n_lost_klt``, ``n_lost_ransac``).
        params: the parameters it ran with (its KLT patch size enters the runtime model).
        load_scale: ``s beta0 K / B`` in 1/ms: the modelled runtime times this is the budget load.
        runtime_cfg: the runtime model.
        num_pts: the normaliser of the detected count.
    """
    tau_ms = runtime_model.step_runtime_ms(runtime_cfg, [result.n_klt], params.patch_size,
                                           [result.n_ransac], [result.N_ransac])
    handed = max(int(result.n_features), 1)
    return np.array([min(max(tau_ms * load_scale, 0.0), MAX_BUDGET_LOAD),
                     result.n_detected / float(num_pts),
                     result.n_lost_klt / handed,
                     result.n_lost_ransac / handed], np.float32)


class ObservationBuilder:
    """The actor's observation ``obs`` and the state it carries from one decision step to the next.

    The one place that lays out ``obs`` (module docstring: embedding, the two feature counts /
    ``num_pts``, the previous step's parameters as bin-centre actions, the two flags, then the
    frontend state). :class:`FrontendEnv` uses it in training and evaluation, and a deployment
    that runs the frontend itself (the VIO, :mod:`vo_rl.vio.policy`) uses the same object, so both
    build the observation with the same features and the same normalisation. It always builds
    all ``OBS_DIM_STATE`` entries; an env without ``frontend_state`` shows the actor the first
    ``OBS_DIM`` (:func:`actor_obs`).

    Args:
        num_pts: the normaliser of the feature counts (the training env's ``frontend.num_pts``).
        reward: the budget (``s``, ``budget_ms``) the budget load is relative to.
        runtime_cfg: the runtime model (its ``beta0`` too).
        updates_per_step: K, the updates one budget covers.
    """

    def __init__(self, num_pts: int, reward: RewardConfig = RewardConfig(),
                 runtime_cfg: RuntimeModelConfig = RuntimeModelConfig(), updates_per_step: int = 1) -> None:
        self.num_pts = int(num_pts)
        self.runtime_cfg = runtime_cfg
        self.load_scale = reward.s * runtime_cfg.beta0 * int(updates_per_step) / reward.budget_ms
        self.counts = np.zeros(N_COUNTS, np.float32)
        self.last_action = np.zeros(N_PARAMS, np.float32)
        self.state = np.zeros(N_STATE, np.float32)
        self.first = True

    @classmethod
    def for_env(cls, cfg: EnvConfig) -> "ObservationBuilder":
        """The builder of an env with settings ``cfg``."""
        return cls(cfg.frontend.num_pts, cfg.reward, cfg.runtime_model, cfg.updates_per_step)

    def reset(self) -> None:
        """After a reset: no previous step (counts, parameters and state 0, first-step flag 1)."""
        self.counts[:] = 0.0
        self.last_action[:] = 0.0
        self.state[:] = 0.0
        self.first = True

    def build(self, embedding: np.ndarray, new_sequence: bool) -> np.ndarray:
        """(OBS_DIM_STATE,) float32 for the frame about to be processed (its embedding and flag)."""
        obs = np.empty(OBS_DIM_STATE, np.float32)
        obs[SLICE_EMBED] = embedding
        obs[SLICE_COUNTS] = self.counts
        obs[SLICE_PARAMS] = self.last_action
        obs[INDEX_NEW_SEQUENCE] = float(new_sequence)
        obs[INDEX_FIRST_STEP] = float(self.first)
        obs[SLICE_STATE] = self.state
        return obs

    def end_step(self, last_result: Any, params: Any) -> None:
        """A decision step ended: ``last_result`` is its final frontend update, ``params`` what
        it applied."""
        self.counts[1] = self.counts[0]
        self.counts[0] = _tracked_count(last_result) / float(self.num_pts)
        self.last_action[:] = action_params.action_from_params(params)
        self.state[:] = frontend_state(last_result, params, self.load_scale, self.runtime_cfg, self.num_pts)
        self.first = False


class FrontendEnv(gym.Env):
    """Adaptive-frontend MDP over a split (see the module docstring for its semantics).

    Args:
        refs: the split's trajectories.
        cfg: env settings.
        seed: stream seed, an int or ints (``(seed, env_index)`` in training).
        encoder_dir: saved encoder directory (``vo-rl pretrain-encoder --out``); loaded only when
            a frame has no cached embedding.
        encoder_id: id of that encoder (selects the cache ``embed/<encoder_id>/<regime>``).
        embed: live embedding, (H, W) uint8 grey frame -> (128,) float, of a frame without a
            cached one; default: the encoder in ``encoder_dir``.
    """

    metadata = {"render_modes": []}

    def __init__(self, refs: Sequence[TrajRef], cfg: EnvConfig = EnvConfig(),
                 seed: int | Sequence[int] = 0, encoder_dir: str | None = None,
                 encoder_id: str | None = None,
                 embed: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        self.action_space = spaces.Box(-1.0, 1.0, (N_PARAMS,), np.float32)
        self.observation_space = observation_space(cfg)
        self._stream = RegimeStream(refs, cfg.loader, seed, with_flow=True, encoder_id=encoder_id)
        self._encoder_dir = encoder_dir
        self._encoder_id = encoder_id
        self._encoder = None
        self._embed = embed
        self._frontend = None
        self._frontend_key: tuple | None = None
        self._frame: LoaderFrame | None = None   # observed, not yet processed
        self._observation = ObservationBuilder.for_env(cfg)
        self._obs_dim = obs_dim(cfg)
        self._steps = 0
        self.live_embeddings = 0   # frames embedded live (no cache), for tests and logs

    # -- pieces ----------------------------------------------------------------------------------
    def _embedding(self, frame: LoaderFrame) -> np.ndarray:
        if frame.embedding is not None:
            return np.asarray(frame.embedding, dtype=np.float32)
        if self._embed is not None:
            self.live_embeddings += 1
            return np.asarray(self._embed(frame.gray), dtype=np.float32)
        if self._encoder is None:
            if self._encoder_dir is None:
                raise UserError(f"{frame.ref.name}: no cached embeddings for encoder "
                                f"{self._encoder_id!r} and no encoder directory to compute them; "
                                "expected `vo-rl embed` or an encoder path in the config")


            torch.set_num_threads(1)  # one env per core: no intra-op threads fighting each other
            self._encoder, _ = load_encoder(self._encoder_dir)

        self.live_embeddings += 1
        return embed_gray(self._encoder, frame.gray)[0]

    def _new_frontend(self, ref: TrajRef) -> None:
        key = (ref.K, ref.width, ref.height)
        if self._frontend is None or self._frontend_key != key:
            self._frontend = KLTFrontend(self.cfg.frontend, np.asarray(ref.K, dtype=np.float64))
            self._frontend_key = key
        self._frontend.reset()

    def _obs(self, frame: LoaderFrame) -> dict[str, np.ndarray]:
        obs = self._observation.build(self._embedding(frame), frame.new_sequence)[:self._obs_dim]
        return {"obs": obs, "priv": fourier_features(frame.split_index, self.cfg.fourier_bands)}

    # -- gym API ---------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._stream.reseed(seed)
            self._frame = None
        if self._frame is None:
            self._frame = self._stream.next()
        self._new_frontend(self._frame.ref)
        self._observation.reset()
        self._steps = 0
        return self._obs(self._frame), self._info(self._frame)

    def step(self, action: np.ndarray):
        params = action_params.params_from_action(np.asarray(action, dtype=np.float64))
        return self.step_params(params)

    def step_params(self, params: Any, *, records: bool = False,
                    observe: Callable[[LoaderFrame, Any, dict[str, Any]], None] | None = None):
        """One decision step at explicit frontend parameters; :meth:`step` maps its action to them.

        Evaluation steps through here so presets off the action grid (OpenVINS's 2.0 px RANSAC
        threshold) are applied exactly.

        Args:
            params: the ``FrontendParams`` for the K updates of this step.
            records: also put one :func:`vo_rl.scoring.record.frame_record` per update into
                ``info["records"]``, each tagged with ``trajectory, store, regime, rate_hz, s,
                step`` (this step's index since the reset) and ``split_index``.
            observe: called as ``observe(frame, update, record)`` for each update of the step (the
                track-overlay video of an evaluation).

        Returns:
            (obs, reward, terminated, truncated, info) as :meth:`step`.
        """
        if self._frame is None:
            raise RuntimeError("step() before reset()")
        frames = [self._frame]
        while len(frames) < self.cfg.updates_per_step and self._stream.frames_left > 0:
            frames.append(self._stream.next())
        results, flows, masks = [], [], []
        for f in frames:
            results.append(self._frontend.update(f.gray, params))
            if f.flow_px is None:  # first frame of a sequence: nothing tracked, no flow needed
                flows.append(np.zeros((f.ref.height, f.ref.width, 2), np.float32))
                masks.append(np.full((f.ref.height, f.ref.width), FlowMask.OUT_OF_VIEW, np.uint8))
            else:
                flows.append(f.flow_px)
                masks.append(f.flow_mask)
        r = step_reward(results, flows, masks, params.patch_size, self.cfg.reward, self.cfg.runtime_model)
        step_records = self._records(frames, results, params) if records or observe else None
        if observe is not None:
            for f, upd, rec in zip(frames, results, step_records):
                observe(f, upd, rec)
        if not records:
            step_records = None
        last = frames[-1]
        self._observation.end_step(results[-1], params)
        self._steps += 1
        end_of_trajectory = self._stream.frames_left == 0
        truncated = end_of_trajectory or (0 < self.cfg.max_episode_steps <= self._steps)
        if end_of_trajectory:
            self._frame = None          # the reset starts the next sequence
            obs_frame = last            # bootstrap observation: the last frame seen
        else:
            self._frame = self._stream.next()
            obs_frame = self._frame
        info = self._info(last)
        info.update({name: getattr(r, name) for name in _STEP_REWARD_FIELDS})
        info.update(fast_threshold=params.fast_threshold, patch_size=params.patch_size,
                    ransac_px=params.ransac_px, n_tracked=_tracked_count(results[-1]),
                    n_detected=int(results[-1].n_detected), n_features=int(results[-1].n_features),
                    n_lost_klt=int(results[-1].n_lost_klt),
                    n_lost_ransac=int(results[-1].n_lost_ransac), n_updates=len(results))
        if step_records is not None:
            info["records"] = step_records
        return self._obs(obs_frame), float(r.reward), False, bool(truncated), info

    def _records(self, frames: Sequence[LoaderFrame], results: Sequence[Any],
                 params: Any) -> list[dict[str, Any]]:
        """One tagged :func:`vo_rl.scoring.record.frame_record` per update of the current step."""
        out = []
        for f, upd in zip(frames, results):
            rec = frame_record(f.frame, upd, params, f.flow_px, f.flow_mask, f.gray.shape,
                               self.cfg.reward, self.cfg.runtime_model)
            rec.update(trajectory=f.ref.key, store=f.ref.store, regime=f.regime.value,
                       rate_hz=f.ref.rate_hz, s=self.cfg.reward.s, step=self._steps,
                       split_index=f.split_index)
            out.append(rec)
        return out

    @staticmethod
    def _info(frame: LoaderFrame) -> dict[str, Any]:
        return {"trajectory": frame.ref.key, "store": frame.ref.store, "frame": frame.frame,
                "split_index": frame.split_index, "regime": frame.regime.value,
                "rate_hz": frame.ref.rate_hz}

    def close(self) -> None:
        self._stream.close()
        super().close()
