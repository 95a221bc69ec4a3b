"""An RL run inside the VIO loop (vo_rl.vio.policy.PolicyInLoop): its observations are the
training env's, one action holds for four frontend updates, and `vo-rl vio` / `evaluate-vio`
give it a row next to the static ones.

The run is a tiny real `vo-rl train` run (64 PPO transitions, ``rl_runs`` in tests/conftest.py).
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import EUROC_KEY

K_UPDATES = 4


def _encoder_by_hand(state: dict, gray: np.ndarray) -> np.ndarray:
    """The encoder's forward written out with torch.nn.functional from its saved weights:
    3 x (conv stride 4, padding k // 2, no bias -> batch-norm with running statistics -> ReLU),
    then [spatial mean, spatial max] of the last map, on the grey image / 255."""
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(gray.astype(np.float32) / np.float32(255.0))[None, None]
    for i in (0, 3, 6):
        w = state[f"features.{i}.weight"]
        x = F.conv2d(x, w, stride=4, padding=w.shape[-1] // 2)
        bn = {k: state[f"features.{i + 1}.{k}"] for k in ("weight", "bias", "running_mean", "running_var")}
        x = (x - bn["running_mean"][:, None, None]) / torch.sqrt(bn["running_var"][:, None, None] + 1e-5)
        x = torch.relu(x * bn["weight"][:, None, None] + bn["bias"][:, None, None])
    return torch.cat([x.mean(dim=(2, 3)), x.amax(dim=(2, 3))], 1)[0].numpy()


def _bin_centre(params) -> np.ndarray:
    """The paper's Table I grids (FAST 0..209, patch 3..41 odd, RANSAC 3 (i/99)^2) and the bin
    centre (i + 0.5) / n * 2 - 1 of each value's index."""
    i_fast = params.fast_threshold
    i_patch = (params.patch_size - 3) // 2
    i_ransac = round(99 * np.sqrt(params.ransac_px / 3.0))
    assert 3 * (i_ransac / 99) ** 2 == pytest.approx(params.ransac_px)
    return np.array([(i + 0.5) / n * 2 - 1 for i, n in ((i_fast, 210), (i_patch, 20), (i_ransac, 100))])


@pytest.fixture(scope="module")
def state_run(rl_runs):
    """The tiny run of ``rl_runs`` trained again with ``env.frontend_state`` (obs 139)."""
    import yaml

    from vo_rl.rl.train import load_train_config, train

    root = Path(rl_runs["root"])
    cfg = yaml.safe_load((root / "train.yaml").read_text())
    cfg["train"]["env"] = {"frontend_state": True, "reward": {"s": 3.0, "budget_ms": 40.0}}
    (root / "train_state.yaml").write_text(yaml.safe_dump(cfg))
    run = root / "runs" / "rl_state"
    if not (run / "model.zip").is_file():
        train([rl_runs["store"]], load_train_config(root / "train_state.yaml"), run, progress=False)
    return str(run)


def _budget_load_by_hand(update, patch: int, s: float, budget_ms: float, k: int) -> float:
    """Table II written out (tau_c + nu1 n_klt + nu2 w^2 + nu3 n_klt w^2 + nu4 n_ransac + nu5
    N_ransac + nu6 n_ransac N_ransac, in us), times s beta0 K / B, clipped to 4."""
    nk, w2, nr, Nr = update.n_klt, patch * patch, update.n_ransac, update.N_ransac
    tau_us = 187.9201 + 0.0731 * nk + 0.0166 * w2 + 0.0010 * nk * w2 + 2.4456 * nr + 0.1042 * Nr + 0.0050 * nr * Nr
    return min(s * 10.0 * tau_us * 1e-3 * k / budget_ms, 4.0)


@pytest.mark.parametrize("layout", ["paper", "frontend_state"])
def test_vio_observation_equals_the_training_envs(rl_runs, request, layout):
    """FrontendEnv (K = 4, the run's env settings, its own live encoder) against PolicyInLoop fed
    the same grey images through a fresh frontend of the same settings: the same observations
    (bit for bit) and parameters at every decision; and each observation checked field by field
    against a hand computation (encoder forward by hand, counts = n_tracked / num_pts of the
    step's last update, previous parameters as Table I bin centres, the two flags; for a run
    trained with frontend_state, the budget load from Table II by hand and the loss shares)."""
    import torch

    from vo_data.config import load_config, read_yaml_mapping
    from vo_rl.frontend import KLTFrontend
    from vo_rl.rl.env import FrontendEnv
    from vo_rl.rl.policy import DeterministicActor
    from vo_rl.rl.train import TrainConfig, load_run
    from vo_rl.scoring.params import params_from_action
    from vo_rl.streams.splits import SplitConfig, resolve_split
    from vo_rl.vio.policy import PolicyInLoop

    run = Path(rl_runs["run"] if layout == "paper" else request.getfixturevalue("state_run"))
    tc = load_config(TrainConfig, read_yaml_mapping(run / "config.yaml"), "config.yaml")
    cfg = dataclasses.replace(tc.env, updates_per_step=K_UPDATES,
                              loader=dataclasses.replace(tc.env.loader, shuffle=False))
    refs = resolve_split([rl_runs["store"]], SplitConfig(test=("*/P001",)), "test")
    model, _ = load_run(run)
    actor = DeterministicActor(model.policy).eval()
    env = FrontendEnv(refs, cfg, seed=3, encoder_dir=str(run / "encoder"))
    obs, _ = env.reset(seed=3)
    env_obs, env_params, grays, last_tracked, last_updates = [], [], [], [], []
    truncated = False
    while not truncated:
        env_obs.append(obs["obs"])
        with torch.no_grad():
            p = params_from_action(actor(torch.from_numpy(obs["obs"][None])).numpy()[0].astype(np.float64))
        env_params.append(p)
        step_updates = []
        obs, _, _, truncated, _ = env.step_params(
            p, observe=lambda f, upd, rec, su=step_updates: (grays.append(f.gray.copy()), su.append(upd)))
        last_tracked.append(step_updates[-1].n_tracked)
        last_updates.append(step_updates[-1])
    env.close()
    assert env.live_embeddings == len(env_obs) + 1  # + the bootstrap observation
    assert len(grays) == refs[0].n_frames == 16

    pil = PolicyInLoop(run, K_UPDATES)
    fe = KLTFrontend(cfg.frontend, np.asarray(refs[0].K, np.float64))
    mine = []
    for g in grays:
        p = pil.params(g)
        mine.append(p)
        pil.updated(fe.update(g, p))
    assert len(pil.observations) == len(env_obs) == 4
    for a, b in zip(pil.observations, env_obs):
        np.testing.assert_array_equal(a, b)
    # one action per four updates, and the same ones the env applied
    assert [mine[i] for i in range(0, 16, K_UPDATES)] == env_params
    assert all(mine[i] == mine[i - i % K_UPDATES] for i in range(16))

    state = torch.load(run / "encoder" / "encoder.pt", map_location="cpu")
    for step, o in enumerate(pil.observations):
        np.testing.assert_allclose(o[:128], _encoder_by_hand(state, grays[step * K_UPDATES]), rtol=0, atol=2e-5)
        prev = [last_tracked[step - k] / cfg.frontend.num_pts if step - k >= 0 else 0.0 for k in (1, 2)]
        np.testing.assert_allclose(o[128:130], prev, rtol=0, atol=1e-7)
        want = _bin_centre(env_params[step - 1]) if step else np.zeros(3)
        np.testing.assert_allclose(o[130:133], want, rtol=0, atol=1e-6)
        assert list(o[133:135]) == ([1.0, 1.0] if step == 0 else [0.0, 0.0])
        assert len(o) == (135 if layout == "paper" else 139)
        if layout == "frontend_state":
            if step == 0:
                assert np.all(o[135:139] == 0)
                continue
            u, patch = last_updates[step - 1], env_params[step - 1].patch_size
            handed = max(u.n_features, 1)
            want = [_budget_load_by_hand(u, patch, cfg.reward.s, cfg.reward.budget_ms, K_UPDATES),
                    u.n_detected / cfg.frontend.num_pts, u.n_lost_klt / handed, u.n_lost_ransac / handed]
            np.testing.assert_allclose(o[135:139], want, rtol=1e-5)
    assert max(last_tracked) > 0


@pytest.fixture(scope="module")
def rl_vio(euroc, rl_runs, tmp_path_factory):
    """`vo-rl vio` on the EuRoC fixture: the RL run next to the dataset preset."""
    from typer.testing import CliRunner

    from vo_rl.cli import app

    out = tmp_path_factory.mktemp("rl_vio") / "vio"
    res = CliRunner().invoke(app, ["vio", euroc, "--trajectory", EUROC_KEY, "--out", str(out), "--quiet",
                                   "--policy", f"RL={rl_runs['run']}", "--policy", "static:dataset"])
    assert res.exit_code == 0, res.output
    return out, json.loads((out / "vio.json").read_text())


def test_rl_row_in_the_vio(rl_vio, euroc):
    """The RL run's parameters change over the sequence, in steps of four images, are the ones its
    actor picks, and it is scored as the static row is."""
    from vo_rl.vio.run import load_sequence

    out, rep = rl_vio
    rl, static = rep["methods"]["rl_seed0"], rep["methods"]["euroc"]
    assert rl["method"] == "RL" and rl["kind"] == "rl" and rl["params"]["updates_per_step"] == K_UPDATES
    seq = load_sequence(euroc, EUROC_KEY)
    rows = list(csv.DictReader((out / "rl_seed0.params.csv").open()))
    assert [int(r["stamp_ns"]) for r in rows] == seq.stamp_ns.tolist()
    used = [(int(r["fast_threshold"]), int(r["patch_size"]), float(r["ransac_px"])) for r in rows]
    assert len(set(used)) > 1                           # the policy changed the parameters
    change = [i for i in range(1, len(used)) if used[i] != used[i - 1]]
    assert change and all(i % K_UPDATES == 0 for i in change)  # only at decisions
    run = rl["runs"][0]
    assert run["decisions"] == -(-len(used) // K_UPDATES) and run["decision_ms"] > 0
    assert run["distinct_params"] == len(set(used))
    fixed = {(int(r["fast_threshold"]), int(r["patch_size"]), float(r["ransac_px"]))
             for r in csv.DictReader((out / "euroc.params.csv").open())}
    assert fixed == {(20, 15, 2.0)}
    for k in ("ate_m", "frontend_ms", "frontend_model_ms", "frac_nfts_below_8", "frac_nfts_below_20"):
        assert np.isfinite(run[k]) and np.isfinite(static["runs"][0][k]), k
    assert 0 < run["ate_m"] < 0.1, run["ate_m"]
    assert (out / "rl_seed0.tum").is_file() and (out / "rl_seed0.png").is_file()


def test_table_v_has_the_rl_row_next_to_pso_and_the_default(euroc, rl_runs, tmp_path):
    """evaluate-vio with two RL seed directories (one row), a real (tiny) `vo-rl pso` result and
    the dataset preset: three rows; the RL row pools both seeds' runs."""
    from typer.testing import CliRunner

    from vo_rl.baselines.pso import PSOConfig, optimise_static
    from vo_rl.cli import app

    pso = optimise_static([rl_runs["store"]], str(rl_runs["root"] / "train.yaml"), "train", "train", 1.0,
                          PSOConfig(budget=4, particles=2, workers=1), tmp_path / "pso.yaml", progress=False)
    pso_yaml = tmp_path / "pso.yaml"
    out = tmp_path / "t5"
    res = CliRunner().invoke(app, ["evaluate-vio", euroc, "--out", str(out), "--quiet", "--frames", "60",
                                   "--runs", "1", "--policy", f"RL={rl_runs['run']}",
                                   "--policy", f"RL={rl_runs['run1']}", "--policy", str(pso_yaml),
                                   "--policy", "static:dataset"])
    assert res.exit_code == 0, res.output
    rows = {r["method"]: r for r in csv.DictReader((out / "table_vio.csv").open())}
    assert list(rows) == ["RL", "PSO", "euroc"] and pso["method"] == "PSO"
    assert rows["RL"]["runs per sequence"] == "2" and rows["euroc"]["runs per sequence"] == "1"
    rep = json.loads((out / EUROC_KEY.replace("/", "_") / "vio.json").read_text())["methods"]
    seeds = [rep[k]["runs"][0] for k in ("rl_seed0", "rl_seed1")]
    assert seeds[0]["ate_m"] == seeds[1]["ate_m"]  # the same weights: the same trajectory
    assert float(rows["RL"]["ATE mean [m]"]) == pytest.approx(seeds[0]["ate_m"])
    assert float(rows["RL"]["policy [ms/decision]"]) > 0 == float(rows["euroc"]["policy [ms/decision]"])
    md = (out / "table_vio.md").read_text()
    assert "| RL | 2 |" in md and "| euroc | 1 |" in md
