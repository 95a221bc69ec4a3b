"""PSO on synthetic objectives with known optima, and the static presets."""

from __future__ import annotations

import numpy as np
import pytest

from vo_data.errors import UserError
from vo_rl.baselines import OPENVINS_DEFAULTS, PSOConfig, maximize_pso, static_params

OPTIMUM = np.array([0.3, -0.45, 0.6])


def neg_sphere(action: np.ndarray) -> float:
    """Maximum 0 at OPTIMUM."""
    return -float(np.sum((np.asarray(action) - OPTIMUM) ** 2))


def neg_rastrigin(action: np.ndarray) -> float:
    """Shifted Rastrigin (A = 10, scaled to [-1, 1]^3), global maximum 0 at OPTIMUM only."""
    z = 2.5 * (np.asarray(action) - OPTIMUM)
    return -float(10 * z.size + np.sum(z * z - 10 * np.cos(2 * np.pi * z)))


def test_pso_finds_quadratic_optimum_in_parallel():
    res = maximize_pso(neg_sphere, PSOConfig(budget=300, particles=12, seed=1, workers=2))
    assert np.abs(res.best_action - OPTIMUM).max() < 0.05
    assert res.best_reward > -1e-3
    assert res.best_reward > res.initial_best_reward
    assert res.rewards.shape == (300,) and res.actions.shape == (300, 3)
    assert np.all(np.abs(res.actions) <= 1.0)
    # The reported best really is the objective at the reported action.
    assert res.best_reward == pytest.approx(neg_sphere(res.best_action))


def test_pso_beats_random_search_on_rastrigin():
    # Rastrigin traps a gbest swarm in local optima now and then, so the property tested is the
    # one PSO is for: with the same budget it beats uniform random search, on every seed.
    for seed in range(5):
        res = maximize_pso(neg_rastrigin, PSOConfig(budget=300, particles=15, seed=seed, workers=1))
        rand = np.random.default_rng(seed).uniform(-1.0, 1.0, (300, 3))
        assert res.best_reward > max(neg_rastrigin(a) for a in rand)
        assert res.best_reward > res.initial_best_reward


def test_pso_same_seed_same_swarm_and_workers_do_not_matter():
    cfg = PSOConfig(budget=48, particles=8, seed=3, workers=1)
    a = maximize_pso(neg_sphere, cfg)
    b = maximize_pso(neg_sphere, PSOConfig(budget=48, particles=8, seed=3, workers=2))
    c = maximize_pso(neg_sphere, PSOConfig(budget=48, particles=8, seed=4, workers=1))
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.array_equal(a.actions, c.actions)


def test_pso_memoises_equal_keys():
    calls = []

    def counted(action):
        calls.append(1)
        return neg_sphere(np.round(action, 1))

    res = maximize_pso(counted, PSOConfig(budget=60, particles=6, seed=0, workers=1),
                       key=lambda a: tuple(np.round(a, 1)))
    assert len(calls) == res.n_unique <= 60
    assert res.n_unique < 60  # the swarm converges onto repeated 0.1-grid cells
    np.testing.assert_allclose(res.rewards, [neg_sphere(np.round(a, 1)) for a in res.actions])


def test_pso_config_is_validated():
    with pytest.raises(UserError, match="budget"):
        PSOConfig(budget=3, particles=8)
    with pytest.raises(UserError, match="particles"):
        PSOConfig(particles=1)


def test_static_presets(tmp_path):
    p = static_params("openvins")
    assert (p.fast_threshold, p.patch_size, p.ransac_px) == (20, 15, 2.0)
    assert OPENVINS_DEFAULTS == {"fast_threshold": 20, "patch_size": 15, "ransac_px": 2.0}
    p = static_params("30, 21, 1.5")
    assert (p.fast_threshold, p.patch_size, p.ransac_px) == (30, 21, 1.5)
    f = tmp_path / "mine.yaml"
    f.write_text("fast_threshold: 50\nmin_px_dist: 15\n")
    p = static_params(str(f))
    assert (p.fast_threshold, p.patch_size, p.ransac_px) == (50, 15, 2.0)
    f.write_text("frontend:\n  fast_threshold: 25\n  patch_size: 11\n")
    assert static_params(str(f)).patch_size == 11
    with pytest.raises(UserError, match="no such preset"):
        static_params("nonexistent")
    with pytest.raises(UserError, match="patch_size"):
        static_params("20,14,2.0")
    with pytest.raises(UserError, match="fast_threshold"):
        static_params("300,15,2.0")
