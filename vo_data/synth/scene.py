"""Fixture scenes: a closed, textured room with textured boxes, ray-cast analytically in numpy.

World frame: NED (x north, y east, z down). The room is the axis-aligned box
``room_min <= p <= room_max`` (floor at ``z = room_max[2]``, ceiling at ``z = room_min[2]``);
boxes stand on the floor (or reach the ceiling as pillars), optionally yawed about z. Each surface
carries a :class:`Material` (a photographic texture tiled at a metric scale, tinted) and is lit by
one point light (Lambertian, no shadows), so its appearance does not depend on the viewpoint.

Surface ids: 0..5 are the room faces (-x, +x, -y, +y, ceiling -z, floor +z); box ``b`` face ``f``
(same order, in the box's frame) is ``6 + 6 b + f``. A face's in-plane coordinates (texture s, t)
are its two other axes in order (x face: y, z; y face: x, z; z face: x, y). Written by hand (a numba
slab-test kernel) because the scenes are a few boxes and a mesh/BVH library would be a dependency
for nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from vo_data.synth.textures import pack_textures, trilinear

N_ROOM_FACES = 6
CHUNK = 4096  # rays per parallel work item
# Mip selection: the pixel footprint on the surface is distance/focal stretched by
# cos(incidence)**-OBLIQUE_EXP (0.5: the geometric mean of the footprint's two axes), and the level is
# log2(footprint) + MIP_BIAS: pyramid level k carries a Gaussian of sigma ~ 0.58 * 2**k texels, so a
# bias of -1 matches the sigma ~ F / sqrt(12) of a box filter over a footprint of F texels. Chosen by
# measurement against 8x-supersampled renders and by the temporal flicker of a slowly moving camera
# (about 10% of point-sampling's).
OBLIQUE_EXP = 0.5
MIP_BIAS = -1.0
EDGE_SUPERSAMPLES = ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25))


@dataclass(frozen=True)
class Material:
    """How a surface looks: ``texture`` tiled every ``tile_m`` metres, multiplied by ``tint`` (RGB)."""

    texture: str
    tile_m: float
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    offset_m: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class Box:
    """An oriented box: ``center`` (3,) NED metres, ``half`` (3,) half extents in its own frame,
    ``yaw_rad`` rotation about world z (down), ``material`` index into :attr:`Scene.materials`."""

    center: tuple[float, float, float]
    half: tuple[float, float, float]
    yaw_rad: float
    material: int

    def rotation(self) -> np.ndarray:
        """(3,3) R_world_box."""
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Scene:
    """A room, its boxes, their materials and the light.

    Attributes:
        room_min, room_max: (3,) NED corners of the room (metres).
        room_materials: 6 indices into ``materials`` for faces -x, +x, -y, +y, ceiling, floor.
        boxes: the boxes.
        materials: every material.
        light_pos: (3,) NED position of the point light.
        ambient: fraction of light that reaches every surface regardless of orientation.
    """

    room_min: tuple[float, float, float]
    room_max: tuple[float, float, float]
    room_materials: tuple[int, ...]
    boxes: tuple[Box, ...]
    materials: tuple[Material, ...]
    light_pos: tuple[float, float, float]
    ambient: float = 0.35

    def surface_material(self, surface_id: int) -> Material:
        """The material of a surface id."""
        if surface_id < N_ROOM_FACES:
            return self.materials[self.room_materials[surface_id]]
        return self.materials[self.boxes[(surface_id - N_ROOM_FACES) // 6].material]


@dataclass(frozen=True)
class Hits:
    """Ray-cast results for N rays: ``t`` (N,) ray parameter (z-depth for camera rays with
    z-component 1), ``surface`` (N,) int ids, ``point`` (N,3) world, ``normal`` (N,3) world unit
    normals facing the ray, ``st_m`` (N,2) in-plane surface coordinates (metres)."""

    t: np.ndarray
    surface: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    st_m: np.ndarray


@njit(cache=True, parallel=True)
def _cast_kernel(o: np.ndarray, d: np.ndarray, room_min: np.ndarray, room_max: np.ndarray,
                 box_R: np.ndarray, box_c: np.ndarray, box_half: np.ndarray,
                 t_out: np.ndarray, surf_out: np.ndarray, normal_out: np.ndarray,
                 st_out: np.ndarray) -> None:
    """Per ray: the room exit (slab test from inside), then every box entry (slab test in the box
    frame from outside); keep the nearest; then the hit's facing normal and in-plane coordinates."""
    n = d.shape[0]
    n_boxes = box_c.shape[0]
    for chunk in prange((n + CHUNK - 1) // CHUNK):  # parallel over independent rays
        ol = np.empty(3)
        dl = np.empty(3)
        for r in range(chunk * CHUNK, min(n, (chunk + 1) * CHUNK)):
            ro = r if o.shape[0] > 1 else 0  # one shared origin or one per ray
            ox, oy, oz = o[ro, 0], o[ro, 1], o[ro, 2]
            t = np.inf
            face = 0
            for a in range(3):
                da = d[r, a]
                if da > 0:
                    ta = (room_max[a] - o[ro, a]) / da
                    if ta < t:
                        t = ta
                        face = 2 * a + 1
                elif da < 0:
                    ta = (room_min[a] - o[ro, a]) / da
                    if ta < t:
                        t = ta
                        face = 2 * a
            surf = face
            for b in range(n_boxes):
                for a in range(3):  # box frame: R^T (p - c)
                    ol[a] = (box_R[b, 0, a] * (ox - box_c[b, 0]) + box_R[b, 1, a] * (oy - box_c[b, 1])
                             + box_R[b, 2, a] * (oz - box_c[b, 2]))
                    dl[a] = box_R[b, 0, a] * d[r, 0] + box_R[b, 1, a] * d[r, 1] + box_R[b, 2, a] * d[r, 2]
                t_near = -np.inf
                t_far = np.inf
                near_face = 0
                miss = False
                for a in range(3):
                    h = box_half[b, a]
                    if dl[a] == 0.0:
                        if ol[a] < -h or ol[a] > h:
                            miss = True
                            break
                        continue
                    t1 = (-h - ol[a]) / dl[a]
                    t2 = (h - ol[a]) / dl[a]
                    lo_t = min(t1, t2)
                    hi_t = max(t1, t2)
                    if lo_t > t_near:
                        t_near = lo_t
                        # moving towards -axis enters through the +half face (odd index)
                        near_face = 2 * a + (1 if dl[a] < 0 else 0)
                    if hi_t < t_far:
                        t_far = hi_t
                if miss or t_near > t_far or t_near <= 1e-9 or t_near >= t:
                    continue
                t = t_near
                surf = N_ROOM_FACES + 6 * b + near_face
            t_out[r] = t
            surf_out[r] = surf
            px, py, pz = ox + t * d[r, 0], oy + t * d[r, 1], oz + t * d[r, 2]
            if surf < N_ROOM_FACES:
                face = surf
                local0, local1, local2 = px, py, pz
            else:
                b = (surf - N_ROOM_FACES) // 6
                face = (surf - N_ROOM_FACES) % 6
                qx, qy, qz = px - box_c[b, 0], py - box_c[b, 1], pz - box_c[b, 2]
                local0 = box_R[b, 0, 0] * qx + box_R[b, 1, 0] * qy + box_R[b, 2, 0] * qz
                local1 = box_R[b, 0, 1] * qx + box_R[b, 1, 1] * qy + box_R[b, 2, 1] * qz
                local2 = box_R[b, 0, 2] * qx + box_R[b, 1, 2] * qy + box_R[b, 2, 2] * qz
            axis = face // 2
            sign = 1.0 if face % 2 == 1 else -1.0
            if surf < N_ROOM_FACES:  # seen from inside the room: the normal faces inwards
                for a in range(3):
                    normal_out[r, a] = -sign if a == axis else 0.0
            else:  # outward normal of the box face, rotated to the world
                for a in range(3):
                    normal_out[r, a] = box_R[b, a, axis] * sign
            if axis == 0:
                st_out[r, 0], st_out[r, 1] = local1, local2
            elif axis == 1:
                st_out[r, 0], st_out[r, 1] = local0, local2
            else:
                st_out[r, 0], st_out[r, 1] = local0, local1


def cast_rays(scene: Scene, origin: np.ndarray, dirs: np.ndarray) -> Hits:
    """Nearest surface hit by each ray ``origin + t * dirs`` (t > 0).

    Args:
        scene: the scene; the origin must lie inside the room and outside every box.
        origin: (3,) or (N,3) world ray origins (NED metres).
        dirs: (N,3) world ray directions (any length; ``t`` is in units of that length).
    """
    dirs = np.ascontiguousarray(dirs, dtype=np.float64)
    n = dirs.shape[0]
    o = np.ascontiguousarray(np.asarray(origin, dtype=np.float64).reshape(-1, 3))
    if o.shape[0] not in (1, n):
        raise ValueError(f"origin must be (3,) or ({n},3), got {np.shape(origin)}")
    nb = len(scene.boxes)
    box_R = np.array([b.rotation() for b in scene.boxes]).reshape(nb, 3, 3)
    box_c = np.array([b.center for b in scene.boxes], dtype=np.float64).reshape(nb, 3)
    box_half = np.array([b.half for b in scene.boxes], dtype=np.float64).reshape(nb, 3)
    t = np.empty(n)
    surface = np.empty(n, dtype=np.int64)
    normal = np.empty((n, 3))
    st = np.empty((n, 2))
    _cast_kernel(o, dirs, np.asarray(scene.room_min, dtype=np.float64),
                 np.asarray(scene.room_max, dtype=np.float64), box_R, box_c, box_half,
                 t, surface, normal, st)
    return Hits(t, surface, o + t[:, None] * dirs, normal, st)  # o broadcasts when shared


@njit(cache=True, parallel=True)
def _shade_kernel(surface, t_hit, dirs, point, normal, st, focal_px, surf_mat, mat_tex, mat_tile,
                  mat_tint, mat_off, data, offset, height, width, levels, light_pos, ambient, r0,
                  out) -> None:
    n = surface.shape[0]
    bias = 2.0**MIP_BIAS
    for chunk in prange((n + CHUNK - 1) // CHUNK):  # parallel over independent rays
        rgb = np.empty(3)
        tmp = np.empty(3)
        for r in range(chunk * CHUNK, min(n, (chunk + 1) * CHUNK)):
            m = surf_mat[surface[r]]
            tile = mat_tile[m]
            ray_len = np.sqrt(dirs[r, 0] ** 2 + dirs[r, 1] ** 2 + dirs[r, 2] ** 2)
            cos_inc = abs(normal[r, 0] * dirs[r, 0] + normal[r, 1] * dirs[r, 1]
                          + normal[r, 2] * dirs[r, 2]) / ray_len
            # footprint of one pixel on the surface: distance / focal, stretched by obliquity
            footprint = t_hit[r] * ray_len / focal_px / max(cos_inc, 0.05) ** OBLIQUE_EXP * bias
            trilinear(data, offset, height, width, levels, mat_tex[m], (st[r, 0] + mat_off[m, 0]) / tile,
                      (st[r, 1] + mat_off[m, 1]) / tile, footprint / tile, rgb, tmp)
            lx = light_pos[0] - point[r, 0]
            ly = light_pos[1] - point[r, 1]
            lz = light_pos[2] - point[r, 2]
            dist = max(np.sqrt(lx * lx + ly * ly + lz * lz), 1e-9)
            lambert = (normal[r, 0] * lx + normal[r, 1] * ly + normal[r, 2] * lz) / dist
            lambert = min(max(lambert, 0.0), 1.0)
            light = ambient + (1.0 - ambient) * 1.6 * lambert * r0 * r0 / (r0 * r0 + dist * dist)
            light = min(max(light, 0.0), 1.0)
            for c in range(3):
                out[r, c] = rgb[c] * mat_tint[m, c] * light


def shade(scene: Scene, hits: Hits, dirs: np.ndarray, focal_px: float) -> np.ndarray:
    """(N,3) float32 RGB in [0, 1] of the hits of rays ``dirs`` (N,3) from a pinhole of focal
    length ``focal_px``: mip-mapped texture x tint x Lambertian point light (ambient floor)."""
    names = tuple(sorted({m.texture for m in scene.materials}))
    atlas = pack_textures(names)
    mats = scene.materials
    surf_mat = np.array(list(scene.room_materials) + [b.material for b in scene.boxes for _ in range(6)],
                        np.int64)
    r0 = 0.5 * float(np.linalg.norm(np.subtract(scene.room_max, scene.room_min)))
    out = np.empty((len(hits.t), 3), np.float64)
    _shade_kernel(hits.surface, hits.t, np.ascontiguousarray(dirs, np.float64), hits.point, hits.normal,
                  hits.st_m, float(focal_px), surf_mat,
                  np.array([names.index(m.texture) for m in mats], np.int64),
                  np.array([m.tile_m for m in mats]), np.array([m.tint for m in mats]),
                  np.array([m.offset_m for m in mats]), atlas.data, atlas.offset, atlas.height,
                  atlas.width, atlas.levels, np.asarray(scene.light_pos, np.float64),
                  float(scene.ambient), r0, out)
    return out.astype(np.float32)


def pixel_rays(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N,3) camera-frame (OpenCV) ray directions with z = 1 through pixel positions (u, v)."""
    x = (np.asarray(u, dtype=np.float64) - K[0, 2]) / K[0, 0]
    y = (np.asarray(v, dtype=np.float64) - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=1)


def _render_rays(scene: Scene, T_world_cam: np.ndarray, rays_cam: np.ndarray, focal_px: float,
                 ) -> tuple[np.ndarray, Hits]:
    R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
    # rotate without BLAS: a (N,3)@(3,3) matmul goes through threaded GEMM, several times slower
    dirs = rays_cam[:, 0:1] * R[:, 0] + rays_cam[:, 1:2] * R[:, 1] + rays_cam[:, 2:3] * R[:, 2]
    hits = cast_rays(scene, o, dirs)
    return shade(scene, hits, dirs, focal_px), hits


def render_view(scene: Scene, T_world_cam: np.ndarray, K: np.ndarray, width: int, height: int,
                rays=None) -> tuple[np.ndarray, np.ndarray]:
    """Render one view (pinhole, or any central camera through ``rays``).

    Args:
        scene: the scene.
        T_world_cam: (4,4) camera-to-world pose, OpenCV camera axes, NED world.
        K: (3,3) intrinsics; width, height: image size in pixels.
        rays: None for the pinhole ``K``, else a function ``rays(u, v) -> (N,3)`` camera-frame
            ray directions through pixel positions (a distorted camera model's inverse).
    Returns:
        rgb (H,W,3) uint8 and depth_m (H,W) float32: the ray parameter at pixel centres, which is
        z-depth for the pinhole (rays with z = 1) and range for unit rays. Pixels on a surface
        boundary are colour-supersampled (4 extra rays) so silhouettes are antialiased; depth is
        always the centre ray's.
    """
    ray_fn = (lambda uu, vv: pixel_rays(K, uu, vv)) if rays is None else rays
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    focal = float(np.sqrt(K[0, 0] * K[1, 1]))
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    u, v = u.ravel(), v.ravel()
    rgb, hits = _render_rays(scene, T_world_cam, ray_fn(u, v), focal)
    sid = hits.surface.reshape(height, width)
    edge = np.zeros((height, width), dtype=bool)
    dh = sid[1:, :] != sid[:-1, :]
    dw = sid[:, 1:] != sid[:, :-1]
    edge[1:, :] |= dh
    edge[:-1, :] |= dh
    edge[:, 1:] |= dw
    edge[:, :-1] |= dw
    idx = np.nonzero(edge.ravel())[0]
    if idx.size:
        acc = np.zeros((idx.size, 3), dtype=np.float32)
        for off in EDGE_SUPERSAMPLES:
            sub = ray_fn(u[idx] + off[0], v[idx] + off[1])
            acc += _render_rays(scene, T_world_cam, sub, focal)[0]
        rgb[idx] = acc / len(EDGE_SUPERSAMPLES)
    img = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8).reshape(height, width, 3)
    depth = hits.t.astype(np.float32).reshape(height, width)
    return img, depth
