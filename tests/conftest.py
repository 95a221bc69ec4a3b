"""Shared test fixtures: tiny fixture stores built with the project's own stages.

``make_fixture_store`` runs ``vo_data.synth`` (fixture scenes) -> ``convert`` -> ``augment`` (the
three regime streams) into a folder; ``fixture_store`` is one such store per test session.
"""

from __future__ import annotations

from pathlib import Path

import pytest


def make_fixture_store(root: Path, *, trajectories: int = 2, frames: int = 40, size: int = 96,
                       rate_hz: float = 10.0, seed: int = 0, env: str = "Fixture") -> str:
    """Render ``trajectories`` fixture trajectories and return the path of their augmented store."""
    from vo_data.stages.augment import AugmentConfig, augment
    from vo_data.stages.convert import ConvertConfig, convert
    from vo_data.synth.writer import SynthConfig, write_synth

    root = Path(root)
    store = root / "store.zarr"
    write_synth(root / "raw", SynthConfig(env=env, trajectories=trajectories, frames=frames, size=size,
                                          rate_hz=rate_hz, seed=seed), progress=False)
    convert(root / "raw", store, ConvertConfig(rate_hz=rate_hz), show_progress=False)
    augment(store, AugmentConfig(), show_progress=False)
    return str(store)


@pytest.fixture(scope="session")
def fixture_store(tmp_path_factory) -> str:
    """Two 40-frame 96x96 fixture trajectories at 10 Hz with all regime streams (read only!)."""
    return make_fixture_store(tmp_path_factory.mktemp("fixture_store"))
