"""PSO on synthetic objectives with known optima, and the static presets."""

from __future__ import annotations

import fcntl
import os

import numpy as np
import pytest

from vo_data.errors import UserError
from vo_rl.baselines.presets import OPENVINS_DEFAULTS, static_params
from vo_rl.baselines.pso import PSOConfig, maximize_pso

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
    f.write_text("frontend:\n  min_px_dist: 15\nparams:\n  fast_threshold: 50\n")
    p = static_params(str(f))
    assert (p.fast_threshold, p.patch_size, p.ransac_px) == (50, 15, 2.0)   # unset knobs: OpenVINS's
    f.write_text("params:\n  fast_threshold: 25\n  patch_size: 11\n")
    assert static_params(str(f)).patch_size == 11
    f.write_text("fast_threshold: 50\n")                   # flat keys are not a preset
    with pytest.raises(UserError, match="no params: section"):
        static_params(str(f))
    f.write_text("params:\n  fast_threshold: 25\n  patch_szie: 11\n")
    with pytest.raises(UserError, match="patch_szie"):
        static_params(str(f))
    with pytest.raises(UserError, match="no such preset"):
        static_params("nonexistent")
    with pytest.raises(UserError, match="patch_size"):
        static_params("20,14,2.0")
    with pytest.raises(UserError, match="fast_threshold"):
        static_params("300,15,2.0")


def test_dataset_presets_from_configs():
    # OpenVINS dataset configs (fast thresholds): euroc 20, tum_vi 20, uzhfpv indoor 50, outdoor 25.
    for name, fast in (("euroc", 20), ("tum_vi", 20), ("uzhfpv_indoor", 50), ("uzhfpv_indoor_45", 50),
                       ("uzhfpv_outdoor", 25), ("uzhfpv_outdoor_45", 50)):
        p = static_params(name)
        assert (p.fast_threshold, p.patch_size, p.ransac_px) == (fast, 15, 2.0), name


def _fixture_pso(tmp_path, frames: int = 8):
    """A fixture store of two 64 px trajectories and a config whose training split is P000."""
    import yaml
    from conftest import make_fixture_store

    store = make_fixture_store(tmp_path / "data", trajectories=2, frames=frames, size=64)
    cfg = tmp_path / "train.yaml"
    cfg.write_text(yaml.safe_dump({"train": {
        "splits": {"train": ["*/P000"], "test": ["*/P001"]},
        "env": {"loader": {"schedule": {"min_hold": 3, "max_hold": 6}}}}}))
    return store, str(cfg)


def test_pso_on_fixture_data_improves_the_training_reward(tmp_path):
    """`vo-rl pso` end to end on a fixture store: the result beats its initial swarm."""
    import subprocess
    import sys

    from vo_rl.baselines.presets import load_pso_result
    from vo_rl.rl.rollout import StaticController, mean_reward, play
    from vo_rl.rl.train import load_train_config
    from vo_rl.streams.splits import resolve_split

    store, cfg = _fixture_pso(tmp_path, frames=12)
    out = tmp_path / "pso.yaml"
    proc = subprocess.run([sys.executable, "-m", "vo_rl.cli", "pso", "--data", store, "--config", cfg,
                           "--out", str(out), "--budget", "30", "--particles", "6", "--workers", "1",
                           "--seed", "0", "--s", "3", "--quiet"], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    res = load_pso_result(out)
    assert res["reward"] > res["initial_swarm"]["best_reward"]
    assert res["s"] == 3.0 and res["split"] == "train" and res["budget"] == 30 and res["seed"] == 0
    assert res["n_frames"] == 12 and res["trajectories"][0].endswith("Fixture/Data_easy/P000")
    # The recorded reward is the training split's mean reward of the recorded parameters.
    tc = load_train_config(cfg)
    env_cfg = tc.env.__class__(**{**tc.env.__dict__, "reward": tc.env.reward.__class__(s=3.0)})
    refs = resolve_split([store], tc.splits, "train")
    again = mean_reward(play(refs, env_cfg, 0, StaticController(res["frontend_params"])))
    assert again == pytest.approx(res["reward"], abs=1e-12)


def test_pso_replays_known_values_and_continues_a_smaller_budget():
    """Told the values of a 24-evaluation run, a 48-evaluation run computes only the new points and
    ends where a fresh 48-evaluation run ends (the swarm depends on the seed and the values only)."""
    key = lambda a: tuple(np.round(np.asarray(a) * 4).astype(int).tolist())  # noqa: E731
    journal: dict = {}
    small = maximize_pso(neg_sphere, PSOConfig(budget=24, particles=6, seed=5, workers=1), key=key,
                         evaluated=journal.update)
    calls = []

    def counted(a):
        calls.append(key(a))
        return neg_sphere(a)

    big = maximize_pso(counted, PSOConfig(budget=48, particles=6, seed=5, workers=1), key=key,
                       known=dict(journal), evaluated=journal.update)
    fresh = maximize_pso(neg_sphere, PSOConfig(budget=48, particles=6, seed=5, workers=1), key=key)
    np.testing.assert_array_equal(big.actions, fresh.actions)
    np.testing.assert_array_equal(big.actions[:24], small.actions)
    assert big.best_reward == fresh.best_reward
    assert calls and not set(calls) & {key(a) for a in small.actions}  # nothing computed twice
    assert len(calls) == fresh.n_unique - small.n_unique == len(journal) - small.n_unique


def test_a_stopped_pso_run_continues_from_its_journal(tmp_path, monkeypatch):
    """`vo-rl pso` stopped mid-run (the objective raises in the third generation) resumes from its
    journal: the rerun computes only what was not journaled and writes the same result as an
    uninterrupted run; a larger budget continues it; another request's journal is not used."""
    from vo_rl.baselines import pso as P

    store, cfg = _fixture_pso(tmp_path)
    real = P.TrainingReward.__call__
    calls = []

    def counted(self, action):
        calls.append(P.grid_key(action))
        if fail_after[0] is not None and len(calls) > fail_after[0]:
            raise KeyboardInterrupt
        return real(self, action)

    monkeypatch.setattr(P.TrainingReward, "__call__", counted)
    run = lambda out, budget, seed=0: P.optimise_static(  # noqa: E731
        [store], cfg, "train", "train", 3.0, PSOConfig(budget=budget, particles=4, seed=seed, workers=1),
        tmp_path / out, progress=False)
    fail_after = [None]
    fresh = run("fresh.yaml", 16)
    n_fresh = len(calls)
    calls.clear()
    fail_after[0] = 9  # some generations journaled, the one computing the 10th value interrupted
    with pytest.raises(KeyboardInterrupt):
        run("stopped.yaml", 16)
    assert not (tmp_path / "stopped.yaml").exists()  # no result that looks complete
    (journal,) = (tmp_path / "stopped.evaluations").glob("*.jsonl")
    journaled = len(journal.read_text().splitlines()) - 1
    assert 0 < journaled < n_fresh
    calls.clear()
    fail_after[0] = None
    resumed = run("stopped.yaml", 16)
    assert len(calls) == n_fresh - journaled
    for k in ("params", "action", "reward", "initial_swarm", "evaluations_unique"):
        assert resumed[k] == fresh[k], k
    assert resumed["evaluations_replayed"] == journaled
    # a larger budget pays only for the points the smaller run did not visit
    calls.clear()
    bigger = run("stopped.yaml", 24)
    assert bigger["budget"] == 24 and bigger["reward"] >= fresh["reward"]
    assert len(calls) == bigger["evaluations_unique"] - fresh["evaluations_unique"]
    assert resumed["journal"] == bigger["journal"] == str(journal)
    # another seed is another request: its own journal, nothing replayed, the first one kept
    calls.clear()
    other = run("stopped.yaml", 8, seed=1)
    assert other["evaluations_replayed"] == 0 and len(calls) == other["evaluations_unique"]
    assert other["journal"] != str(journal) and journal.is_file()


def test_a_second_pso_into_the_same_out_is_refused(tmp_path):
    from vo_data import lock
    from vo_rl.baselines import pso as P

    store, cfg = _fixture_pso(tmp_path)
    folder = tmp_path / "pso.evaluations"
    folder.mkdir()
    # another writer's lock: its own open file description (writer_lock is re-entrant within a
    # process, flock on a second open is not)
    fd = os.open(folder / lock.LOCK_NAME, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(lock.LockedError, match="pso.evaluations"):
            P.optimise_static([store], cfg, "train", "train", 3.0,
                              PSOConfig(budget=4, particles=2, seed=0, workers=1), tmp_path / "pso.yaml",
                              progress=False)
    finally:
        os.close(fd)
    assert not (tmp_path / "pso.yaml").exists()
