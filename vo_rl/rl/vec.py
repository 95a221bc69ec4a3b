"""Several environments per worker process: one round trip per worker and step, not per env.

``GroupedSubprocVecEnv(env_fns, n_workers)`` splits ``env_fns`` into ``n_workers`` contiguous
groups (sizes differ by at most one) and runs each group in one spawned process as an SB3
``DummyVecEnv``; a vectorised step sends each worker its group's actions in one message and gets
back the stacked observations, rewards, dones, infos and reset infos in one reply. Everything an
env sees is what SB3's own ``SubprocVecEnv`` would give it (the worker is SB3's ``DummyVecEnv``,
so auto-reset, ``terminal_observation`` and ``TimeLimit.truncated`` are SB3's code), and env i
of the vector is env i of ``env_fns``: the same seeds, the same transitions.

Why (issue 13): with one process per env, every step costs the learner one pipe round trip per
env and one policy forward on as few observations as there are cores; with more envs than cores,
grouped, the forward runs on a batch of ``n_envs`` and the round trips stay at ``n_workers``,
while each core still steps its envs back to back. SB3 itself is unchanged: this is a
``VecEnv`` built from its public classes.

Only ``Box`` and ``Dict``-of-``Box`` observation spaces are stacked (what the training env uses).
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.common.vec_env.base_vec_env import (CloudpickleWrapper, VecEnv, VecEnvIndices,
                                                           VecEnvObs, VecEnvStepReturn)


def split_groups(n_envs: int, n_workers: int) -> list[range]:
    """Contiguous env index ranges, one per worker, sizes differing by at most one."""
    if not 1 <= n_workers <= n_envs:
        raise ValueError(f"n_workers = {n_workers}: expected 1 <= n_workers <= n_envs = {n_envs}")
    bounds = np.linspace(0, n_envs, n_workers + 1).round().astype(int)
    return [range(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]


def _worker(remote, parent_remote, fns_wrapper: CloudpickleWrapper) -> None:
    """One process: a DummyVecEnv over its group, driven by commands on ``remote``."""
    parent_remote.close()
    vec = DummyVecEnv(list(fns_wrapper.var))
    try:
        while True:
            try:
                cmd, data = remote.recv()
            except (EOFError, KeyboardInterrupt):
                break
            if cmd == "step":
                obs, rews, dones, infos = vec.step(data)
                remote.send((obs, rews, dones, infos, vec.reset_infos))
            elif cmd == "reset":
                seeds, options = data
                if seeds[0] is not None:
                    vec.seed(int(seeds[0]))  # env j gets seeds[0] + j == the vector's seed + index
                vec.set_options(list(options))
                obs = vec.reset()
                remote.send((obs, vec.reset_infos))
            elif cmd == "get_spaces":
                remote.send((vec.observation_space, vec.action_space))
            elif cmd == "env_method":
                name, args, kwargs, idx = data
                remote.send(vec.env_method(name, *args, indices=idx, **kwargs))
            elif cmd == "get_attr":
                remote.send(vec.get_attr(data[0], indices=data[1]))
            elif cmd == "has_attr":
                remote.send(vec.has_attr(data))
            elif cmd == "set_attr":
                remote.send(vec.set_attr(data[0], data[1], indices=data[2]))
            elif cmd == "is_wrapped":
                remote.send(vec.env_is_wrapped(data[0], indices=data[1]))
            elif cmd == "close":
                break
            else:
                raise NotImplementedError(f"`{cmd}` is not implemented in the worker")
    finally:
        vec.close()
        remote.close()


def _concat(parts: Sequence[VecEnvObs], space: spaces.Space) -> VecEnvObs:
    if isinstance(space, spaces.Dict):
        return {k: np.concatenate([p[k] for p in parts]) for k in space.spaces}
    if isinstance(space, spaces.Box):
        return np.concatenate(parts)
    raise TypeError(f"observation space {space} is not supported (Box or Dict of Box)")


class GroupedSubprocVecEnv(VecEnv):
    """``len(env_fns)`` envs in ``n_workers`` spawned processes; see the module docstring.

    Args:
        env_fns: env factories (picklable; ``spawn`` pickles them to the workers).
        n_workers: processes, 1 .. len(env_fns).
        start_method: multiprocessing start method (``spawn``: no state copied from the learner).
    """

    def __init__(self, env_fns: Sequence[Callable[[], gym.Env]], n_workers: int,
                 start_method: str = "spawn") -> None:
        self.groups = split_groups(len(env_fns), n_workers)
        self.waiting = False
        self.closed = False
        ctx = mp.get_context(start_method)
        self.remotes, work_remotes = zip(*[ctx.Pipe() for _ in self.groups])
        self.processes = []
        for work, remote, group in zip(work_remotes, self.remotes, self.groups):
            fns = CloudpickleWrapper([env_fns[i] for i in group])
            proc = ctx.Process(target=_worker, args=(work, remote, fns), daemon=True)
            proc.start()
            self.processes.append(proc)
            work.close()
        self.remotes[0].send(("get_spaces", None))
        observation_space, action_space = self.remotes[0].recv()
        super().__init__(len(env_fns), observation_space, action_space)

    # --------------------------------------------------------------- stepping
    def step_async(self, actions: np.ndarray) -> None:
        for remote, group in zip(self.remotes, self.groups):
            remote.send(("step", actions[group.start:group.stop]))
        self.waiting = True

    def step_wait(self) -> VecEnvStepReturn:
        results = [remote.recv() for remote in self.remotes]
        self.waiting = False
        obs, rews, dones, infos, reset_infos = zip(*results)
        self.reset_infos = [ri for part in reset_infos for ri in part]
        return (_concat(obs, self.observation_space), np.concatenate(rews), np.concatenate(dones),
                [info for part in infos for info in part])

    def reset(self) -> VecEnvObs:
        for remote, group in zip(self.remotes, self.groups):
            remote.send(("reset", ([self._seeds[i] for i in group], [self._options[i] for i in group])))
        results = [remote.recv() for remote in self.remotes]
        obs, reset_infos = zip(*results)
        self.reset_infos = [ri for part in reset_infos for ri in part]
        self._reset_seeds()
        self._reset_options()
        return _concat(obs, self.observation_space)

    def close(self) -> None:
        if self.closed:
            return
        if self.waiting:
            for remote in self.remotes:
                remote.recv()
        for remote in self.remotes:
            remote.send(("close", None))
        for proc in self.processes:
            proc.join()
        for remote in self.remotes:
            remote.close()
        self.closed = True

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None] * self.num_envs

    # --------------------------------------------------------------- per-env access
    def _route(self, indices: VecEnvIndices) -> list[tuple[int, list[int]]]:
        """(worker, local indices) for the requested env indices, in worker order."""
        wanted = self._get_indices(indices)
        out = []
        for w, group in enumerate(self.groups):
            local = [i - group.start for i in wanted if i in group]
            if local:
                out.append((w, local))
        return out

    def _ask(self, cmd: str, make_data: Callable[[list[int]], Any], indices: VecEnvIndices) -> list[Any]:
        route = self._route(indices)
        for w, local in route:
            self.remotes[w].send((cmd, make_data(local)))
        replies = {w: self.remotes[w].recv() for w, _ in route}
        # back in the order the indices were asked for
        by_env = {}
        for w, local in route:
            for j, value in zip(local, replies[w]):
                by_env[self.groups[w].start + j] = value
        return [by_env[i] for i in self._get_indices(indices)]

    def has_attr(self, attr_name: str) -> bool:
        for remote in self.remotes:
            remote.send(("has_attr", attr_name))
        return all([remote.recv() for remote in self.remotes])  # every reply read before all()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return self._ask("get_attr", lambda local: (attr_name, local), indices)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        route = self._route(indices)
        for w, local in route:
            self.remotes[w].send(("set_attr", (attr_name, value, local)))
        for w, _ in route:
            self.remotes[w].recv()

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None,
                   **method_kwargs) -> list[Any]:
        return self._ask("env_method", lambda local: (method_name, method_args, method_kwargs, local),
                         indices)

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return self._ask("is_wrapped", lambda local: (wrapper_class, local), indices)
