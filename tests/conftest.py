"""Shared test fixtures: tiny fixture stores built with the project's own stages.

``make_fixture_store`` runs ``vo_data.synth`` (fixture scenes) -> ``convert`` -> ``augment`` (the
three regime streams) into a folder; ``fixture_store`` is one such store per test session.
"""

from __future__ import annotations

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
