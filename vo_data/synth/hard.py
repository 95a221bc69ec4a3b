"""Hard fixture scenes (``vo-data synth --difficulty hard``, written as ``Data_hard``).

The same renderer, geometry and ground truth as the easy scenes (:mod:`vo_data.synth.fixture`),
drawn from other distributions so that the frontend meets what makes TartanAirV2 hard:

- **Scene kinds** (:data:`KINDS`): an ordinary room, a long narrow corridor (walls an arm's
  length away), a large hall with pillars (far, dim surfaces) and a cluttered storage room (many
  boxes close to the path).
- **Surfaces**: fewer photographs; low-contrast photographs (deviations scaled by
  :data:`vo_data.synth.textures.LOW_CONTRAST_GAIN`), uniform and nearly uniform surfaces
  (textureless stretches), and repetitive patterns (tiles, stripes, checker, dots) that KLT can
  lock onto the wrong period of.
  In :data:`BARE_P` of the scenes every surface is low-contrast or textureless.
- **Light**: a low ambient floor, the light anywhere under the ceiling (far corners stay dark),
  materials from dark to bright, and in :data:`DIM_P` of the scenes everything dimmed (few grey
  levels: the 8-bit quantisation and the sensor noise of the ``blur_noise`` regime dominate).
- **Motion** (:data:`HARD_MOTION` plus :class:`vo_data.synth.trajectory.Bursts`): faster flight,
  quicker attitude wander, fast look-around manoeuvres of several rad/s and speed dashes, boxes
  allowed within :data:`HARD_BOX_CLEARANCE_M` of the path and the path within
  :data:`HARD_WALL_MARGIN_M` of the walls.

Calibrated against the paper's Table IV statistics with ``benchmarks/calibrate_hard.py`` (see
docs/fixtures.md, "Hard scenes").
"""

from __future__ import annotations

import numpy as np

from vo_data.synth.layout import box_clear
from vo_data.synth.scene import Box, Material, Scene
from vo_data.synth.textures import FLAT, LOW_CONTRAST, PATTERNS, PHOTOS, PLAIN
from vo_data.synth.trajectory import (HardTrajectoryParams, MotionRanges, Trajectory, random_bursts,
                                      sample_trajectory_params)

#: Bump when anything changes the pixels a hard (seed, env, index, size) produces.
HARD_VERSION = 1
KINDS = ("room", "corridor", "hall", "storage")
KIND_P = (0.35, 0.2, 0.2, 0.25)
#: Room size ranges per kind (long side, short side, height), metres.
KIND_SIZE = {
    "room": ((7.0, 12.0), (6.0, 10.0), (2.8, 4.0)),
    "corridor": ((12.0, 20.0), (3.5, 5.0), (2.6, 3.4)),
    "hall": ((16.0, 26.0), (12.0, 20.0), (5.0, 9.0)),
    "storage": ((8.0, 13.0), (7.0, 11.0), (3.0, 5.0)),
}
#: Boxes per kind (min, max inclusive), their half footprint range and the pillar share.
KIND_BOXES = {
    "room": ((5, 10), (0.3, 1.2), 0.2),
    "corridor": ((2, 6), (0.2, 0.6), 0.2),
    "hall": ((6, 14), (0.3, 1.0), 0.5),
    "storage": ((10, 18), (0.3, 1.0), 0.15),
}
HARD_BOX_CLEARANCE_M = 0.4
HARD_WALL_MARGIN_M = 0.45
HARD_FLOOR_MARGIN_M = 0.35
HARD_CEILING_MARGIN_M = 0.35
HARD_MAX_TURN_RAD_PER_M = 2.5
HARD_MOTION = MotionRanges(
    speed_mean_mps=(0.9, 1.6), speed_amp=0.9, speed_period_s=(2.5, 8.0),
    yaw_amp_rad=0.4, yaw_period_s=(3.0, 8.0), pitch_amp_rad=0.2, pitch_period_s=(3.0, 8.0),
    roll_amp_rad=0.12, roll_period_s=(3.0, 8.0), pitch_bias_rad=(-0.35, 0.1), lookahead_m=(1.5, 3.0))
#: Manoeuvres repeat every BURST_PERIOD_S: (count, amplitude range, duration range in s).
BURST_PERIOD_S = 12.0
YAW_BURSTS = (3, (0.3, 0.8), (0.5, 1.0))       # rad: peak rates about 1.2-6.5 rad/s
PITCH_BURSTS = (2, (0.15, 0.45), (0.5, 1.0))
ROLL_BURSTS = (2, (0.15, 0.5), (0.4, 1.0))
SPEED_BURSTS = (2, (0.8, 1.8), (1.0, 2.5))     # x speed_mean_mps, added
DIM_P = 0.2             # share of scenes with every surface dimmed
DIM_GAIN = (0.35, 0.65)  # the dimming factor
#: Share of "bare" scenes: every surface low-contrast or textureless (after histogram
#: equalisation FAST 20 still finds tens to hundreds of corners there, FAST 50-80 a handful).
BARE_P = 0.2
#: Surface classes and their shares per surface kind: photo, low contrast, textureless, pattern.
SURFACE_P = {
    "wall": (0.3, 0.25, 0.25, 0.2),
    "floor": (0.35, 0.25, 0.15, 0.25),
    "ceiling": (0.0, 0.1, 0.6, 0.3),
    "box": (0.35, 0.25, 0.2, 0.2),
    "bare": (0.0, 0.55, 0.45, 0.0),
}
PHOTO_NAMES = tuple(sorted(PHOTOS))
TEXTURELESS = FLAT + PLAIN


def _hard_material(rng: np.random.Generator, surface: str, dim: float) -> Material:
    cls = int(rng.choice(4, p=SURFACE_P[surface]))
    names, tile_m = ((PHOTO_NAMES, (0.8, 3.0)), (LOW_CONTRAST, (0.8, 3.0)), (TEXTURELESS, (3.0, 6.0)),
                     (PATTERNS, (0.6, 2.0)))[cls]
    name = str(rng.choice(names))
    colour = rng.uniform(0.55, 1.0, size=3)
    # brightness up to 1.4: lit surfaces may saturate, as an auto-exposed camera's do
    tint = colour / colour.max() * rng.uniform(0.6, 1.4) * dim
    return Material(name, float(rng.uniform(*tile_m)), tuple(map(float, tint)),
                    tuple(map(float, rng.uniform(0, 10, size=2))))


def _room_size(rng: np.random.Generator, kind: str) -> np.ndarray:
    (l0, l1), (s0, s1), (h0, h1) = KIND_SIZE[kind]
    long_, short, height = rng.uniform(l0, l1), rng.uniform(s0, s1), rng.uniform(h0, h1)
    return np.array([long_, short, height] if rng.uniform() < 0.5 else [short, long_, height])


def sample_hard_trajectory(rng: np.random.Generator, room_min: np.ndarray, room_max: np.ndarray,
                           ) -> HardTrajectoryParams:
    """A loop close to the walls with :data:`HARD_MOTION` and manoeuvres (raises
    :class:`vo_data.synth.trajectory.LoopDrawError` when the room admits no loop)."""
    base = sample_trajectory_params(rng, room_min, room_max, wall_margin_m=HARD_WALL_MARGIN_M,
                                    floor_margin_m=HARD_FLOOR_MARGIN_M,
                                    ceiling_margin_m=HARD_CEILING_MARGIN_M,
                                    max_turn_rad_per_m=HARD_MAX_TURN_RAD_PER_M, motion=HARD_MOTION)

    def bursts(spec, signed=True):
        n, amp, dur = spec
        return random_bursts(rng, n, BURST_PERIOD_S, amp, dur, signed=signed)

    return HardTrajectoryParams(**base.__dict__, speed_bursts=bursts(SPEED_BURSTS, signed=False),
                                yaw_bursts=bursts(YAW_BURSTS), pitch_bursts=bursts(PITCH_BURSTS),
                                roll_bursts=bursts(ROLL_BURSTS))


def build_hard_scene(rng: np.random.Generator) -> tuple[Scene, Trajectory]:
    """Draw a hard scene: its kind, room, trajectory, boxes clear of it, materials and light."""
    kind = KINDS[int(rng.choice(len(KINDS), p=KIND_P))]
    size = _room_size(rng, kind)
    room_min = np.array([-size[0] / 2, -size[1] / 2, -size[2]])
    room_max = np.array([size[0] / 2, size[1] / 2, 0.0])
    traj = Trajectory(sample_hard_trajectory(rng, room_min, room_max))
    path_pts = traj.loop_point(np.linspace(0, 2 * np.pi, 2048, endpoint=False))

    dim = float(rng.uniform(*DIM_GAIN)) if rng.uniform() < DIM_P else 1.0
    bare = rng.uniform() < BARE_P

    def surface(kind: str) -> Material:
        return _hard_material(rng, "bare" if bare else kind, dim)

    materials = [surface("wall") for _ in range(4)] + [surface("ceiling"), surface("floor")]
    (n_lo, n_hi), half_range, pillar_p = KIND_BOXES[kind]
    n_boxes = int(rng.integers(n_lo, n_hi + 1))
    boxes: list[Box] = []
    for _ in range(600):
        if len(boxes) == n_boxes:
            break
        half_xy = rng.uniform(*half_range, size=2)
        pillar = rng.uniform() < pillar_p
        # as in the easy scenes: 0.1 m below the floor (pillars 0.1 m above the ceiling), so no
        # box face is coplanar with a room face
        z_top = room_min[2] - 0.1 if pillar else -rng.uniform(0.4, min(2.5, size[2] - 0.3))
        z_bottom = 0.1
        center = (float(rng.uniform(room_min[0], room_max[0])), float(rng.uniform(room_min[1], room_max[1])),
                  float((z_top + z_bottom) / 2))
        yaw = 0.0 if rng.uniform() < 0.5 else float(rng.uniform(0, np.pi / 2))
        box = Box(center, (float(half_xy[0]), float(half_xy[1]), float((z_bottom - z_top) / 2)), yaw,
                  material=len(materials))
        if box_clear(box, path_pts, boxes, room_min, room_max, HARD_BOX_CLEARANCE_M):
            boxes.append(box)
            materials.append(surface("box"))
    light = (float(rng.uniform(room_min[0] + 0.3, room_max[0] - 0.3)),
             float(rng.uniform(room_min[1] + 0.3, room_max[1] - 0.3)), float(room_min[2] + 0.3))
    scene = Scene(tuple(map(float, room_min)), tuple(map(float, room_max)), (0, 1, 2, 3, 4, 5),
                  tuple(boxes), tuple(materials), light, ambient=float(rng.uniform(0.15, 0.4)))
    return scene, traj

