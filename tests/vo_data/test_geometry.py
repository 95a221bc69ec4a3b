"""Geometry invariants and hand-computed NED -> OpenCV cases."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vo_data import geometry as g


def test_intrinsics_scale_with_size():
    K = g.intrinsics_matrix(640, 640)
    assert K[0, 0] == 320 and K[1, 1] == 320 and K[0, 2] == 319.5 and K[1, 2] == 319.5
    K = g.intrinsics_matrix(64, 48)
    assert K[0, 0] == 32 and K[0, 2] == 31.5 and K[1, 2] == 23.5


def test_ned_identity_pose_looks_along_north():
    # Body at the origin with identity attitude: body x = north. The camera's optical axis
    # (OpenCV z) must point north, its x axis east (body y), its y axis down (body z).
    T = g.ned_body_to_opencv(np.eye(4))
    R = T[:3, :3]
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0])
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1])


def test_ned_yaw_90_looks_east():
    # Yaw +90 deg about NED z (down) turns the nose from north to east.
    q = Rotation.from_euler("z", 90, degrees=True).as_quat()
    T_wb = g.pose_from_xyz_quat(np.array([[1.0, 2.0, 3.0]]), q[None])[0]
    T = g.ned_body_to_opencv(T_wb)
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [0, 1, 0], atol=1e-12)  # forward = east
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [-1, 0, 0], atol=1e-12)  # right = south
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    np.testing.assert_allclose(g.opencv_to_ned_body(T), T_wb, atol=1e-12)


def test_invert_and_relative_pose():
    rng = np.random.default_rng(0)
    R = Rotation.random(5, random_state=1).as_matrix()
    T = g.se3(R, rng.normal(size=(5, 3)))
    np.testing.assert_allclose(T @ g.invert_se3(T), np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    T_b_a = g.relative_pose(T[0], T[1])
    p_a = rng.normal(size=3)
    p_world = g.transform_points(T[0], p_a)
    np.testing.assert_allclose(g.transform_points(T_b_a, p_a), g.transform_points(g.invert_se3(T[1]), p_world))


def test_project_unproject_roundtrip():
    rng = np.random.default_rng(2)
    K = g.intrinsics_matrix(40, 30)
    depth = rng.uniform(0.5, 10, size=(30, 40))
    uv, z = g.project(g.unproject(depth, K), K)
    u, v = g.pixel_grid(30, 40)
    np.testing.assert_allclose(uv[..., 0], u, atol=1e-9)
    np.testing.assert_allclose(uv[..., 1], v, atol=1e-9)
    np.testing.assert_allclose(z, depth)


def test_rigid_flow_pure_translation_sideways_on_plane():
    # Fronto-parallel plane at depth d, camera moves +x by b: every pixel shifts by -f b / d.
    K = g.intrinsics_matrix(32, 32)
    d, b = 4.0, 0.5
    T_w_c0 = np.eye(4)
    T_w_c1 = g.se3(np.eye(3), [b, 0, 0])
    flow, mask = g.rigid_flow(np.full((32, 32), d), K, g.relative_pose(T_w_c0, T_w_c1))
    inside = mask == 0
    np.testing.assert_allclose(flow[..., 0][inside], -K[0, 0] * b / d, atol=1e-5)
    np.testing.assert_allclose(flow[..., 1], 0, atol=1e-6)
    # the columns whose target leaves the image on the left are out of view
    assert (mask[:, :2] == g.FlowMask.OUT_OF_VIEW).all() and inside[:, 3:].all()


def test_rigid_flow_occlusion_against_next_depth():
    K = g.intrinsics_matrix(16, 16)
    depth0 = np.full((16, 16), 5.0)
    depth1 = depth0.copy()
    depth1[4:8, 4:8] = 1.0  # something appeared in front in frame 1
    _, mask = g.rigid_flow(depth0, K, np.eye(4), depth1_m=depth1)
    assert (mask[4:8, 4:8] == g.FlowMask.OCCLUDED).all()
    assert (mask[:4] == 0).all()


@pytest.mark.parametrize("z", [-1.0, 0.0])
def test_points_behind_camera_are_out_of_view(z):
    uv, _ = g.project(np.array([[0.1, 0.2, z]]), g.intrinsics_matrix(8, 8))
    assert not g.in_image(uv, 8, 8).any()
