"""``gymnasium.make("VoAdapt/Frontend-v0", stores=[...])``: the registered entry point.

``import vo_rl`` registers :data:`ENV_ID` in gymnasium's registry with this module's
:func:`make_frontend_env` as entry point (a string: nothing heavy is imported until an env is
made), so rl-zoo-style scripts and other RL libraries build the env by id::

    import gymnasium as gym
    import vo_rl  # noqa: F401  (registers VoAdapt/Frontend-v0)

    env = gym.make("VoAdapt/Frontend-v0", stores=["data/demo/store_10hz.zarr"], encoder_dir="runs/encoder")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

ENV_ID = "VoAdapt/Frontend-v0"


def make_frontend_env(stores: Sequence[str] | str, *, split: str = "train", train: Sequence[str] = (),
                      test: Sequence[str] = (), config: Any = None, seed: int | Sequence[int] = 0,
                      encoder_dir: str | None = None, encoder_id: str | None = None):
    """A :class:`vo_rl.rl.env.FrontendEnv` over the trajectories of ``stores``.

    Args:
        stores: store paths/URLs (one string or several).
        split: ``train`` or ``test``: which split's trajectories the env streams.
        train, test: trajectory keys or patterns of the splits (:class:`SplitConfig`; default:
            every complete trajectory is in train).
        config: an :class:`EnvConfig`, or a mapping of its fields (as in the ``env:`` section of
            ``configs/train.yaml``), or None for the defaults.
        seed: stream seed.
        encoder_dir: saved encoder (``vo-rl pretrain-encoder --out``) for frames without cached
            embeddings; its id selects the cache unless ``encoder_id`` is given.
        encoder_id: id of the cached embeddings (``vo-rl embed``) to use.
    Raises:
        UserError: no store, a bad config value, a pattern matching nothing, no encoder given.
    """
    from vo_data.config import load_config
    from vo_data.errors import UserError
    from vo_rl.rl.env import EnvConfig, FrontendEnv
    from vo_rl.streams.splits import SplitConfig, resolve_split

    if isinstance(stores, str):
        stores = [stores]
    if isinstance(config, EnvConfig):
        cfg = config
    elif config is None or isinstance(config, Mapping):
        cfg = load_config(EnvConfig, config, f"gymnasium.make({ENV_ID!r}, config=...)")
    else:
        raise UserError(f"config = {type(config).__name__}: expected an EnvConfig, a mapping of its "
                        "fields, or None")
    if encoder_dir is None and encoder_id is None:
        raise UserError(f"gymnasium.make({ENV_ID!r}): no encoder_dir and no encoder_id; expected the "
                        "directory of `vo-rl pretrain-encoder --out` (or the id of cached embeddings)")
    if encoder_id is None:
        from vo_rl.encoder.model import read_encoder_meta

        encoder_id = read_encoder_meta(encoder_dir)["encoder_id"]
    refs = resolve_split(list(stores), SplitConfig(train=tuple(train), test=tuple(test)), split)
    return FrontendEnv(refs, cfg, seed=seed, encoder_dir=encoder_dir, encoder_id=encoder_id)


def register() -> None:
    """Register :data:`ENV_ID` with gymnasium (once; importing ``vo_rl`` calls this)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=f"{__name__}:make_frontend_env",
                           disable_env_checker=False)
