"""One fixture trajectory: its scene, camera path and renderer, rebuilt from (seed, env, index).

``fixture(seed, env, index, size)`` needs no files: it redraws the room, the boxes, the materials and
the trajectory from a random generator seeded with ``(seed, crc32(env), index)``, so the re-render and
augmentation stages can compute ground truth at any pose or rate. ``vo-data synth`` writes
``fixture(seed, env, i, size)`` for i = 0..N-1 as ``<env>/Data_easy/P<i:03d>``.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from vo_data.geometry import intrinsics_matrix, relative_pose, rigid_flow
from vo_data.synth.hard import build_hard_scene
from vo_data.synth.layout import box_clear
from vo_data.synth.scene import Box, Material, Scene, render_view
from vo_data.synth.textures import PHOTOS, PLAIN
from vo_data.synth.trajectory import LoopDrawError, Trajectory, sample_trajectory_params

#: The difficulties ``vo-data synth`` writes (TartanAirV2's folder names).
EASY, HARD = "Data_easy", "Data_hard"
DIFFICULTIES = (EASY, HARD)
# Bump when anything changes the pixels a given easy (seed, env, index, size) produces (hard
# scenes: vo_data.synth.hard.HARD_VERSION).
# (Re-draws for scenes without a trajectory loop changed only seeds that used to fail: still 1.)
SYNTH_VERSION = 1
#: Scene re-draws after the first scene of a (seed, env, index) admits no trajectory loop.
MAX_REDRAWS = 32
BOX_CLEARANCE_M = 0.7
GRAY_PHOTOS = ("brick", "gravel", "grass", "camera", "coins", "moon", "page", "text", "cell")
FLOOR_TEXTURES = ("gravel", "grass", "brick", "coins", "ihc")
WALL_TEXTURES = ("brick", "camera", "astronaut", "coffee", "rocket", "chelsea", "page", "text",
                 "hubble", "retina", "moon")
BOX_TEXTURES = tuple(sorted(set(PHOTOS)))


def fixture_rng(seed: int, env: str, index: int, redraw: int = 0) -> np.random.Generator:
    """The generator that draws trajectory ``index`` of environment ``env`` under ``seed``.

    ``redraw`` k > 0 gives the k-th re-draw's generator, ``(seed, crc32(env), index, k)``: used
    only when the scene drawn from the previous one admits no trajectory loop (:func:`fixture`).
    """
    if seed < 0 or index < 0 or redraw < 0:
        raise ValueError(f"seed, index and redraw must be >= 0, got {seed}, {index}, {redraw}")
    entropy = [seed, zlib.crc32(env.encode()), index] + ([redraw] if redraw else [])
    return np.random.default_rng(np.random.SeedSequence(entropy))


def hard_rng(seed: int, env: str, index: int, redraw: int = 0) -> np.random.Generator:
    """The generator of hard trajectory ``index`` of ``env`` (re-draw ``redraw``): entropy
    ``(seed, crc32(env), index, redraw, crc32("Data_hard"))``, a stream apart from the easy ones."""
    if seed < 0 or index < 0 or redraw < 0:
        raise ValueError(f"seed, index and redraw must be >= 0, got {seed}, {index}, {redraw}")
    entropy = [seed, zlib.crc32(env.encode()), index, redraw, zlib.crc32(HARD.encode())]
    return np.random.default_rng(np.random.SeedSequence(entropy))


def _material(rng: np.random.Generator, names: tuple[str, ...], tile_m: tuple[float, float]) -> Material:
    name = str(rng.choice(names))
    if name in GRAY_PHOTOS or name in PLAIN:
        tint = rng.uniform(0.55, 1.0, size=3)
        tint = tint / tint.max()
    else:
        tint = np.full(3, rng.uniform(0.85, 1.0))
    return Material(name, float(rng.uniform(*tile_m)), tuple(map(float, tint)),
                    tuple(map(float, rng.uniform(0, 10, size=2))))


def build_scene(rng: np.random.Generator) -> tuple[Scene, Trajectory]:
    """Draw a room, a trajectory inside it, boxes clear of the trajectory, materials and the light."""
    size = np.array([rng.uniform(9, 14), rng.uniform(7, 11), rng.uniform(3.0, 4.5)])
    room_min = np.array([-size[0] / 2, -size[1] / 2, -size[2]])
    room_max = np.array([size[0] / 2, size[1] / 2, 0.0])
    traj = Trajectory(sample_trajectory_params(rng, room_min, room_max))
    path_pts = traj.loop_point(np.linspace(0, 2 * np.pi, 2048, endpoint=False))

    floor = _material(rng, FLOOR_TEXTURES, (1.5, 3.0))
    ceiling = _material(rng, PLAIN, (3.0, 6.0))  # nearly textureless
    walls = [_material(rng, WALL_TEXTURES, (2.0, 4.0)) for _ in range(4)]
    for w in rng.choice(4, size=int(rng.integers(1, 3)), replace=False):  # one or two plain walls
        walls[w] = _material(rng, PLAIN, (3.0, 6.0))
    materials = walls + [ceiling, floor]  # faces -x, +x, -y, +y, ceiling (-z), floor (+z)
    room_materials = (0, 1, 2, 3, 4, 5)

    boxes: list[Box] = []
    n_boxes = int(rng.integers(5, 9))
    for _ in range(400):
        if len(boxes) == n_boxes:
            break
        half_xy = rng.uniform(0.3, 1.2, size=2)
        pillar = rng.uniform() < 0.2
        # boxes reach 0.1 m below the floor (pillars also 0.1 m above the ceiling), so no box face
        # is coplanar with a room face
        z_top = room_min[2] - 0.1 if pillar else -rng.uniform(0.4, min(2.5, size[2] - 0.3))
        z_bottom = 0.1
        center = (float(rng.uniform(room_min[0], room_max[0])), float(rng.uniform(room_min[1], room_max[1])),
                  float((z_top + z_bottom) / 2))
        yaw = 0.0 if rng.uniform() < 0.5 else float(rng.uniform(0, np.pi / 2))
        half = (float(half_xy[0]), float(half_xy[1]), float((z_bottom - z_top) / 2))
        box = Box(center, half, yaw, material=len(materials))
        if box_clear(box, path_pts, boxes, room_min, room_max, BOX_CLEARANCE_M):
            boxes.append(box)
            materials.append(_material(rng, BOX_TEXTURES, (0.8, 2.0)))
    light = (float(rng.uniform(room_min[0] / 2, room_max[0] / 2)),
             float(rng.uniform(room_min[1] / 2, room_max[1] / 2)), float(room_min[2] + 0.3))
    scene = Scene(tuple(map(float, room_min)), tuple(map(float, room_max)), room_materials,
                  tuple(boxes), tuple(materials), light, ambient=float(rng.uniform(0.35, 0.5)))
    return scene, traj


@dataclass(frozen=True)
class Fixture:
    """Scene + trajectory + camera of one fixture trajectory (ground truth at any pose or time)."""

    seed: int
    env: str
    index: int
    width: int
    height: int
    scene: Scene
    trajectory: Trajectory
    difficulty: str = EASY

    @property
    def K(self) -> np.ndarray:
        """(3,3) intrinsics: fx = fy = W/2, cx = (W-1)/2, cy = (H-1)/2."""
        return intrinsics_matrix(self.width, self.height)

    def pose_at(self, t_s: np.ndarray | float) -> np.ndarray:
        """(...,4,4) ``T_world_cam`` (OpenCV camera axes, NED world) at time(s) t_s seconds."""
        return self.trajectory.pose_at(t_s)

    def body_pose_at(self, t_s: np.ndarray | float) -> np.ndarray:
        """(...,4,4) camera-to-world pose with NED body axes (as the pose file stores it)."""
        return self.trajectory.body_pose_at(t_s)

    def render(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Render at a pose: ((H,W,3) uint8 RGB, (H,W) float32 z-depth in metres)."""
        return render_view(self.scene, T_world_cam, self.K, self.width, self.height)

    def render_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Render at time t_s seconds along the trajectory."""
        return self.render(self.pose_at(float(t_s)))

    def flow(self, T_world_cam0: np.ndarray, T_world_cam1: np.ndarray, depth0_m: np.ndarray,
             depth1_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth forward flow 0 -> 1: ((H,W,2) float32 px, (H,W) uint8 TartanAir mask codes),
        occlusion tested against frame 1's depth."""
        return rigid_flow(depth0_m, self.K, relative_pose(T_world_cam0, T_world_cam1), depth1_m=depth1_m)


def fixture(seed: int, env: str, index: int, size: int | tuple[int, int] = 640,
            difficulty: str = EASY) -> Fixture:
    """Rebuild fixture trajectory ``index`` of ``env`` under ``seed`` (size: square px or (W, H)).

    ``difficulty``: ``Data_easy`` (:func:`build_scene`) or ``Data_hard``
    (:func:`vo_data.synth.hard.build_hard_scene`). The scene and trajectory do not depend on the
    image size, the frame count or the rate.
    """
    width, height = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    if difficulty == EASY:
        scene, traj = draw_scene(seed, env, index)
    elif difficulty == HARD:
        scene, traj = _redrawn(lambda k: build_hard_scene(hard_rng(seed, env, index, k)), seed, env, index)
    else:
        raise ValueError(f"difficulty = {difficulty!r}; expected one of {DIFFICULTIES}")
    return Fixture(seed, env, index, width, height, scene, traj, difficulty)


def draw_scene(seed: int, env: str, index: int) -> tuple[Scene, Trajectory]:
    """The scene and trajectory of (seed, env, index): :func:`build_scene` from
    ``fixture_rng(seed, env, index)``; when that room admits no trajectory loop (about 1 in 100),
    the whole scene is drawn again from ``fixture_rng(seed, env, index, k)`` for k = 1, 2, ...,
    up to :data:`MAX_REDRAWS`. Deterministic: the same (seed, env, index) always takes the same
    path, and every seed that needed no re-draw gives what it gave before re-draws existed.
    """
    return _redrawn(lambda k: build_scene(fixture_rng(seed, env, index, k)), seed, env, index)


def _redrawn(build, seed: int, env: str, index: int) -> tuple[Scene, Trajectory]:
    """``build(k)`` for k = 0, 1, ... until one admits a trajectory loop (at most MAX_REDRAWS)."""
    for k in range(MAX_REDRAWS + 1):
        try:
            return build(k)
        except LoopDrawError:
            continue
    # each draw fails with p ~ 1e-2 independently: 1e-2 ** 33 never happens
    raise RuntimeError(f"fixture ({seed}, {env!r}, {index}): no scene with a trajectory loop in "
                       f"{MAX_REDRAWS + 1} draws")
