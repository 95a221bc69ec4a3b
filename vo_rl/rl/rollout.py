"""The rollout: controllers that choose parameters at each decision step, and `play`, the env over a split once, recording every update."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from vo_data.errors import UserError
from vo_rl.encoder.model import EMBED_DIM, embed_gray, load_encoder
from vo_rl.rl.env import OBS_DIM, OBS_DIM_STATE, FrontendEnv, actor_obs
from vo_rl.rl.policy import DeterministicActor
from vo_rl.rl.train import load_run
from vo_rl.scoring.params import params_from_action


class StaticController:
    """The same parameters at every step."""

    needs_obs = False

    def __init__(self, params: Any) -> None:
        self.params = params

    def __call__(self, obs: dict[str, np.ndarray] | None) -> Any:
        return self.params


class PolicyController:
    """An RL run's deterministic actor over ``obs["obs"]``, mapped by :mod:`vo_rl.scoring.params`.

    ``obs_dim`` is the length of the observation the run was trained on (its ``env.json``); the
    actor reads that many entries of what it is given (:func:`vo_rl.rl.env.actor_obs`), so a run
    on the paper's observation plays in an env that also builds the frontend state.
    """

    needs_obs = True

    def __init__(self, run_dir: str | Path) -> None:
        model, env_json = load_run(run_dir, device="cpu")
        self.actor = DeterministicActor(model.policy).eval()
        self.encoder, self.encoder_id = load_encoder(Path(run_dir) / env_json.get("encoder_dir", "encoder"))
        self.env_json = env_json
        self.obs_dim = int(env_json.get("obs_dim", -1))
        if self.obs_dim not in (OBS_DIM, OBS_DIM_STATE):
            raise UserError(f"{Path(run_dir) / 'env.json'}: obs_dim {env_json.get('obs_dim')}; expected "
                            f"{OBS_DIM} or {OBS_DIM_STATE} (a run trained with another observation layout)")
        self._torch = torch

    def __call__(self, obs: dict[str, np.ndarray] | None) -> Any:
        x = actor_obs(obs["obs"], self.obs_dim)[None]  # a prefix of one observation: contiguous
        with self._torch.no_grad():
            a = self.actor(self._torch.from_numpy(x)).numpy()[0]
        return params_from_action(a.astype(np.float64))

    def embed(self, gray: np.ndarray) -> np.ndarray:
        return embed_gray(self.encoder, gray)[0]


def play(refs: Sequence[Any], env_cfg: Any, seed: int, controller: Any, *,
         encoder_id: str | None = None, embed: Callable[[np.ndarray], np.ndarray] | None = None,
         on_obs: Callable[[dict[str, np.ndarray]], None] | None = None,
         on_update: Callable[[Any, Any, dict[str, Any]], None] | None = None,
         progress: Callable[[int], None] | None = None) -> list[dict[str, Any]]:
    """Play every trajectory of ``refs`` once, in order, with one seeded regime schedule.

    Args:
        refs: trajectories (:class:`vo_rl.streams.splits.TrajRef`), played in this order.
        env_cfg: :class:`vo_rl.rl.env.EnvConfig` (K, reward s, frontend, runtime model, schedule).
        seed: regime-schedule seed (the stream is not shuffled).
        controller: called with the observation (or None when ``controller.needs_obs`` is
            False) at each decision step, returns ``FrontendParams``.
        encoder_id: read cached embeddings ``embed/<id>/<regime>`` where the store has them.
        embed: live embedding of a grey frame where there is no cache.
        on_obs: receives every observation (tests compare them with a bare env's).
        on_update: receives ``(LoaderFrame, UpdateResult, record)`` of every update (videos).
        progress: called with the number of updates done after each step.

    Returns:
        One record per frontend update (:func:`vo_rl.scoring.record.frame_record`) plus ``trajectory``,
        ``store``, ``regime``, ``rate_hz``, ``s``, ``step``, ``split_index``.
    """
    needs_obs = bool(getattr(controller, "needs_obs", True)) or on_obs is not None
    cfg = dataclasses.replace(env_cfg, max_episode_steps=0,
                              loader=dataclasses.replace(env_cfg.loader, shuffle=False))
    if getattr(controller, "obs_dim", OBS_DIM) > OBS_DIM and not cfg.frontend_state:
        cfg = dataclasses.replace(cfg, frontend_state=True)  # the run reads the frontend state too
    if embed is None:  # no live encoder: frames without a cached embedding show zeros
        embed = lambda gray: np.zeros(EMBED_DIM, np.float32)  # noqa: E731
    env = FrontendEnv(list(refs), cfg, seed, encoder_id=encoder_id if needs_obs else None,
                      embed=embed)
    records: list[dict[str, Any]] = []
    step = 0
    try:
        for _ in range(len(refs)):
            obs, _ = env.reset()          # the next trajectory, a fresh frontend
            truncated = False
            while not truncated:
                if on_obs is not None:
                    on_obs(obs)
                params = controller(obs if needs_obs else None)
                obs, _, _, truncated, info = env.step_params(params, records=True, observe=on_update)
                for rec in info["records"]:
                    rec["step"] = step    # numbered across the whole split
                    records.append(rec)
                step += 1
                if progress is not None:
                    progress(info["n_updates"])
    finally:
        env.close()
    return records


def mean_reward(records: Sequence[dict[str, Any]]) -> float:
    """Mean of the records' rewards (the PSO objective)."""
    return float(np.mean([r["reward"] for r in records]))
