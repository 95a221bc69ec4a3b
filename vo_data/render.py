"""Re-rendering a trajectory at a higher frame rate (pure core: numpy, OpenCV, numba; no I/O).

One output frame at time ``t`` between source frames ``i`` and ``i+1`` (fraction ``a``):

1. **Pose**: translation from a cubic spline through all source positions
   (``scipy.interpolate.CubicSpline`` over the source stamps), rotation by spherical linear
   interpolation between the two neighbouring source rotations (``scipy.spatial.transform.Slerp``).
2. **Target depth**: both source depth maps are forward-splatted into the target view (nearest
   pixel, z-buffer), then 1-px cracks and background bleeding through them are closed.
3. **Backward warp**: every target pixel is unprojected with that depth, moved into each source
   camera and projected (pinhole). The source depth is read bilinearly there; it refines the target
   depth (one fixed-point step) and decides visibility: the pixel is valid in that source when the
   point lands inside the source image, in front of it, and on the surface the source sees there
   (depth test within ``depth_rel_tol``, so occluded points fail). The source RGB is sampled
   bilinearly with ``cv2.remap`` at the refined positions.
4. **Blend**: valid contributions are averaged with weights ``1-a`` and ``a`` (temporal
   proximity). Pixels valid in neither source are holes: they are filled from their neighbours
   (onion-peel average for RGB, farthest neighbour for depth, as holes are mostly disocclusions of
   background) and recorded as ``valid = False``.

Frames exactly at source stamps are the source frames, byte for byte. Flow between consecutive
output frames is the rigid flow of the rendered depth under the relative pose, with the next
frame's depth as occlusion test (:func:`rigid_flow_fast`, a compiled copy of
``geometry.rigid_flow`` checked against it in the tests).

The per-pixel loops are compiled kernels in :mod:`vo_data.render_kernels` (why: see there).
``cv2.inpaint`` costs about 8 ms per 640x640 frame however small the hole, more than the rest of
a frame, so holes (usually a few pixels) are filled by a kernel that only visits them.

Conventions: ``T_world_cam`` camera-to-world (OpenCV axes), ``K`` (3,3) shared by all frames,
pixel centres at integer coordinates, depth is z-depth in metres (see ``vo_data.geometry``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Iterator

import cv2
import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

from vo_data import geometry
from vo_data import render_kernels as kernels
from vo_data.config import check_range

#: Source stamps closer than this fraction of an output period to an output stamp are that stamp.
STAMP_SNAP_FRACTION = 1e-6


@dataclass(frozen=True)
class RenderConfig:
    """Tolerances of the depth-warp renderer.

    Attributes:
        depth_rel_tol: relative depth difference under which a warped point is taken to be the
            surface a source camera sees (visibility test), and over which a splatted pixel
            counts as lying behind its neighbours (crack closing).
        edge_rel_jump: relative depth spread over a 2x2 source patch above which the patch is a
            depth edge (sampled at the matching tap) rather than a smooth, possibly slanted
            surface (sampled bilinearly).
        crack_neighbours: a pixel is a crack when at least this many of its 8 neighbours are
            closer than it (or it is empty and they are not); it takes their mean depth.
    """

    depth_rel_tol: float = 0.03
    edge_rel_jump: float = 0.1
    crack_neighbours: int = 6

    def __post_init__(self) -> None:
        check_range("depth_rel_tol", self.depth_rel_tol, 0.0, 1.0, lo_open=True, hi_open=True)
        check_range("edge_rel_jump", self.edge_rel_jump, self.depth_rel_tol, 1.0)
        check_range("crack_neighbours", self.crack_neighbours, 1, 8)


# ----------------------------------------------------------------------------- timeline and poses

def output_timeline(stamp_s: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Output stamps every ``1/rate_hz`` s from the first source stamp to the last.

    Args:
        stamp_s: (N,) float64 strictly increasing source stamps, seconds.
        rate_hz: output rate, > 0.
    Returns:
        stamp_out (T,) float64 and source_index (T,) float64, the fractional source frame of each
        output stamp (linear in time between neighbouring source stamps). Output stamps within
        ``STAMP_SNAP_FRACTION / rate_hz`` of a source stamp are set to it exactly and get an
        integer source index, so integer rate ratios land exactly on the source frames.
    """
    stamp_s = np.asarray(stamp_s, dtype=np.float64)
    if stamp_s.ndim != 1 or len(stamp_s) == 0:
        raise ValueError(f"stamp_s must be a non-empty (N,) array, got shape {stamp_s.shape}")
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
    if len(stamp_s) > 1 and not np.all(np.diff(stamp_s) > 0):
        raise ValueError("stamp_s must be strictly increasing")
    period = 1.0 / rate_hz
    span = stamp_s[-1] - stamp_s[0]
    n_out = int(math.floor(span * rate_hz + STAMP_SNAP_FRACTION)) + 1
    stamp_out = stamp_s[0] + np.arange(n_out, dtype=np.float64) * period
    index = np.interp(stamp_out, stamp_s, np.arange(len(stamp_s), dtype=np.float64))
    nearest = np.clip(np.rint(index).astype(np.int64), 0, len(stamp_s) - 1)
    snap = np.abs(stamp_out - stamp_s[nearest]) <= STAMP_SNAP_FRACTION * period
    stamp_out[snap] = stamp_s[nearest[snap]]
    index[snap] = nearest[snap]
    return stamp_out, index


def interpolate_poses(T_world_cam: np.ndarray, stamp_s: np.ndarray,
                      stamp_out: np.ndarray, source_index: np.ndarray) -> np.ndarray:
    """Camera poses at the output stamps (cubic-spline translation, neighbour slerp rotation).

    Args:
        T_world_cam: (N,4,4) float64 source camera-to-world poses.
        stamp_s: (N,) source stamps, s.
        stamp_out, source_index: (T,) from :func:`output_timeline`.
    Returns:
        (T,4,4) float64; rows at integer source indices are exact copies of the source poses.
    """
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    out = np.empty((len(stamp_out), 4, 4))
    exact = source_index == np.floor(source_index)
    out[exact] = T_world_cam[source_index[exact].astype(np.int64)]
    if (~exact).any():
        t = stamp_out[~exact]
        position = CubicSpline(stamp_s, T_world_cam[:, :3, 3], axis=0)(t)
        rotation = Slerp(stamp_s, Rotation.from_matrix(T_world_cam[:, :3, :3]))(t)
        out[~exact] = geometry.se3(rotation.as_matrix(), position)
    return out


# ----------------------------------------------------------------------------- per-frame API

def _fxfycxcy(K: np.ndarray) -> tuple[float, float, float, float]:
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def _rt(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = np.asarray(T, dtype=np.float64)
    return np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])


def _flat32(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float32).reshape(-1)


def rigid_flow_fast(depth0_m: np.ndarray, K: np.ndarray, T_c1_c0: np.ndarray,
                    depth1_m: np.ndarray | None = None,
                    occlusion_rel_tol: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Compiled :func:`vo_data.geometry.rigid_flow`: same arguments, same results.

    Returns flow_px (H,W,2) float32 and flow_mask (H,W) uint8 (0 valid, 10 occluded, 100 out of view).
    """
    h, w = depth0_m.shape
    flow = np.empty((h, w, 2), np.float32)
    mask = np.empty((h, w), np.uint8)
    R, t = _rt(T_c1_c0)
    d1 = depth0_m if depth1_m is None else depth1_m
    kernels.rigid_flow(np.ascontiguousarray(depth0_m), h, w, *_fxfycxcy(K), R, t,
                       np.ascontiguousarray(d1).reshape(-1), depth1_m is not None,
                       float(occlusion_rel_tol), flow, mask)
    return flow, mask


def splat_target_depth(depths_m: list[np.ndarray], T_tgt_srcs: list[np.ndarray], K: np.ndarray,
                       cfg: RenderConfig = RenderConfig()) -> np.ndarray:
    """Z-buffered forward splat of source depth maps into a target view, cracks closed.

    Args:
        depths_m: source (H,W) float32 z-depths.
        T_tgt_srcs: (4,4) poses mapping each source camera's points into the target camera.
    Returns:
        (H,W) float32 target depth, ``inf`` where nothing landed.
    """
    h, w = depths_m[0].shape
    n = len(depths_m)
    depths = np.stack([_flat32(d) for d in depths_m])
    rts = [_rt(T) for T in T_tgt_srcs]
    zbufs = np.full((n, h * w), np.inf, np.float32)
    fx, fy, cx, cy = _fxfycxcy(K)
    kernels.splat_depth(depths, h, w, fx, fy, cx, cy, np.stack([r for r, _ in rts]),
                        np.stack([t for _, t in rts]), zbufs)
    out = np.empty((h, w), np.float32)
    kernels.merge_close_cracks(zbufs, h, w, float(cfg.depth_rel_tol), cfg.crack_neighbours, out)
    return out


def warp_maps(depth_tgt_m: np.ndarray, depth_src_m: np.ndarray, K: np.ndarray,
              T_src_tgt: np.ndarray, cfg: RenderConfig = RenderConfig()
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Backward warp of one source into the target view.

    Args:
        depth_tgt_m: (H,W) float32 target depth estimate (e.g. :func:`splat_target_depth`).
        depth_src_m: (H,W) float32 source depth.
        T_src_tgt: (4,4) maps target-camera points into the source camera.
    Returns:
        map_x, map_y (H,W) float32 source pixel positions (for ``cv2.remap``; -1 where invalid),
        depth (H,W) float32 refined target depth, valid (H,W) bool (inside the source image and
        visible to it).
    """
    h, w = depth_tgt_m.shape
    map_x = np.empty((h, w), np.float32)
    map_y = np.empty((h, w), np.float32)
    depth = np.empty((h, w), np.float32)
    valid = np.empty((h, w), np.bool_)
    R, t = _rt(T_src_tgt)
    kernels.backward_warp(np.ascontiguousarray(depth_tgt_m, dtype=np.float32),
                          _flat32(depth_src_m), h, w, *_fxfycxcy(K), R, t,
                          float(cfg.depth_rel_tol), float(cfg.edge_rel_jump), map_x, map_y,
                          depth, valid)
    return map_x, map_y, depth, valid


@dataclass(frozen=True)
class SourceFrame:
    """One source frame: rgb (H,W,3) uint8, depth_m (H,W) float32, T_world_cam (4,4) float64."""

    rgb: np.ndarray
    depth_m: np.ndarray
    T_world_cam: np.ndarray


@dataclass(frozen=True)
class RenderedFrame:
    """One output frame: rgb (H,W,3) uint8, depth_m (H,W) float32, valid (H,W) bool."""

    rgb: np.ndarray
    depth_m: np.ndarray
    valid: np.ndarray


def render_between(src0: SourceFrame, src1: SourceFrame, alpha: float, T_world_tgt: np.ndarray,
                   K: np.ndarray, cfg: RenderConfig = RenderConfig()) -> RenderedFrame:
    """Render the view at ``T_world_tgt`` from two source frames, ``alpha`` in [0, 1] from src0.

    Returns rgb, depth_m and valid (False at filled holes).
    """
    T_t0 = geometry.relative_pose(src0.T_world_cam, T_world_tgt)
    T_t1 = geometry.relative_pose(src1.T_world_cam, T_world_tgt)
    depth_t = splat_target_depth([src0.depth_m, src1.depth_m], [T_t0, T_t1], K, cfg)
    h, w = depth_t.shape
    warped = []
    for src, T_ts in ((src0, T_t0), (src1, T_t1)):
        mx, my, d, ok = warp_maps(depth_t, src.depth_m, K, geometry.invert_se3(T_ts), cfg)
        rgb = cv2.remap(src.rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        warped.append((rgb, ok, d))
    rgb = np.empty((h, w, 3), np.uint8)
    depth = np.empty((h, w), np.float32)
    valid = np.empty((h, w), np.bool_)
    (rgb0, ok0, d0), (rgb1, ok1, d1) = warped
    kernels.blend(np.ascontiguousarray(rgb0).reshape(h, -1), np.ascontiguousarray(rgb1).reshape(h, -1),
                  ok0, ok1, d0, d1, float(alpha), float(cfg.depth_rel_tol), rgb.reshape(h, -1),
                  depth, valid)
    if not valid.all():
        if kernels.fill_holes(rgb, depth, valid) == 0:  # nothing valid at all: a far grey wall
            rgb[...] = 128
            depth[...] = max(float(np.nanmax(src0.depth_m)), float(np.nanmax(src1.depth_m)))
    return RenderedFrame(rgb=rgb, depth_m=depth, valid=valid)


def frame_flow(depth0_m: np.ndarray, valid0: np.ndarray, T_world_c0: np.ndarray,
               depth1_m: np.ndarray, T_world_c1: np.ndarray, K: np.ndarray,
               occlusion_rel_tol: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Forward flow between two consecutive rendered frames (rigid scene).

    Pixels of frame 0 that are holes (``valid0`` False: seen by neither source, depth guessed)
    are marked occluded (code 10) unless they leave the view (100).
    Returns flow_px (H,W,2) float32 and flow_mask (H,W) uint8.
    """
    flow, mask = rigid_flow_fast(depth0_m, K, geometry.relative_pose(T_world_c0, T_world_c1),
                                 depth1_m, occlusion_rel_tol)
    mask[~valid0 & (mask == geometry.FlowMask.VALID)] = geometry.FlowMask.OCCLUDED
    return flow, mask


# ----------------------------------------------------------------------------- sequences

@dataclass(frozen=True)
class OutputFrame:
    """One frame of the re-rendered sequence, with the flow from the previous output frame to it.

    ``flow_px`` (H,W,2) float32 / ``flow_mask`` (H,W) uint8 are None for the first frame; they are
    the source's own flow when both frames are consecutive source frames.
    """

    index: int
    stamp_s: float
    source_index: float
    T_world_cam: np.ndarray
    rgb: np.ndarray
    depth_m: np.ndarray
    valid: np.ndarray
    flow_px: np.ndarray | None
    flow_mask: np.ndarray | None


def render_sequence(read_source: Callable[[int], tuple[np.ndarray, np.ndarray]],
                    read_source_flow: Callable[[int], tuple[np.ndarray, np.ndarray]],
                    stamp_s: np.ndarray, T_world_cam: np.ndarray, K: np.ndarray, rate_hz: float,
                    cfg: RenderConfig = RenderConfig()) -> Iterator[OutputFrame]:
    """Stream a trajectory re-rendered at ``rate_hz``, holding at most two source frames.

    Args:
        read_source: ``i -> (rgb (H,W,3) uint8, depth_m (H,W) float32)`` of source frame i;
            called with non-decreasing i, each at most once.
        read_source_flow: ``i -> (flow_px, flow_mask)`` of source flow i -> i+1; used only when two
            consecutive output frames are consecutive source frames (output rate = source rate).
        stamp_s: (N,) source stamps; T_world_cam: (N,4,4) source poses; K: (3,3).
    Yields:
        :class:`OutputFrame` for every output stamp of :func:`output_timeline`, in order.
    """
    stamp_out, source_index = output_timeline(stamp_s, rate_hz)
    poses = interpolate_poses(T_world_cam, stamp_s, stamp_out, source_index)
    cache: dict[int, SourceFrame] = {}

    def source(i: int) -> SourceFrame:
        if i not in cache:
            for old in [j for j in cache if j < i - 1]:
                del cache[old]
            rgb, depth = read_source(i)
            cache[i] = SourceFrame(rgb, depth, T_world_cam[i])
        return cache[i]

    def render(k: int) -> RenderedFrame:
        s = source_index[k]
        i = int(math.floor(s))
        if s == i:
            src = source(i)
            return RenderedFrame(src.rgb, src.depth_m, np.ones(src.depth_m.shape, np.bool_))
        return render_between(source(i), source(i + 1), s - i, poses[k], K, cfg)

    prev = None
    for k in range(len(stamp_out)):
        cur = render(k)
        flow = mask = None
        if prev is not None:
            s0, s1 = source_index[k - 1], source_index[k]
            if s0 == math.floor(s0) and s1 == s0 + 1:
                flow, mask = read_source_flow(int(s0))
            else:
                flow, mask = frame_flow(prev.depth_m, prev.valid, poses[k - 1], cur.depth_m,
                                        poses[k], K)
        yield OutputFrame(k, float(stamp_out[k]), float(source_index[k]), poses[k], cur.rgb,
                          cur.depth_m, cur.valid, flow, mask)
        prev = cur


def upsample_arrays(rgb: np.ndarray, depth_m: np.ndarray, flow_px: np.ndarray,
                    flow_mask: np.ndarray, T_world_cam: np.ndarray, stamp_s: np.ndarray,
                    K: np.ndarray, rate_hz: float, cfg: RenderConfig = RenderConfig()
                    ) -> dict[str, np.ndarray]:
    """In-memory re-render of a whole trajectory (tests, small data): arrays as in the store.

    Returns rgb, depth_m, valid, flow_px, flow_mask, T_world_cam, stamp_s, source_index.
    """
    frames = list(render_sequence(lambda i: (rgb[i], depth_m[i]),
                                  lambda i: (flow_px[i], flow_mask[i]),
                                  stamp_s, T_world_cam, K, rate_hz, cfg))
    h, w = depth_m.shape[1:]
    out = {
        "rgb": np.stack([f.rgb for f in frames]),
        "depth_m": np.stack([f.depth_m for f in frames]),
        "valid": np.stack([f.valid for f in frames]),
        "T_world_cam": np.stack([f.T_world_cam for f in frames]),
        "stamp_s": np.array([f.stamp_s for f in frames]),
        "source_index": np.array([f.source_index for f in frames]),
    }
    out["flow_px"] = (np.stack([f.flow_px for f in frames[1:]]) if len(frames) > 1
                      else np.zeros((0, h, w, 2), np.float32))
    out["flow_mask"] = (np.stack([f.flow_mask for f in frames[1:]]) if len(frames) > 1
                        else np.zeros((0, h, w), np.uint8))
    return out
