"""Export parity: ONNX (onnxruntime) and TorchScript equal the torch policy on fixture frames."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from vo_rl.encoder.model import ImageEncoder, embed_gray
from vo_rl.rl.export import (
    ActionToParams,
    DeployablePolicy,
    ObsLayout,
    export_policy,
    layout_from_env_json,
    load_torchscript,
    params_batch,
    run_onnx,
)
from vo_rl.rl.policy import DeterministicActor, PrivilegedCriticPolicy
from vo_rl.scoring.params import params_from_action

H = W = 64
STATE_DIM = 7  # a stand-in for the env's non-image entries


class DictEnv(gym.Env):
    """Minimal env with the policy's Dict observation: 128-d embedding + state, and a privileged part."""

    def __init__(self, offset: int):
        self.offset = offset
        self.observation_space = gym.spaces.Dict({
            "obs": gym.spaces.Box(-np.inf, np.inf, (128 + STATE_DIM,), np.float32),
            "priv": gym.spaces.Box(-1, 1, (4,), np.float32)})
        self.action_space = gym.spaces.Box(-1, 1, (3,), np.float32)

    def _obs(self):
        return {"obs": self.np_random.normal(size=128 + STATE_DIM).astype(np.float32),
                "priv": self.np_random.uniform(-1, 1, 4).astype(np.float32)}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self._obs(), {}

    def step(self, action):
        return self._obs(), float(-np.sum(action ** 2)), False, False, {}


def fixture_frames(n: int = 4) -> np.ndarray:
    """Textured grey frames (n, H, W) uint8: a shifted sinusoid pattern plus noise."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[:H, :W]
    frames = [np.clip(128 + 60 * np.sin(0.3 * (x + 3 * i)) * np.cos(0.2 * y) + rng.normal(0, 10, (H, W)),
                      0, 255).astype(np.uint8) for i in range(n)]
    return np.stack(frames)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from stable_baselines3 import PPO

    torch.manual_seed(0)
    offset = 3
    model = PPO(PrivilegedCriticPolicy, DictEnv(offset), n_steps=32, batch_size=16, n_epochs=1,
                seed=0, device="cpu", policy_kwargs=dict(net_arch=dict(pi=[32, 32], vf=[32, 32])))
    model.learn(64)
    encoder = ImageEncoder()
    # Non-trivial batch-norm statistics, as after pretraining.
    encoder.train()
    with torch.no_grad():
        encoder(torch.rand(8, 1, H, W))
    encoder.eval()
    layout = ObsLayout(obs_dim=128 + STATE_DIM, embed_offset=offset)
    return model, encoder, layout


def reference(model, encoder, layout, frame, state):
    """The policy as evaluation runs it: embed, assemble the env's observation, SB3 predict."""
    emb = embed_gray(encoder, frame)[0]
    e = layout.embed_offset
    obs = np.concatenate([state[:e], emb, state[e:]]).astype(np.float32)
    action, _ = model.predict({"obs": obs, "priv": np.zeros(4, np.float32)}, deterministic=True)
    return np.clip(action, -1, 1)


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_export_parity(trained, tmp_path, fmt):
    model, encoder, layout = trained
    actor = DeterministicActor(model.policy)
    deploy = DeployablePolicy(encoder, actor, layout, "uint8")
    paths = export_policy(deploy, layout, fmt, tmp_path, H, W)
    spec = json.loads(paths["spec"].read_text())
    assert [o["name"] for o in spec["outputs"]] == ["action", "fast_threshold", "patch_size", "ransac_px"]
    assert spec["inputs"][1]["shape"] == [1, STATE_DIM]
    rng = np.random.default_rng(1)
    frames = fixture_frames()
    if fmt == "torchscript":
        loaded = load_torchscript(paths["model"])
    actions = []
    for frame in frames:
        state = rng.normal(size=STATE_DIM).astype(np.float32)
        ref = reference(model, encoder, layout, frame, state)
        img = frame[None, None]
        if fmt == "onnx":
            action, fast, patch, ransac = run_onnx(paths["model"], img, state[None])
        else:
            with torch.no_grad():
                out = loaded(torch.from_numpy(img), torch.from_numpy(state[None]))
            action, fast, patch, ransac = (o.numpy() for o in out)
        np.testing.assert_allclose(action[0], ref, atol=1e-5)
        p = params_from_action(action[0].astype(np.float64))
        assert (int(fast[0]), int(patch[0]), float(ransac[0])) == (p.fast_threshold, p.patch_size, p.ransac_px)
        actions.append(action[0])
    # Different frames give different actions: the image really flows through the graph.
    assert np.ptp(np.stack(actions), axis=0).max() > 1e-4


def test_onnx_takes_other_image_sizes(trained, tmp_path):
    model, encoder, layout = trained
    deploy = DeployablePolicy(encoder, DeterministicActor(model.policy), layout, "float32")
    paths = export_policy(deploy, layout, "onnx", tmp_path, H, W, image_dtype="float32")
    img = np.random.default_rng(0).random((1, 1, 96, 80), dtype=np.float32)
    state = np.zeros((1, STATE_DIM), np.float32)
    out = run_onnx(paths["model"], img, state)
    with torch.no_grad():
        ref = deploy(torch.from_numpy(img), torch.from_numpy(state))
    np.testing.assert_allclose(out[0], ref[0].numpy(), atol=1e-5)


def test_action_to_params_matches_params_module_at_bin_edges():
    from vo_rl.scoring.params import GRID_SIZES

    rng = np.random.default_rng(0)
    # Random actions, exact bin edges of every grid, the box corners and values outside it.
    edges = [np.linspace(-1, 1, n + 1) for n in GRID_SIZES]
    cols = [np.concatenate([rng.uniform(-1.2, 1.2, 500), e, [-1, 1, -3, 3]]) for e in edges]
    m = max(len(c) for c in cols)
    acts = np.stack([np.resize(c, m) for c in cols], axis=1)
    fast, patch, ransac = ActionToParams()(torch.from_numpy(acts))
    got = np.stack([fast.numpy(), patch.numpy(), ransac.numpy()], axis=1)
    np.testing.assert_array_equal(got, params_batch(acts))


def _tiny_run(root, frontend_state: bool = False):
    """A tiny real run of `vo_rl.rl.train` on a fixture store in ``root``; returns (run, store)."""
    import yaml
    from conftest import make_fixture_store

    from vo_rl.encoder.model import save_encoder
    from vo_rl.rl.train import load_train_config, train

    store = make_fixture_store(root, trajectories=1, frames=8, size=H)
    torch.manual_seed(0)
    save_encoder(ImageEncoder(), root / "encoder")
    cfg = {"train": {"total_steps": 32, "n_envs": 1, "vec_env": "dummy", "device": "cpu",
                     "checkpoint_every": 32, "encoder": str(root / "encoder"),
                     "env": {"frontend_state": frontend_state},
                     "ppo": {"n_steps": 16, "batch_size": 8, "n_epochs": 1, "net_pi": [16],
                             "net_vf": [16]}}}
    (root / "train.yaml").write_text(yaml.safe_dump(cfg))
    out = root / "runs" / "tiny"
    train([store], load_train_config(root / "train.yaml"), out, progress=False)
    return out, store


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A tiny real run of `vo_rl.rl.train` on a fixture store (the paper's observation)."""
    return _tiny_run(tmp_path_factory.mktemp("export_run"))[0]


def test_frontend_state_run_records_plays_and_exports_its_layout(run_dir, tmp_path):
    """A run trained with env.frontend_state records the 139-entry layout, plays through
    `rollout.play` under a config without it (the env then builds the state for it), exports
    with the state entries named; a paper-layout run reads the first 135 entries of a longer
    observation and ignores the rest."""
    import subprocess
    import sys

    from vo_rl.rl import env as venv
    from vo_rl.rl.rollout import PolicyController, play
    from vo_rl.streams.splits import SplitConfig, resolve_split

    run, store = _tiny_run(tmp_path / "state", frontend_state=True)
    env_json = json.loads((run / "env.json").read_text())
    assert env_json["obs_dim"] == venv.OBS_DIM_STATE == 139
    assert env_json["obs_layout"]["frontend_state"] == [135, 139]
    names = layout_from_env_json(env_json).names
    assert names[135].startswith("prev_step_budget_load") and names[138].startswith("prev_step_ransac")
    ctrl = PolicyController(run)
    assert ctrl.obs_dim == 139
    seen = []

    class Spy:
        needs_obs, obs_dim = True, ctrl.obs_dim

        def __call__(self, obs):
            seen.append(obs["obs"].shape[-1])
            return ctrl(obs)

    refs = resolve_split([str(store)], SplitConfig(), "train")
    records = play(refs, venv.EnvConfig(), 0, Spy(), encoder_id=ctrl.encoder_id, embed=ctrl.embed)
    assert len(records) == sum(r.n_frames for r in refs) and set(seen) == {139}
    with pytest.raises(ValueError, match="expects 139"):
        ctrl({"obs": np.zeros(venv.OBS_DIM, np.float32)})
    proc = subprocess.run([sys.executable, "-m", "vo_rl.cli", "export", str(run), "--format", "onnx",
                           "--out", str(tmp_path / "onnx")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    spec = json.loads((tmp_path / "onnx" / "policy_spec.json").read_text())
    assert spec["inputs"][1]["shape"] == [1, 139 - 128]
    # the paper-layout run: extra entries after its 135 change nothing
    old = PolicyController(run_dir)
    assert old.obs_dim == venv.OBS_DIM
    obs = np.random.default_rng(0).uniform(-1, 1, venv.OBS_DIM_STATE).astype(np.float32)
    longer = obs.copy()
    longer[venv.SLICE_STATE] = 7.0
    assert old({"obs": obs[:venv.OBS_DIM]}) == old({"obs": longer})


def test_export_run_cli_matches_the_evaluated_policy(run_dir, tmp_path):
    """`vo-rl export` output equals what evaluation runs: actor(obs) with the env's layout."""
    import subprocess
    import sys

    from vo_rl.rl.env import OBS_DIM, SLICE_EMBED
    from vo_rl.rl.rollout import PolicyController

    for fmt in ("onnx", "torchscript"):
        proc = subprocess.run([sys.executable, "-m", "vo_rl.cli", "export", str(run_dir), "--format", fmt,
                               "--out", str(tmp_path / fmt)], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        assert "parameters equal" in proc.stdout
    spec = json.loads((tmp_path / "onnx" / "policy_spec.json").read_text())
    assert spec["parity"]["same_params"] and spec["parity"]["max_abs_action_diff"] < 1e-5
    assert spec["inputs"][1]["shape"] == [1, OBS_DIM - 128]
    assert spec["inputs"][1]["entries"][0].startswith("tracked_prev_step")
    ctrl = PolicyController(run_dir)
    ts = load_torchscript(tmp_path / "torchscript" / "policy.pt")
    rng = np.random.default_rng(3)
    for frame in fixture_frames(3):
        state = rng.uniform(-1, 1, OBS_DIM - 128).astype(np.float32)
        obs = np.empty(OBS_DIM, np.float32)
        obs[SLICE_EMBED] = ctrl.embed(frame)
        obs[SLICE_EMBED.stop:] = state
        expected = ctrl({"obs": obs})
        for got in (run_onnx(tmp_path / "onnx" / "policy.onnx", frame[None, None], state[None]),
                    [t.numpy() for t in ts(torch.from_numpy(frame[None, None]), torch.from_numpy(state[None]))]):
            assert (int(got[1][0]), int(got[2][0]), float(got[3][0])) == (
                expected.fast_threshold, expected.patch_size, expected.ransac_px)


def test_export_errors_are_user_errors(tmp_path):
    from vo_data.errors import UserError
    from vo_rl.rl.export import export_run

    with pytest.raises(UserError, match="no such run directory"):
        export_run(tmp_path / "missing", "onnx")
    with pytest.raises(UserError, match="--format"):
        export_run(tmp_path, "tflite")
    with pytest.raises(UserError, match="no trained model"):
        export_run(tmp_path, "onnx")


def test_a_run_with_another_observation_layout_is_refused(run_dir, tmp_path):
    """PolicyController (evaluation, and the VIO through it) refuses a run whose env.json records
    an observation length this version cannot build, or none, in one line naming the file."""
    import shutil

    from vo_data.errors import UserError
    from vo_rl.rl.rollout import PolicyController
    from vo_rl.vio.policy import PolicyInLoop

    for value in (200, None):
        run = tmp_path / f"run_{value}"
        shutil.copytree(run_dir, run)
        spec = json.loads((run / "env.json").read_text())
        spec.pop("obs_dim") if value is None else spec.update(obs_dim=value)
        (run / "env.json").write_text(json.dumps(spec))
        for make in (PolicyController, PolicyInLoop):
            with pytest.raises(UserError, match=r"env\.json: obs_dim .*expected 135 or 139"):
                make(run)
