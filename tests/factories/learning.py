"""One seed of the learning test (tests/vo_rl/rl/test_train.py): train a short PPO run, then score
it and uniformly random actions on the same seeded stream. A module of its own so a spawned
process pool can run the seeds side by side (each seed's result depends only on its seed)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np


def mean_rewards(policy, refs, env_cfg, enc_dir, enc_id, steps=400, seed=123):
    """Mean step reward of ``policy(obs, rng)`` over a fixed seeded stream, overall and per regime,
    and the mean patch size chosen per regime."""
    from vo_rl.rl.env import FrontendEnv

    env = FrontendEnv(refs, env_cfg, seed=0, encoder_dir=enc_dir, encoder_id=enc_id)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    rewards, per, patches = [], {}, {}
    for _ in range(steps):
        obs, r, _, trunc, info = env.step(policy(obs, rng))
        rewards.append(r)
        per.setdefault(info["regime"], []).append(r)
        patches.setdefault(info["regime"], []).append(info["patch_size"])
        if trunc:
            obs, _ = env.reset()
    return (float(np.mean(rewards)), {k: float(np.mean(v)) for k, v in per.items()},
            {k: float(np.mean(v)) for k, v in patches.items()})


def uniform(obs, rng):
    return rng.uniform(-1.0, 1.0, 3).astype(np.float32)


def train_and_score(store: str, encoder_dir: str, config: str, out: str, seed: int,
                    overrides: dict) -> dict:
    """Train seed ``seed`` with ``overrides`` over ``config``'s train section into ``out``; return the
    trained and random mean rewards (overall, per regime), the trained policy's patch sizes and the
    training time."""
    import torch

    from vo_rl.encoder.model import read_encoder_meta
    from vo_rl.rl.policy import DeterministicActor
    from vo_rl.rl.train import load_run, load_train_config, train
    from vo_rl.streams.splits import resolve_split

    torch.set_num_threads(1)
    enc_id = read_encoder_meta(encoder_dir)["encoder_id"]
    cfg = load_train_config(config, overrides=dict(overrides, seed=seed, encoder=encoder_dir))
    t0 = time.perf_counter()
    run = train([store], cfg, Path(out), progress=False)
    train_s = time.perf_counter() - t0
    model, _ = load_run(run)
    actor = DeterministicActor(model.policy)
    refs = resolve_split([store], cfg.splits, "train")

    def trained(obs, rng):
        with torch.no_grad():
            return actor(torch.as_tensor(obs["obs"])[None]).numpy()[0]

    mine, mine_per, patches = mean_rewards(trained, refs, cfg.env, encoder_dir, enc_id)
    rand, rand_per, _ = mean_rewards(uniform, refs, cfg.env, encoder_dir, enc_id)
    return {"mine": mine, "mine_per": mine_per, "rand": rand, "rand_per": rand_per, "patches": patches,
            "train_s": train_s}
