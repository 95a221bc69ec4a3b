"""A tiny finished PPO run (``vo_rl.rl.train`` for a few dozen transitions, small nets) on a fixture store."""

from __future__ import annotations

from pathlib import Path

import yaml

#: Train split P000, test split P001; short regime holds so the schedule switches inside a trajectory.
TINY_TRAIN = {"total_steps": 64, "n_envs": 1, "vec_env": "dummy", "device": "cpu", "checkpoint_every": 32,
              "splits": {"train": ["*/P000"], "test": ["*/P001"]},
              "env": {"loader": {"schedule": {"min_hold": 3, "max_hold": 6}}},
              "ppo": {"n_steps": 32, "batch_size": 16, "n_epochs": 1, "net_pi": [16], "net_vf": [16]}}


def write_config(path: Path, encoder: str | Path, **sections) -> Path:
    """A train.yaml with the tiny ``train`` section (encoder set) and extra sections merged over it."""
    cfg = {"train": dict(TINY_TRAIN, encoder=str(encoder)), **sections}
    Path(path).write_text(yaml.safe_dump(cfg))
    return Path(path)


def train_run(stores, config: Path, out: Path, section: str = "train", seed: int = 0) -> Path:
    """Train one tiny run into ``out`` and return it."""
    from vo_rl.rl.train import load_train_config, train

    train(list(stores), load_train_config(config, section, {"seed": seed}), out, progress=False)
    return Path(out)
