"""The frontend environment: gymnasium contract, observation layout, rewards equal to the bare
frontend + reward pipeline on the same frames, episode boundaries, K updates, embedding cache."""

from __future__ import annotations

import shutil
import warnings

import numpy as np
import pytest

from vo_data import store as vstore
from vo_rl.encoder.model import embed_gray, load_encoder
from vo_rl.frontend.config import FrontendConfig
from vo_rl.frontend.tracker import KLTFrontend
from vo_rl.rl.env import (
    INDEX_FIRST_STEP,
    INDEX_NEW_SEQUENCE,
    MAX_BUDGET_LOAD,
    OBS_DIM,
    OBS_DIM_STATE,
    SLICE_COUNTS,
    SLICE_EMBED,
    SLICE_PARAMS,
    SLICE_STATE,
    EnvConfig,
    FrontendEnv,
    actor_obs,
    fourier_features,
)
from vo_rl.scoring import params as P
from vo_rl.scoring.reward import RewardConfig, step_reward
from vo_rl.streams.splits import SplitConfig, resolve_split


def _env(store, encoder_dir, cfg=EnvConfig(), seed=0):
    from vo_rl.encoder.model import read_encoder_meta

    enc_id = read_encoder_meta(encoder_dir)["encoder_id"]
    refs = resolve_split([store], SplitConfig(), "train")
    return FrontendEnv(refs, cfg, seed=seed, encoder_dir=encoder_dir, encoder_id=enc_id), refs


def test_fourier_features():
    f = fourier_features(np.arange(2 ** 17))
    assert f.shape == (2 ** 17, 34) and f.dtype == np.float32
    np.testing.assert_allclose(fourier_features(0), [0.0] * 17 + [1.0] * 17)
    half = fourier_features(2 ** 16)            # v = 1/2: sin(pi/2) = 1, cos(pi/2) = 0 on band 0
    assert half[0] == pytest.approx(1.0) and half[17] == pytest.approx(0.0, abs=1e-7)
    # finest band has a period of 4 frames
    np.testing.assert_allclose(fourier_features(4)[16], 0.0, atol=1e-6)
    np.testing.assert_allclose(fourier_features(1)[16], 1.0, atol=1e-6)
    d = np.linalg.norm(np.diff(f.astype(np.float64), axis=0), axis=1)
    assert d.min() > 0.5  # neighbouring frames are far apart in code space


def test_check_env(fixture_store, encoder_dir):
    from gymnasium.utils.env_checker import check_env

    env, _ = _env(fixture_store, encoder_dir)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")
        warnings.filterwarnings("ignore", message=".*render.*")
        check_env(env, skip_render_check=True)


def test_observation_layout_and_flags(fixture_store, encoder_dir):
    env, refs = _env(fixture_store, encoder_dir)
    enc, _ = load_encoder(encoder_dir)
    obs, info = env.reset(seed=4)
    o = obs["obs"]
    assert o.shape == (OBS_DIM,) and obs["priv"].shape == (34,)
    assert o[INDEX_NEW_SEQUENCE] == 1 and o[INDEX_FIRST_STEP] == 1 and info["frame"] == 0
    assert np.all(o[SLICE_COUNTS] == 0) and np.all(o[SLICE_PARAMS] == 0)
    np.testing.assert_array_equal(obs["priv"], fourier_features(info["split_index"]))
    a1 = np.array([-0.9, 0.1, 0.3], np.float32)
    obs, r, term, trunc, info1 = env.step(a1)
    o = obs["obs"]
    assert not term and not trunc and info1["frame"] == 0
    assert o[INDEX_NEW_SEQUENCE] == 0 and o[INDEX_FIRST_STEP] == 0
    np.testing.assert_allclose(o[SLICE_PARAMS], P.action_from_params(P.params_from_action(a1)), rtol=1e-6)
    a2 = np.array([-0.7, 0.5, 0.0], np.float32)
    obs, r, term, trunc, info2 = env.step(a2)
    o = obs["obs"]
    n = FrontendConfig().num_pts
    assert o[SLICE_COUNTS][0] == pytest.approx(info2["n_tracked"] / n)
    assert o[SLICE_COUNTS][1] == pytest.approx(info1["n_tracked"] / n) and info2["n_tracked"] > 0
    assert info2["patch_size"] == P.params_from_action(a2).patch_size
    # the embedding is the encoder's output for the frame shown
    g = vstore.open_store(fixture_store)[info2["trajectory"]]
    f = info2["frame"] + 1
    from vo_data.regimes import Regime

    shown = np.asarray(g[Regime(env._frame.regime).array_path][f])
    np.testing.assert_array_equal(o[SLICE_EMBED], embed_gray(enc, shown)[0])


def test_frontend_state_entries(fixture_store, encoder_dir):
    """frontend_state appends the previous step's budget load and loss shares after the paper's
    135 entries, which stay exactly those of an env without it (same seed, same actions)."""
    reward = RewardConfig(s=3.0, budget_ms=4.0)   # a tight budget: loads above 1 and clipped ones
    plain, _ = _env(fixture_store, encoder_dir, EnvConfig(reward=reward), seed=3)
    state, _ = _env(fixture_store, encoder_dir, EnvConfig(reward=reward, frontend_state=True), seed=3)
    assert state.observation_space["obs"].shape == (OBS_DIM_STATE,)
    o_plain, _ = plain.reset(seed=3)
    o_state, _ = state.reset(seed=3)
    assert o_state["obs"].shape == (OBS_DIM_STATE,) and np.all(o_state["obs"][SLICE_STATE] == 0)
    rng = np.random.default_rng(1)
    n, beta0 = FrontendConfig().num_pts, 10.0
    over = clipped = 0
    for step in range(50):
        np.testing.assert_array_equal(o_state["obs"][:OBS_DIM], o_plain["obs"])
        a = rng.uniform(-1, 1, 3).astype(np.float32)
        o_plain, r1, _, trunc, _ = plain.step(a)
        o_state, r2, _, trunc2, info = state.step(a)
        assert r1 == r2 and trunc == trunc2
        got = o_state["obs"][SLICE_STATE]
        load = 3.0 * beta0 * info["tau_hat_ms"] / 4.0          # K = 1: the step is its one update
        assert got[0] == pytest.approx(min(load, MAX_BUDGET_LOAD), rel=1e-5), step
        if info["D_s"] > 0 and load < MAX_BUDGET_LOAD:           # the reward's overrun is load - 1
            assert got[0] - 1.0 == pytest.approx(info["D_s"], rel=1e-4, abs=1e-6)
            over += 1
        clipped += load > MAX_BUDGET_LOAD
        handed = max(info["n_features"], 1)
        np.testing.assert_allclose(got[1:], [info["n_detected"] / n, info["n_lost_klt"] / handed,
                                             info["n_lost_ransac"] / handed], rtol=1e-6)
        if trunc:
            o_plain, _ = plain.reset()
            o_state, _ = state.reset()
            assert np.all(o_state["obs"][SLICE_STATE] == 0)
    assert over > 0 and clipped > 0
    with pytest.raises(ValueError, match="expects 139"):
        actor_obs(o_plain["obs"], OBS_DIM_STATE)
    np.testing.assert_array_equal(actor_obs(o_state["obs"], OBS_DIM), o_state["obs"][:OBS_DIM])


def test_rewards_equal_the_bare_frontend_pipeline(fixture_store, encoder_dir):
    env, refs = _env(fixture_store, encoder_dir, seed=9)
    rng = np.random.default_rng(0)
    _, info = env.reset(seed=9)
    root = vstore.open_store(fixture_store)
    fe = None
    for step in range(60):
        a = rng.uniform(-1, 0.2, 3).astype(np.float32)
        key, frame, regime = info["trajectory"], info["frame"], info["regime"]
        g = root[key]
        if frame == 0:
            ref = next(r for r in refs if r.key == key)
            fe = KLTFrontend(FrontendConfig(), np.asarray(ref.K))
        params = P.params_from_action(a)
        res = fe.update(np.asarray(g[f"images/{regime}"][frame]), params)
        if frame == 0:
            h, w = np.asarray(g["images/nominal"][0]).shape
            flow, mask = np.zeros((h, w, 2), np.float32), np.full((h, w), 100, np.uint8)
        else:
            flow, mask = np.asarray(g["flow_px"][frame - 1]), np.asarray(g["flow_mask"][frame - 1])
        expect = step_reward([res], [flow], [mask], params.patch_size).reward
        _, r, _, trunc, step_info = env.step(a)
        assert r == pytest.approx(expect, abs=1e-12), step
        info = step_info
        if trunc:
            _, info = env.reset()
        else:
            info = {**step_info, "frame": step_info["frame"] + 1, "regime": env._frame.regime.value}


def test_episode_ends_at_trajectory_end_and_regime_switches_keep_the_frontend(fixture_store, encoder_dir,
                                                                             monkeypatch):
    resets = []
    real_reset = KLTFrontend.reset
    monkeypatch.setattr(KLTFrontend, "reset", lambda self: (resets.append(1), real_reset(self))[1])
    env, refs = _env(fixture_store, encoder_dir, seed=1)
    env.reset(seed=1)
    resets.clear()
    lengths, steps, regimes_seen, switches = [], 0, set(), 0
    last_regime = None
    for _ in range(2 * sum(r.n_frames for r in refs)):
        _, _, term, trunc, info = env.step(np.array([-0.8, 0.0, 0.0], np.float32))
        steps += 1
        regimes_seen.add(info["regime"])
        if last_regime is not None and info["regime"] != last_regime and info["frame"] > 0:
            switches += 1
            assert info["n_tracked"] > 0        # tracks survive a switch
        last_regime = info["regime"]
        assert not term
        if trunc:
            assert info["frame"] == refs[0].n_frames - 1
            lengths.append(steps)
            steps, last_regime = 0, None
            env.reset()
    assert lengths == [40, 40, 40, 40][:len(lengths)] and len(lengths) >= 3
    assert switches >= 2 and len(regimes_seen) >= 2
    assert len(resets) == len(lengths)          # one per new episode, none at regime switches


def test_k_updates_per_step_and_max_episode_steps(fixture_store, encoder_dir):
    env, _ = _env(fixture_store, encoder_dir, EnvConfig(updates_per_step=3, max_episode_steps=5))
    _, info = env.reset(seed=2)
    frames = []
    for i in range(5):
        _, _, _, trunc, info = env.step(np.array([-0.8, 0.0, 0.0], np.float32))
        frames.append(info["frame"])
        assert info["n_updates"] == 3 and trunc == (i == 4)
    assert frames == [2, 5, 8, 11, 14]
    obs, info = env.reset()                   # carries on in the same trajectory, frontend fresh
    assert info["frame"] == 15 and obs["obs"][INDEX_FIRST_STEP] == 1 and obs["obs"][INDEX_NEW_SEQUENCE] == 0


def test_cached_embeddings_equal_live_ones(fixture_store, encoder_dir, tmp_path):
    from vo_rl.encoder.embed import embed_store

    store = str(tmp_path / "copy.zarr")
    shutil.copytree(fixture_store, store)
    live_env, _ = _env(store, encoder_dir, seed=5)
    embed_store(store, encoder_dir, show_progress=False)
    cached_env, _ = _env(store, encoder_dir, seed=5)
    o1, _ = live_env.reset(seed=5)
    o2, _ = cached_env.reset(seed=5)
    for _ in range(50):
        np.testing.assert_array_equal(o1["obs"], o2["obs"])
        a = np.array([-0.8, 0.2, 0.1], np.float32)
        o1, r1, _, t1, _ = live_env.step(a)
        o2, r2, _, t2, _ = cached_env.step(a)
        assert r1 == r2 and t1 == t2
        if t1:
            o1, _ = live_env.reset()
            o2, _ = cached_env.reset()
    assert live_env.live_embeddings >= 50 and cached_env.live_embeddings == 0


def test_same_seed_same_trajectory_of_rewards(fixture_store, encoder_dir):
    def run(seed):
        env, _ = _env(fixture_store, encoder_dir, seed=seed)
        env.reset(seed=seed)
        rng = np.random.default_rng(1)
        return [env.step(rng.uniform(-1, 0, 3).astype(np.float32))[1] for _ in range(30)]
    assert run(3) == run(3)


def test_registered_env_passes_the_checker_and_steps_like_the_class(fixture_store, encoder_dir):
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    import vo_rl  # noqa: F401  (registers the id)
    from vo_rl.rl.registration import ENV_ID

    assert ENV_ID in gym.registry
    env = gym.make(ENV_ID, stores=[fixture_store], encoder_dir=encoder_dir, config={"updates_per_step": 2})
    assert env.unwrapped.cfg.updates_per_step == 2
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")
        warnings.filterwarnings("ignore", message=".*render.*")
        check_env(env.unwrapped, skip_render_check=True)
    direct, _ = _env(fixture_store, encoder_dir, EnvConfig(updates_per_step=2), seed=3)
    made = gym.make(ENV_ID, stores=fixture_store, encoder_dir=encoder_dir, config={"updates_per_step": 2},
                    seed=3)
    for e in (direct, made):
        e.reset(seed=3)
    actions = np.random.default_rng(0).uniform(-1, 1, (5, 3)).astype(np.float32)
    for a in actions:  # same stream, same rewards: the id builds the same env
        r1 = direct.step(a)[1]
        r2 = made.step(a)[1]
        assert r1 == r2
    from vo_data.errors import UserError

    with pytest.raises(UserError, match="no encoder_dir"):
        gym.make(ENV_ID, stores=[fixture_store])
    with pytest.raises(UserError, match="updates_per_step"):
        gym.make(ENV_ID, stores=[fixture_store], encoder_dir=encoder_dir, config={"updates_per_step": 0})


def test_play_settings_leave_out_only_the_observation_flag():
    """PSO, headroom and evaluation cache keys ignore frontend_state (it shapes only what a run
    is trained on) and see every other setting."""
    from vo_rl.rl.env import play_settings

    base = play_settings(EnvConfig())
    assert "frontend_state" not in base
    assert play_settings(EnvConfig(frontend_state=True)) == base
    assert play_settings(EnvConfig(reward=RewardConfig(s=3.0))) != base
    assert play_settings(EnvConfig(updates_per_step=4)) != base
