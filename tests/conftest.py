"""Shared test fixtures: tiny fixture stores built with the project's own stages.

``make_fixture_store`` runs ``vo_data.synth`` (fixture scenes) -> ``convert`` -> ``augment`` (the
three regime streams) into a folder; ``fixture_store`` is one such store per test session.
``make_real_store`` writes a fixture sequence in a real dataset's layout and converts it; ``euroc``
and ``uzh`` are the VIO tests' sequences, ``rl_runs`` a tiny `vo-rl train` run (session-scoped:
the EuRoC render takes most of the time and every VIO test file reads the same store).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest


def make_fixture_store(root: Path, *, trajectories: int = 2, frames: int = 40, size: int = 96,
                       rate_hz: float = 10.0, seed: int = 0, env: str = "Fixture",
                       exposure_ms: float = 12.5, noise_sigma: float = 0.0125) -> str:
    """Render ``trajectories`` fixture trajectories and return the path of their augmented store
    (regime streams made with ``exposure_ms`` / ``noise_sigma``)."""
    from vo_data.stages.augment import AugmentConfig, augment
    from vo_data.stages.convert import ConvertConfig, convert
    from vo_data.synth.writer import SynthConfig, write_synth

    root = Path(root)
    store = root / "store.zarr"
    write_synth(root / "raw", SynthConfig(env=env, trajectories=trajectories, frames=frames, size=size,
                                          rate_hz=rate_hz, seed=seed), progress=False)
    convert(root / "raw", store, ConvertConfig(rate_hz=rate_hz), show_progress=False)
    augment(store, AugmentConfig(exposure_ms=exposure_ms, noise_sigma=noise_sigma), show_progress=False)
    return str(store)


@pytest.fixture(scope="session")
def fixture_store(tmp_path_factory) -> str:
    """Two 40-frame 96x96 fixture trajectories at 10 Hz with all regime streams (read only!)."""
    return make_fixture_store(tmp_path_factory.mktemp("fixture_store"))


@pytest.fixture(scope="module")
def encoder_dir(tmp_path_factory) -> str:
    """A frozen, randomly initialised (seeded) encoder saved as `vo-rl pretrain-encoder` would."""
    import torch

    from vo_rl.encoder.model import ImageEncoder, freeze, save_encoder

    torch.manual_seed(0)
    d = tmp_path_factory.mktemp("enc") / "enc"
    save_encoder(freeze(ImageEncoder()), d)
    return str(d)


def run_vo_data(monkeypatch, capture, *args) -> tuple[int, str, str]:
    """Run ``vo-data ARGS`` in this process; return (exit code, stdout, stderr).

    ``capture`` is pytest's ``capsys``, or ``capfd`` to also catch what C libraries print.
    """
    import sys

    from vo_data.cli import main

    monkeypatch.setattr(sys, "argv", ["vo-data", *map(str, args)])
    with pytest.raises(SystemExit) as e:
        main()
    out, err = capture.readouterr()
    return e.value.code or 0, out, err


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Relative path -> bytes of every file under ``root`` (stores compared byte for byte)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def sigkill_when(proc, ready, timeout_s: float = 120.0, poll_s: float = 0.002) -> bool:
    """SIGKILL the subprocess ``proc`` as soon as ``ready()`` holds (or after ``timeout_s``).

    Returns True when it was killed, False when it had already finished.
    """
    import signal
    import time

    deadline = time.monotonic() + timeout_s
    while not ready() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(poll_s)
    proc.kill()  # a no-op once the process has been reaped
    proc.wait()
    return proc.returncode == -signal.SIGKILL


EUROC_KEY = "EuRoC/cam0/FX_01_fixture"
UZH_KEY = "UZH-FPV/cam0/fixture_forward_1_snapdragon_with_gt"
BLANK = (6.0, 6.8)


def make_real_store(root: Path, fmt: str, **kw) -> str:
    """`vo-data synth --format FMT` into root/raw, then `vo-data convert` into root/s.zarr."""
    from vo_data.stages.convert_real import convert_real
    from vo_data.synth.datasets import DatasetSynthConfig, write_dataset_synth

    write_dataset_synth(root / "raw", DatasetSynthConfig(fmt, **kw), progress=False)
    url = str(root / "s.zarr")
    assert not convert_real(root / "raw", url, show_progress=False).failures
    return url


@pytest.fixture(scope="session")
def euroc(tmp_path_factory) -> str:
    """10 s EuRoC fixture at EuRoC's noise figures: 1.5 s at rest, a textureless pass at 6-6.8 s."""
    return make_real_store(tmp_path_factory.mktemp("vio_euroc"), "euroc", duration_s=10.0, rest_s=1.5,
                           blank_s=BLANK)


@pytest.fixture(scope="session")
def uzh(tmp_path_factory) -> str:
    """3 s UZH-FPV fixture moving from the first image (camera clock offset -16.7 ms)."""
    return make_real_store(tmp_path_factory.mktemp("vio_uzh"), "uzhfpv", duration_s=3.0)


@pytest.fixture(scope="session")
def rl_runs(tmp_path_factory) -> dict:
    """A tiny `vo-rl train` run (64 PPO transitions on two 16-frame 64 px fixture trajectories,
    seeded) as ``runs/rl_seed0``, and a copy of it as ``runs/rl_seed1`` (a second seed's
    directory for the row grouping; same weights, so its figures must equal seed 0's)."""
    import torch
    import yaml

    from vo_rl.encoder.model import ImageEncoder, save_encoder
    from vo_rl.rl.train import load_train_config, train

    root = tmp_path_factory.mktemp("vio_rl")
    store = make_fixture_store(root / "s", trajectories=2, frames=16, size=64)
    torch.manual_seed(0)
    save_encoder(ImageEncoder(), root / "encoder")
    cfg = {"train": {"total_steps": 64, "n_envs": 1, "vec_env": "dummy", "device": "cpu",
                     "checkpoint_every": 64, "encoder": str(root / "encoder"),
                     "splits": {"train": ["*/P000"], "test": ["*/P001"]},
                     "ppo": {"n_steps": 32, "batch_size": 16, "n_epochs": 4, "net_pi": [16], "net_vf": [16]}}}
    (root / "train.yaml").write_text(yaml.safe_dump(cfg))
    run = root / "runs" / "rl_seed0"
    train([store], load_train_config(root / "train.yaml"), run, progress=False)
    shutil.copytree(run, root / "runs" / "rl_seed1")
    return {"store": store, "run": str(run), "run1": str(root / "runs" / "rl_seed1"), "root": root}
