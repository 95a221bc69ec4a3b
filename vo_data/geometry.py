"""Rigid-body and pinhole geometry, pure numpy.

Conventions (used everywhere in vo-adapt):
- ``T_a_b`` is a (4,4) float64 homogeneous transform mapping points in frame ``b`` to frame ``a``;
  ``T_a_c = T_a_b @ T_b_c``. Poses in the store are ``T_world_cam`` (camera-to-world).
- Camera axes are OpenCV's: x right, y down, z forward. The world frame is TartanAir's NED; the
  NED body axes (x forward, y right, z down) are converted to OpenCV camera axes once, at ingest,
  by :func:`ned_body_to_opencv`.
- Pixel centres sit at integer coordinates: column ``u`` in ``[0, W-1]``, row ``v`` in ``[0, H-1]``;
  a projected point is inside the image when ``-0.5 <= u < W-0.5`` and ``-0.5 <= v < H-0.5``.
- Depth is z-depth along the optical axis, in metres.
"""

from __future__ import annotations

import enum

import numpy as np
from scipy.spatial.transform import Rotation


class FlowMask(enum.IntEnum):
    """TartanAir flow-mask codes, the one definition (uint8 ``flow_mask`` in raw PNGs and stores).

    Only ``VALID`` pixels carry usable flow; every other code excludes the pixel.
    """

    VALID = 0            #: flow valid
    CROSS_OCCLUDED = 1   #: TartanAir's cross-occlusion flag
    OCCLUDED = 10        #: in view of the next frame but hidden there
    OUT_OF_VIEW = 100    #: behind the camera or outside the next image
    OVER_THRESHOLD = 200  #: valid geometry, but the flow exceeds what a uint16 flow PNG can hold


# P maps OpenCV camera coordinates to NED body coordinates:
# camera x (right) -> body y, camera y (down) -> body z, camera z (forward) -> body x.
R_BODY_CV = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def intrinsics_matrix(width: int, height: int) -> np.ndarray:
    """K of TartanAirV2's 90-degree pinhole cameras for any image size.

    fx = fy = W/2, cx = (W-1)/2, cy = (H-1)/2 (640 px gives 320 and 319.5). Returns (3,3) float64.
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    f = width / 2.0
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def intrinsics_from_values(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3,3) float64 K from its four pinhole values."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous transform(s) from rotation(s) (...,3,3) and translation(s) (...,3)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) (...,4,4): ``inv(T_a_b) = T_b_a``."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return se3(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def relative_pose(T_world_a: np.ndarray, T_world_b: np.ndarray) -> np.ndarray:
    """``T_b_a = inv(T_world_b) @ T_world_a``: maps points in frame a to frame b."""
    return invert_se3(T_world_b) @ np.asarray(T_world_a, dtype=np.float64)


def pose_from_xyz_quat(xyz: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """(N,4,4) transforms from (N,3) translations and (N,4) scalar-last quaternions."""
    R = Rotation.from_quat(np.asarray(quat_xyzw, dtype=np.float64)).as_matrix()
    return se3(R, xyz)


def xyz_quat_from_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pose_from_xyz_quat`: ((N,3) xyz, (N,4) quat_xyzw)."""
    T = np.asarray(T, dtype=np.float64)
    return T[..., :3, 3].copy(), Rotation.from_matrix(T[..., :3, :3]).as_quat()


def ned_body_to_opencv(T_world_body: np.ndarray) -> np.ndarray:
    """Camera-to-world poses with NED body axes -> the same poses with OpenCV camera axes.

    ``R_world_cv = R_world_body @ P`` with P = [[0,0,1],[1,0,0],[0,1,0]]; translation unchanged.
    """
    T = np.array(T_world_body, dtype=np.float64, copy=True)
    T[..., :3, :3] = T[..., :3, :3] @ R_BODY_CV
    return T


def opencv_to_ned_body(T_world_cam: np.ndarray) -> np.ndarray:
    """Inverse of :func:`ned_body_to_opencv` (used when writing TartanAir pose files)."""
    T = np.array(T_world_cam, dtype=np.float64, copy=True)
    T[..., :3, :3] = T[..., :3, :3] @ R_BODY_CV.T
    return T


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(H,W) float64 column and row coordinates of pixel centres."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    return u, v


def unproject(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """3D points in the camera frame of every pixel: (H,W) z-depth -> (H,W,3) float64."""
    h, w = depth_m.shape
    u, v = pixel_grid(h, w)
    z = depth_m.astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def transform_points(T_b_a: np.ndarray, points_a: np.ndarray) -> np.ndarray:
    """Apply (4,4) ``T_b_a`` to (...,3) points in frame a.

    Written out per component: a (...,3) @ (3,3) product goes through threaded BLAS, which is
    several times slower than this on a loaded machine for image-sized point sets.
    """
    R, t = T_b_a[:3, :3], T_b_a[:3, 3]
    x, y, z = points_a[..., 0], points_a[..., 1], points_a[..., 2]
    return np.stack([R[i, 0] * x + R[i, 1] * y + R[i, 2] * z + t[i] for i in range(3)], axis=-1)


def project(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of (...,3) camera points -> ((...,2) pixel uv, (...) z-depth).

    Points with z <= 0 get NaN pixel coordinates.
    """
    z = points_cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = np.where(z > 0, z, np.nan)
        u = K[0, 0] * points_cam[..., 0] / zs + K[0, 2]
        v = K[1, 1] * points_cam[..., 1] / zs + K[1, 2]
    return np.stack([u, v], axis=-1), z


def in_image(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """Boolean mask of pixel positions inside ``[-0.5, W-0.5) x [-0.5, H-0.5)`` (NaN: outside)."""
    u, v = uv[..., 0], uv[..., 1]
    with np.errstate(invalid="ignore"):
        return (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)


def rigid_flow(
    depth0_m: np.ndarray,
    K: np.ndarray,
    T_c1_c0: np.ndarray,
    depth1_m: np.ndarray | None = None,
    occlusion_rel_tol: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """Forward optical flow of a rigid scene from frame 0's depth and the relative pose.

    Every pixel's 3D point ``X_c0 = depth0 * K^-1 (u, v, 1)`` is moved into camera 1 and
    projected: ``flow = K (T_c1_c0 X_c0) - (u, v)``.

    Args:
        depth0_m: (H,W) float z-depth of frame 0, metres.
        K: (3,3) intrinsics shared by both frames.
        T_c1_c0: (4,4) maps camera-0 points into camera 1.
        depth1_m: optional (H,W) depth of frame 1 for the occlusion test: a point is occluded when
            its depth in camera 1 exceeds frame 1's depth at the (nearest) landing pixel by more
            than ``occlusion_rel_tol`` relative.
    Returns:
        flow_px (H,W,2) float32 (u then v) and flow_mask (H,W) uint8 with TartanAir codes:
        0 valid, 10 occluded, 100 out of view (behind the camera or outside the image).
    """
    h, w = depth0_m.shape
    X1 = transform_points(T_c1_c0, unproject(depth0_m, K))
    uv1, z1 = project(X1, K)
    u, v = pixel_grid(h, w)
    flow = np.stack([uv1[..., 0] - u, uv1[..., 1] - v], axis=-1)
    inside = in_image(uv1, w, h) & (z1 > 0) & np.isfinite(depth0_m)
    mask = np.full((h, w), FlowMask.OUT_OF_VIEW, dtype=np.uint8)
    mask[inside] = FlowMask.VALID
    if depth1_m is not None:
        ui = np.clip(np.rint(uv1[..., 0][inside]), 0, w - 1).astype(np.intp)
        vi = np.clip(np.rint(uv1[..., 1][inside]), 0, h - 1).astype(np.intp)
        seen = depth1_m[vi, ui].astype(np.float64)
        occluded = z1[inside] > seen * (1.0 + occlusion_rel_tol)
        m = mask[inside]
        m[occluded] = FlowMask.OCCLUDED
        mask[inside] = m
    flow = np.where(np.isfinite(flow), flow, 0.0).astype(np.float32)
    return flow, mask
