"""Training: the paper's defaults, config errors, a tiny end-to-end run (spawned workers), resume
after SIGKILL, and the learning test (beats uniformly random actions on regime-dependent data)."""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import yaml

from vo_data.errors import UserError
from vo_rl.rl.train import TrainConfig, latest_checkpoint, load_run, load_train_config

REPO = Path(__file__).resolve().parents[3]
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
                     "--out", str(run), "--total-steps", "256", "--encoder", encoder_dir,
                     "--init-action", "static:30,21,1.5", "--quiet"], timeout=400)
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
    # the start, on the action grid: FAST 30, patch 21, RANSAC 1.5 -> its nearest value 3 (70/99)^2
    assert meta["init_action"]["params"] == {"fast_threshold": 30, "patch_size": 21,
                                             "ransac_px": pytest.approx(3 * (70 / 99) ** 2)}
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


@pytest.mark.long  # 133 s of a 787 s `make test` on a 2.45 GHz EPYC: minutes, so `make test-all`
def test_short_training_beats_uniformly_random_actions(tmp_path, encoder_dir):
    """Fixture data where the best parameters depend on the regime.

    The regime streams are made with a long exposure (100 ms at 10 Hz) and strong noise
    (sigma 0.2), and the budget is tight (s = 3, 10 ms): on nominal and blurred frames small KLT
    patches (11 px) at a low FAST threshold score best, on noisy frames only large patches keep
    tracks, measured with fixed parameters over all frames. Uniformly random actions score about
    -0.84. A single short PPO run is seed-sensitive (as RL is; the paper reports three seeds), so
    three runs (seeds 0-2, 12288 transitions each, Table III networks) are trained and the median
    is asserted: measured margins 0.47, 1.22, 1.33 overall (median 1.22) and a median of at least
    0.87 in every regime; we assert 0.6 overall and 0.4 per regime. At this budget the policy
    settles on large patches everywhere (a safe static choice) rather than switching per regime.
    """
    from conftest import make_fixture_store
    from factories.learning import train_and_score

    from vo_rl.encoder.embed import embed_store

    store = make_fixture_store(tmp_path / "data", exposure_ms=100.0, noise_sigma=0.2)
    embed_store(store, encoder_dir, show_progress=False)
    overrides = {"total_steps": 12288, "n_envs": 2, "vec_env": "dummy", "checkpoint_every": 10**9,
                 "env": {"reward": {"s": 3.0, "budget_ms": 10.0}},
                 "ppo": {"n_steps": 256, "batch_size": 128, "lr_start": 1e-3, "lr_end": 1e-4, "ent_coef": 0.0}}
    # the three seeds side by side (each run's result depends on its seed only, not on the pool)
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=3, mp_context=ctx) as pool:
        futures = [pool.submit(train_and_score, str(store), str(encoder_dir), str(CONFIG),
                               str(tmp_path / f"run{seed}"), seed, overrides) for seed in (0, 1, 2)]
        results = [f.result() for f in futures]
    margins, per_regime = [], []
    for seed, r in enumerate(results):
        assert set(r["mine_per"]) == set(r["rand_per"]) == {"nominal", "blur", "blur_noise"}
        margins.append(r["mine"] - r["rand"])
        per_regime.append({k: r["mine_per"][k] - r["rand_per"][k] for k in r["mine_per"]})
        print(f"seed {seed}: trained {r['mine']:.3f} vs uniform {r['rand']:.3f} (margin {margins[-1]:.3f}) "
              f"per regime { {k: round(v, 3) for k, v in per_regime[-1].items()} }, patch sizes "
              f"{r['patches']}, training {r['train_s']:.0f} s")
    assert float(np.median(margins)) >= 0.6, margins
    for regime in ("nominal", "blur", "blur_noise"):
        assert float(np.median([p[regime] for p in per_regime])) >= 0.4, (regime, per_regime)


@pytest.mark.slow
def test_resume_edge_cases_end_in_one_line_or_a_correct_run(fixture_store, encoder_dir, tmp_path):
    from vo_rl.rl.train import checkpoints, train

    cfg = load_train_config(_tiny_config(tmp_path, vec_env="dummy"), "tiny",
                            {"total_steps": 384, "encoder": encoder_dir})
    notes: list[str] = []
    run = tmp_path / "runs" / "r"
    # --resume on an empty run directory: said, then a fresh start
    train([fixture_store], cfg, run, resume=True, progress=False, notice=notes.append)
    assert any("found no checkpoint" in n and "starting fresh" in n for n in notes)
    assert json.loads((run / "final.json").read_text())["num_timesteps"] == 384
    ck = checkpoints(run)
    assert len(ck) >= 2
    # a truncated newest checkpoint: the previous one is used, with a warning
    newest, previous = ck[0], ck[1]
    newest.write_bytes(newest.read_bytes()[:1000])
    (run / "final.json").unlink()
    notes.clear()
    more = load_train_config(_tiny_config(tmp_path, vec_env="dummy"), "tiny",
                             {"total_steps": 512, "encoder": encoder_dir})
    train([fixture_store], more, run, resume=True, progress=False, notice=notes.append)
    assert any(newest.name in n and f"falling back to {previous.name}" in n for n in notes), notes
    resumes = json.loads((run / "run.json").read_text())["resumes"]
    assert resumes[-1]["checkpoint"] == previous.name
    assert load_run(run)[0].num_timesteps == 512
    # other stores, or a total below the newest checkpoint: refused before any work
    (run / "final.json").unlink()
    copy = tmp_path / "copy.zarr"
    shutil.copytree(fixture_store, copy)
    with pytest.raises(UserError, match="other --data"):
        train([str(copy)], more, run, resume=True, progress=False)
    with pytest.raises(UserError, match="the same store"):
        train([fixture_store, str(Path(fixture_store).parent / "." / Path(fixture_store).name)], more, run,
              resume=True, progress=False)
    less = load_train_config(_tiny_config(tmp_path, vec_env="dummy"), "tiny",
                             {"total_steps": 128, "encoder": encoder_dir})
    with pytest.raises(UserError, match="past total_steps = 128"):
        train([fixture_store], less, run, resume=True, progress=False)
    # a truncated model.zip: one line naming it
    (run / "final.json").write_text(json.dumps({"num_timesteps": 512}))
    (run / "model.zip").write_bytes((run / "model.zip").read_bytes()[:500])
    with pytest.raises(UserError, match="model.zip: unreadable SB3 model"):
        load_run(run)


def test_output_paths_are_checked_before_any_work(tmp_path, encoder_dir):
    from vo_rl.rl.train import train

    afile = tmp_path / "afile"
    afile.write_text("x")
    cfg = load_train_config(CONFIG, overrides={"encoder": encoder_dir})
    with pytest.raises(UserError, match="is a file; expected a folder"):
        train(["/nonexistent.zarr"], cfg, afile, progress=False)   # before the store is even opened
    with pytest.raises(UserError, match="afile is a file"):
        train(["/nonexistent.zarr"], cfg, afile / "run", progress=False)
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if not os.access(ro, os.W_OK):  # root may write anywhere: nothing to test then
            with pytest.raises(UserError, match="not writable"):
                train(["/nonexistent.zarr"], cfg, ro / "run", progress=False)
    finally:
        ro.chmod(0o700)


def test_init_action_is_checked_when_a_run_starts_not_when_its_config_is_read(tmp_path, fixture_store,
                                                                             encoder_dir):
    """A misspelt spec is refused when the config loads; a missing PSO file when training starts
    (one line, nothing written); a finished run's config.yaml naming a PSO file that is gone still
    loads (evaluate and export read it on other machines)."""
    from vo_rl.rl.train import train

    with pytest.raises(UserError, match="init_action = 'openvins'.*static:NAME"):
        load_train_config(CONFIG, overrides={"ppo": {"init_action": "openvins"}})
    gone = str(tmp_path / "gone" / "pso_s3.yaml")
    cfg = load_train_config(CONFIG, overrides={"encoder": encoder_dir, "ppo": {"init_action": gone}})
    assert cfg.ppo.init_action == gone
    with pytest.raises(UserError, match="pso_s3.yaml: file not found"):
        train([fixture_store], cfg, tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "config.yaml").exists()
