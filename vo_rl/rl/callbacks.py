"""SB3 callbacks of ``vo-rl train``: checkpoints, reward-term logging, a rich progress bar.

All three use only SB3's public ``BaseCallback`` hooks.
"""

from __future__ import annotations

import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback

from vo_data import atomic
from vo_data.progress import progress_bar

#: Step-info keys averaged per rollout into tensorboard (``reward/<key>``).
LOGGED_TERMS = ("reward", "r_track", "r_cov", "r_comp", "Q", "N_eff", "coverage", "tau_hat_ms",
                "over_budget", "n_tracked", "fast_threshold", "patch_size", "ransac_px")


class CheckpointOnRollout(BaseCallback):
    """Save ``ckpt_<num_timesteps>_steps.zip`` at the start of a rollout once ``every`` more
    transitions have passed since the last one (at rollout start the previous update is done, so a
    checkpoint never counts transitions it has not learned from).

    Writes through a temporary name, so a kill mid-save leaves no truncated checkpoint.
    """

    def __init__(self, directory: str | Path, every: int, keep: int = 0) -> None:
        super().__init__()
        self.directory = Path(directory)
        self.every = int(every)
        self.keep = int(keep)
        self._last = None

    def _on_training_start(self) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        self._last = self.num_timesteps

    def _on_rollout_start(self) -> None:
        if self.num_timesteps - self._last >= self.every:
            self.save()

    def save(self) -> Path:
        path = self.directory / f"ckpt_{self.num_timesteps}_steps.zip"
        with atomic.atomic_path(path) as tmp:
            self.model.save(str(tmp))
        self._last = self.num_timesteps
        if self.keep > 0:
            found = sorted(self.directory.glob("ckpt_*_steps.zip"),
                           key=lambda p: int(p.name.split("_")[1]))
            for old in found[:-self.keep]:
                old.unlink(missing_ok=True)
        return path

    def _on_step(self) -> bool:
        return True


class RewardTermsLogger(BaseCallback):
    """Mean of each :data:`LOGGED_TERMS` over a rollout, overall and per regime, to the SB3 logger."""

    def __init__(self) -> None:
        super().__init__()
        self._sums: dict[str, float] = defaultdict(float)
        self._counts: dict[str, int] = defaultdict(int)

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", ()):
            regime = info.get("regime")
            for key in LOGGED_TERMS:
                v = info.get(key)
                if v is None:
                    continue
                v = float(v)
                self._sums[key] += v
                self._counts[key] += 1
                if key == "reward" and regime is not None:
                    self._sums[f"reward_{regime}"] += v
                    self._counts[f"reward_{regime}"] += 1
        return True

    def _on_rollout_end(self) -> None:
        for key, total in self._sums.items():
            if self._counts[key]:
                self.logger.record(f"reward/{key}", total / self._counts[key])
        self._sums.clear()
        self._counts.clear()


class RichProgress(BaseCallback):
    """A rich progress bar over transitions (``num_timesteps`` of ``total``), with mean reward."""

    def __init__(self, total: int) -> None:
        super().__init__()
        self.total = int(total)
        self._progress = None
        self._task = None
        self._rewards: list[float] = []

    def _on_training_start(self) -> None:
        self._progress = progress_bar("train", unit="transitions",
                                      fields=("{task.fields[rate]} tr/s  reward {task.fields[reward]}",),
                                      transient=False)
        self._progress.start()
        self._task = self._progress.add_task("train", total=self.total, completed=self.num_timesteps,
                                             rate="-", reward="-")
        self._t0, self._steps0 = time.perf_counter(), self.num_timesteps

    def _on_step(self) -> bool:
        rewards = self.locals.get("rewards")
        if rewards is not None:
            self._rewards.append(float(np.mean(rewards)))
        return True

    def _on_rollout_end(self) -> None:
        elapsed = time.perf_counter() - self._t0
        speed = (self.num_timesteps - self._steps0) / elapsed if elapsed > 0 else None
        self._progress.update(self._task, completed=self.num_timesteps,
                              rate=f"{speed:.0f}" if speed else "-",
                              reward=f"{np.mean(self._rewards):.3f}" if self._rewards else "-")
        self._rewards.clear()

    def _on_training_end(self) -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=self.num_timesteps)
            self._progress.stop()


class TorchThreads(BaseCallback):
    """One torch thread while collecting rollouts (batch-of-n_envs forwards of tiny MLPs, next to
    the env workers), ``update_threads`` during the PPO update (0: torch's default)."""

    def __init__(self, update_threads: int) -> None:
        super().__init__()

        self.update_threads = int(update_threads) or torch.get_num_threads()

    def _on_rollout_start(self) -> None:
        torch.set_num_threads(1)

    def _on_rollout_end(self) -> None:
        torch.set_num_threads(self.update_threads)

    def _on_step(self) -> bool:
        return True
