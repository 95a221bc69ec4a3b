"""GroupedSubprocVecEnv against SB3's DummyVecEnv over the same envs: the same vector, step by step."""

from __future__ import annotations

from functools import partial

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv

from vo_rl.rl.vec import GroupedSubprocVecEnv, split_groups


class _CountingEnv(gym.Env):
    """Deterministic given (index, seed): Dict obs, episodes of random length, both end kinds."""

    def __init__(self, index: int) -> None:
        self.index = index
        self.observation_space = spaces.Dict({"obs": spaces.Box(-np.inf, np.inf, (3,), np.float32),
                                              "priv": spaces.Box(-1, 1, (2,), np.float32)})
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self.tag = f"env{index}"
        self._t = 0
        self._len = 5

    def _obs(self):
        return {"obs": np.array([self.index, self._t, self.np_random.random()], np.float32),
                "priv": np.array([self._t % 2, -1], np.float32)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        self._len = int(self.np_random.integers(2, 7)) + (options or {}).get("extra", 0)
        return self._obs(), {"reset_of": self.index}

    def step(self, action):
        self._t += 1
        reward = float(np.sum(action) * (self.index + 1) + self._t)
        terminated = self._t == self._len and self.index % 2 == 0
        truncated = self._t == self._len and self.index % 2 == 1
        return self._obs(), reward, terminated, truncated, {"t": self._t, "index": self.index}

    def scaled(self, k: float) -> float:
        return k * (self.index + 1)


def _fns(n: int) -> list:
    return [partial(_CountingEnv, i) for i in range(n)]


def _assert_obs_equal(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_split_groups_cover_every_env_once():
    for n, w in ((7, 3), (8, 2), (5, 5), (256, 16), (3, 1)):
        groups = split_groups(n, w)
        assert len(groups) == w
        assert [i for g in groups for i in g] == list(range(n))
        assert max(map(len, groups)) - min(map(len, groups)) <= 1
    with pytest.raises(ValueError):
        split_groups(3, 4)


@pytest.mark.parametrize("n_envs, n_workers", [(5, 2), (3, 3)])
def test_same_vector_as_dummy(n_envs, n_workers):
    ref = DummyVecEnv(_fns(n_envs))
    vec = GroupedSubprocVecEnv(_fns(n_envs), n_workers)
    try:
        assert vec.num_envs == n_envs and vec.observation_space == ref.observation_space
        for v in (ref, vec):
            v.seed(11)
            v.set_options([{"extra": i % 2} for i in range(n_envs)])
        _assert_obs_equal(vec.reset(), ref.reset())
        assert vec.reset_infos == ref.reset_infos
        rng = np.random.default_rng(0)
        ends = 0
        for _ in range(25):
            actions = rng.uniform(-1, 1, (n_envs, 2)).astype(np.float32)
            o1, r1, d1, i1 = vec.step(actions)
            o2, r2, d2, i2 = ref.step(actions)
            _assert_obs_equal(o1, o2)
            np.testing.assert_array_equal(r1, r2)
            np.testing.assert_array_equal(d1, d2)
            assert len(i1) == n_envs
            for a, b in zip(i1, i2):
                assert a.keys() == b.keys()
                assert a["TimeLimit.truncated"] == b["TimeLimit.truncated"]
                if "terminal_observation" in b:
                    _assert_obs_equal(a.pop("terminal_observation"), b.pop("terminal_observation"))
                assert a == b
            assert vec.reset_infos == ref.reset_infos
            ends += int(d2.sum())
        assert ends > n_envs  # auto-resets (both kinds of episode end) were exercised
        idx = [n_envs - 1, 0]
        assert vec.get_attr("tag", idx) == ref.get_attr("tag", idx) == [f"env{n_envs - 1}", "env0"]
        assert vec.env_method("scaled", 2.0) == ref.env_method("scaled", 2.0)
        assert vec.env_method("scaled", k=3.0, indices=idx) == [3.0 * n_envs, 3.0]
        vec.set_attr("tag", "x", indices=[1 % n_envs])
        assert vec.get_attr("tag")[1 % n_envs] == "x"
        assert vec.has_attr("scaled") and not vec.has_attr("nope")
        assert vec.env_is_wrapped(gym.Wrapper) == [False] * n_envs
    finally:
        vec.close()
        ref.close()
    assert all(not p.is_alive() for p in vec.processes)
