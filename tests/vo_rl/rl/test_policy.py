"""The privileged critic: the actor ignores obs["priv"], the critic uses it; PPO accepts the policy."""

import numpy as np
import pytest
import torch
from gymnasium import spaces

from vo_rl.rl.policy import DeterministicActor, PrivilegedCriticPolicy

D_OBS, D_PRIV = 135, 34


def _space() -> spaces.Dict:
    return spaces.Dict({
        "obs": spaces.Box(-np.inf, np.inf, (D_OBS,), np.float32),
        "priv": spaces.Box(-1.0, 1.0, (D_PRIV,), np.float32),
    })


def _policy(seed: int = 0) -> PrivilegedCriticPolicy:
    torch.manual_seed(seed)
    return PrivilegedCriticPolicy(_space(), spaces.Box(-1, 1, (3,), np.float32), lambda _: 1e-4)


def _batch(rng: np.random.Generator, n: int) -> dict[str, torch.Tensor]:
    return {"obs": torch.as_tensor(rng.normal(size=(n, D_OBS)), dtype=torch.float32),
            "priv": torch.as_tensor(rng.uniform(-1, 1, size=(n, D_PRIV)), dtype=torch.float32)}


def test_actor_ignores_privileged_input_and_critic_uses_it():
    policy = _policy()
    rng = np.random.default_rng(1)
    obs = _batch(rng, 16)
    other = dict(obs, priv=torch.as_tensor(rng.uniform(-1, 1, size=(16, D_PRIV)), dtype=torch.float32))
    with torch.no_grad():
        # SB3 distributions are reused objects: read mean/std out before the next call
        m1, s1 = _mean_std(policy, obs)
        m2, s2 = _mean_std(policy, other)
        assert torch.equal(m1, m2) and torch.equal(s1, s2)
        v1, v2 = policy.predict_values(obs), policy.predict_values(other)
        assert (v1 - v2).abs().min() > 0  # every row's value moved
        # and the actor does react to its own input
        m3, _ = _mean_std(policy, dict(obs, obs=obs["obs"] + 0.5))
        assert (m3 - m1).abs().min() > 0


def _mean_std(policy, obs):
    dist = policy.get_distribution(obs).distribution
    return dist.mean.clone(), dist.stddev.clone()


def test_gradient_of_actor_wrt_privileged_input_is_zero():
    policy = _policy()
    obs = _batch(np.random.default_rng(2), 4)
    obs["priv"].requires_grad_(True)
    policy.get_distribution(obs).distribution.mean.sum().backward()
    assert obs["priv"].grad is None or torch.count_nonzero(obs["priv"].grad) == 0
    obs["priv"].grad = None
    policy.predict_values(obs).sum().backward()
    assert torch.count_nonzero(obs["priv"].grad) > 0


def test_architecture_matches_table_iii():
    policy = _policy()
    pi = [m.out_features for m in policy.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)]
    vf = [m.out_features for m in policy.mlp_extractor.value_net if isinstance(m, torch.nn.Linear)]
    assert pi == [256, 256] and vf == [256, 256]
    assert policy.mlp_extractor.policy_net[0].in_features == D_OBS
    assert policy.mlp_extractor.value_net[0].in_features == D_OBS + D_PRIV
    assert policy.pi_features_extractor is not policy.vf_features_extractor


def test_deterministic_actor_equals_sb3_predict():
    policy = _policy()
    obs = _batch(np.random.default_rng(3), 8)
    actor = DeterministicActor(policy)
    with torch.no_grad():
        mine = actor(obs["obs"]).numpy()
    theirs, _ = policy.predict({k: v.numpy() for k, v in obs.items()}, deterministic=True)
    np.testing.assert_allclose(mine, theirs, rtol=0, atol=1e-6)


def test_rejects_flat_observations():
    with pytest.raises(ValueError):
        PrivilegedCriticPolicy(spaces.Box(-1, 1, (5,)), spaces.Box(-1, 1, (3,)), lambda _: 1e-4)


def test_init_action_starts_the_actor_at_the_static_setting_and_it_still_learns(tmp_path):
    """`ppo.init_action`: the untrained deterministic actor plays exactly the given static setting
    for any observation (checked through the action grid, whose bins are 0.0095 wide for FAST),
    for a preset, explicit values and a PSO result file; a gradient step then changes the actor."""
    import yaml

    from vo_data.errors import UserError
    from vo_rl.frontend.config import FrontendParams
    from vo_rl.rl.train import initial_action, start_policy_at
    from vo_rl.scoring.params import params_from_action

    pso = tmp_path / "pso.yaml"
    pso.write_text(yaml.safe_dump({"method": "PSO", "s": 3.0,
                                   "params": {"fast_threshold": 0, "patch_size": 15, "ransac_px": 3.0}}))
    cases = {"static:openvins": FrontendParams(20, 15, 2.008),  # OpenVINS's 2.0 px, snapped to the grid
             "static:150,41,0.0": FrontendParams(150, 41, 0.0), str(pso): FrontendParams(0, 15, 3.0)}
    rng = np.random.default_rng(3)
    for spec, want in cases.items():
        policy = _policy()
        start_policy_at(policy, initial_action(spec))
        actor = DeterministicActor(policy)
        obs = _batch(rng, 32)
        obs["obs"] *= 10.0  # far from anything the initialisation could have seen
        with torch.no_grad():
            actions = actor(obs["obs"]).numpy()
        got = {params_from_action(a) for a in actions}
        assert len(got) == 1
        (p,) = got
        assert (p.fast_threshold, p.patch_size) == (want.fast_threshold, want.patch_size)
        assert abs(p.ransac_px - want.ransac_px) < 1e-3, (spec, p)
    # the next update moves the actor: the weights get a gradient although they start at 0
    loss = policy.get_distribution(obs).distribution.mean.pow(2).sum()
    loss.backward()
    assert torch.count_nonzero(policy.action_net.weight.grad) > 0
    for bad in ("openvins", "static:nope", str(tmp_path / "missing.yaml")):
        with pytest.raises(UserError, match="init_action|no such preset|file not found"):
            initial_action(bad)
