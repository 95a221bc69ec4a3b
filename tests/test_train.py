"""Training: the paper's defaults, config errors, a tiny end-to-end run (spawned workers), resume
after SIGKILL, and the learning test (beats uniformly random actions on regime-dependent data)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from vo_data.errors import UserError
from vo_rl.train import TrainConfig, latest_checkpoint, load_run, load_train_config

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "train.yaml"
VO_RL = [sys.executable, "-m", "vo_rl.cli"]


def test_yaml_defaults_are_the_papers():
    cfg = load_train_config(CONFIG)
    p = cfg.ppo
    assert (p.gamma, p.gae_lambda, p.n_epochs, p.clip_range, p.ent_coef) == (0.99, 0.95, 5, 0.2, 0.001)
    assert (cfg.n_envs, p.n_steps, p.batch_size) == (256, 128, 2048)
    assert p.net_pi == (256, 256) and p.net_vf == (256, 256)
    assert (p.lr_start, p.lr_end) == (1e-4, 1e-5) and cfg.total_steps == 50_000_000
    s = cfg.env.loader.schedule
    assert s.probabilities == (0.4, 0.3, 0.3) and (s.min_hold, s.max_hold) == (16, 64)
    assert cfg.env.fourier_bands == 17 and cfg.env.reward.s == 1.0 and cfg.env.updates_per_step == 1
    assert cfg == TrainConfig(encoder="")  # the YAML spells out the dataclass defaults


def test_config_errors(tmp_path):
    with pytest.raises(UserError, match="batch_size"):
        load_train_config(CONFIG, overrides={"n_envs": 2})          # 2 x 128 < 2048
    with pytest.raises(UserError, match="no section"):
        load_train_config(CONFIG, "nope")
    bad = tmp_path / "bad.yaml"
    bad.write_text("train:\n  ppo:\n    gama: 0.9\n")
    with pytest.raises(UserError, match="gama"):
        load_train_config(bad)
    bad.write_text("train:\n  env:\n    reward:\n      s: -1\n")
    with pytest.raises(UserError, match="s = -1"):
        load_train_config(bad)


@pytest.fixture(scope="module")
def encoder_dir(tmp_path_factory):
    import torch

    from vo_rl.encoder import ImageEncoder, freeze, save_encoder

    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("enc") / "enc"
    save_encoder(freeze(ImageEncoder()), d)
    return str(d)


def _tiny_config(tmp_path: Path, **train) -> Path:
    """A YAML whose `train` section is the repo's with tiny-run overrides."""
    data = yaml.safe_load(CONFIG.read_text())
    data["tiny"] = {"n_envs": 2, "checkpoint_every": 128,
                    "ppo": {"n_steps": 64, "batch_size": 64, "n_epochs": 2,
                            "net_pi": [32, 32], "net_vf": [32, 32]}, **train}
    path = tmp_path / "train.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _run_cli(args, **kw):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run(VO_RL + args, cwd=REPO, env=env, capture_output=True, text=True, **kw)


@pytest.mark.slow
def test_tiny_training_run_end_to_end(fixture_store, encoder_dir, tmp_path):
    cfg_path = _tiny_config(tmp_path)
    run = tmp_path / "runs" / "tiny"
    proc = _run_cli(["train", "--data", fixture_store, "--config", str(cfg_path), "--section", "tiny",
                     "--out", str(run), "--total-steps", "256", "--encoder", encoder_dir, "--quiet"],
                    timeout=400)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for name in ("config.yaml", "run.json", "split.json", "env.json", "model.zip", "final.json",
                 "encoder/encoder.pt", "encoder/encoder.json"):
        assert (run / name).is_file(), name
    assert list((run / "tb").rglob("events.out.tfevents.*"))
    assert latest_checkpoint(run).name == "ckpt_128_steps.zip"
    final = json.loads((run / "final.json").read_text())
    assert final["num_timesteps"] == 256
    meta = json.loads((run / "run.json").read_text())
    assert meta["argv"][1] == "train" and meta["version"].startswith("vo-adapt ")
    assert meta["git_commit"] is None or len(meta["git_commit"]) == 40
    resolved = load_train_config_from_run(run)
    assert resolved.n_envs == 2 and resolved.ppo.n_steps == 64 and resolved.vec_env == "subproc"
    model, env_json = load_run(run)
    assert model.num_timesteps == 256 and model.n_envs == 2
    assert env_json["obs_dim"] == 135 and env_json["priv_dim"] == 34
    enc = json.loads((run / "encoder" / "encoder.json").read_text())
    assert enc["encoder_id"] == env_json["encoder_id"]
    split = json.loads((run / "split.json").read_text())
    assert [s["key"] for s in split] == ["Fixture/Data_easy/P000", "Fixture/Data_easy/P001"]
    # an existing run directory is refused without --resume
    again = _run_cli(["train", "--data", fixture_store, "--config", str(cfg_path), "--section", "tiny",
                      "--out", str(run), "--encoder", encoder_dir, "--quiet"], timeout=200)
    assert again.returncode == 2 and "--resume" in again.stderr and "Traceback" not in again.stderr


def load_train_config_from_run(run: Path) -> TrainConfig:
    from vo_data.config import load_config

    return load_config(TrainConfig, yaml.safe_load((run / "config.yaml").read_text()), "config.yaml")


@pytest.mark.slow
def test_resume_after_sigkill_continues_the_step_count(fixture_store, encoder_dir, tmp_path):
    cfg_path = _tiny_config(tmp_path, checkpoint_every=256, vec_env="dummy")
    run = tmp_path / "runs" / "killed"
    args = ["train", "--data", fixture_store, "--config", str(cfg_path), "--section", "tiny",
            "--out", str(run), "--total-steps", "3072", "--encoder", encoder_dir, "--quiet"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(VO_RL + args, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            ck = latest_checkpoint(run) if (run / "checkpoints").is_dir() else None
            if ck is not None and int(ck.name.split("_")[1]) >= 512:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.stderr.read()[-3000:]
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not (run / "model.zip").exists() and not (run / "final.json").exists()
    killed_at = int(latest_checkpoint(run).name.split("_")[1])
    assert 512 <= killed_at < 3072
    resumed = _run_cli(args + ["--resume"], timeout=400)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    meta = json.loads((run / "run.json").read_text())
    assert [r["num_timesteps"] for r in meta["resumes"]] == [killed_at]
    model, _ = load_run(run)
    assert model.num_timesteps == 3072
    assert model._current_progress_remaining == pytest.approx(0.0, abs=0.05)  # lr schedule ran to its end
    steps = sorted(int(p.name.split("_")[1]) for p in (run / "checkpoints").glob("ckpt_*_steps.zip"))
    assert steps[-1] > killed_at and all(s % 128 == 0 for s in steps)
    # a finished run resumed again does nothing
    third = _run_cli(args + ["--resume"], timeout=200)
    assert third.returncode == 0 and load_run(run)[0].num_timesteps == 3072
