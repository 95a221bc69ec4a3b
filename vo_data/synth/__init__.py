"""Fixture scenes in the exact TartanAirV2 layout: ray-cast textured rooms with boxes.

``fixture(seed, env, index, size)`` rebuilds one trajectory's scene, camera path and renderer from
its seed (no files); :func:`render_view` renders any scene at any pose; ``vo-data synth`` (see
:mod:`vo_data.synth.writer`) writes trajectories to disk.
"""

from vo_data.synth.fixture import SYNTH_VERSION, Fixture, fixture
from vo_data.synth.scene import Scene, cast_rays, render_view

__all__ = ["SYNTH_VERSION", "Fixture", "Scene", "cast_rays", "fixture", "render_view"]
