"""SB3 actor-critic policy with a privileged critic (paper, "Realtime, RL-Based Parameter Tuning").

The environment's observation is a Dict ``{"obs": (D,) float32, "priv": (P,) float32}``
(see :mod:`vo_rl.rl.env`). The actor sees only ``obs``; the critic sees ``obs`` and ``priv`` (the frame
index as Fourier features), so it can tell easy frames from hard ones without the actor ever
depending on information it will not have at deployment.

SB3's PPO is used unmodified; the policy is extended only through the public hooks:
  * :class:`PrivilegedObsExtractor` (a ``BaseFeaturesExtractor``) concatenates ``[obs, priv]``;
    it has no parameters, and actor and critic each get their own instance
    (``share_features_extractor=False``);
  * :class:`PrivilegedCriticPolicy` overrides ``_build_mlp_extractor`` (the hook SB3's custom-policy
    docs use) with :class:`PrivilegedMlpExtractor`, whose policy MLP reads only the first D
    features and whose value MLP reads all D + P.
"""

from __future__ import annotations

from typing import Any

import torch
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

OBS_KEY = "obs"
PRIV_KEY = "priv"
ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}


def _dims(observation_space: spaces.Space) -> tuple[int, int]:
    if not (isinstance(observation_space, spaces.Dict)
            and set(observation_space.spaces) == {OBS_KEY, PRIV_KEY}):
        raise ValueError(f"expected Dict({OBS_KEY!r}, {PRIV_KEY!r}) observations, got {observation_space}")
    d_obs = int(observation_space[OBS_KEY].shape[0])
    d_priv = int(observation_space[PRIV_KEY].shape[0])
    return d_obs, d_priv


class PrivilegedObsExtractor(BaseFeaturesExtractor):
    """Dict obs -> (B, D + P) float32 ``[obs, priv]``; the first D columns are the actor's input."""

    def __init__(self, observation_space: spaces.Dict) -> None:
        d_obs, d_priv = _dims(observation_space)
        super().__init__(observation_space, features_dim=d_obs + d_priv)
        self.obs_dim = d_obs

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.cat([observations[OBS_KEY].float(), observations[PRIV_KEY].float()], dim=1)


def _mlp(d_in: int, sizes: list[int], activation: type[nn.Module]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for size in sizes:
        layers += [nn.Linear(d_in, size), activation()]
        d_in = size
    return nn.Sequential(*layers)


class PrivilegedMlpExtractor(nn.Module):
    """Actor MLP over features[:, :obs_dim]; critic MLP over all features.

    Attributes ``latent_dim_pi`` / ``latent_dim_vf`` and methods ``forward_actor`` /
    ``forward_critic`` are the interface SB3's ``ActorCriticPolicy`` expects of an mlp extractor.
    """

    def __init__(self, obs_dim: int, features_dim: int, pi: list[int], vf: list[int],
                 activation: type[nn.Module]) -> None:
        super().__init__()
        self.obs_dim = obs_dim
        self.policy_net = _mlp(obs_dim, list(pi), activation)
        self.value_net = _mlp(features_dim, list(vf), activation)
        self.latent_dim_pi = pi[-1] if pi else obs_dim
        self.latent_dim_vf = vf[-1] if vf else features_dim

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward_actor(features), self.forward_critic(features)

    def forward_actor(self, features: torch.Tensor) -> torch.Tensor:
        return self.policy_net(features[:, : self.obs_dim])

    def forward_critic(self, features: torch.Tensor) -> torch.Tensor:
        return self.value_net(features)


class PrivilegedCriticPolicy(ActorCriticPolicy):
    """``ActorCriticPolicy`` whose actor never sees ``obs["priv"]`` and whose critic does.

    Defaults: ``net_arch=dict(pi=[256, 256], vf=[256, 256])`` (paper, Table III),
    ``features_extractor_class=PrivilegedObsExtractor``, ``share_features_extractor=False``.
    Any other ActorCriticPolicy keyword passes through.
    """

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space, lr_schedule: Any,
                 net_arch: dict[str, list[int]] | None = None, **kwargs: Any) -> None:
        _dims(observation_space)
        kwargs.setdefault("features_extractor_class", PrivilegedObsExtractor)
        kwargs.setdefault("share_features_extractor", False)
        if net_arch is None:
            net_arch = dict(pi=[256, 256], vf=[256, 256])
        if not isinstance(net_arch, dict):
            raise ValueError(f"net_arch must be dict(pi=[...], vf=[...]), got {net_arch!r}")
        super().__init__(observation_space, action_space, lr_schedule, net_arch=net_arch, **kwargs)

    def _build_mlp_extractor(self) -> None:
        obs_dim, _ = _dims(self.observation_space)
        self.mlp_extractor = PrivilegedMlpExtractor(
            obs_dim, self.features_dim, self.net_arch.get("pi", []), self.net_arch.get("vf", []),
            self.activation_fn).to(self.device)


class DeterministicActor(nn.Module):
    """The deployable actor: ``obs`` (B, D) float32 -> mean action (B, 3) clipped to [-1, 1].

    Built from a trained policy (shares its modules); evaluation and export use it so they never
    touch the critic or the privileged input.
    """

    def __init__(self, policy: PrivilegedCriticPolicy) -> None:
        super().__init__()
        self.policy_net = policy.mlp_extractor.policy_net
        self.action_net = policy.action_net

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.clamp(self.action_net(self.policy_net(obs)), -1.0, 1.0)
