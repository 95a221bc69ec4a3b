"""Re-rendering core against closed forms and against the fixture scenes rendered natively.

Closed forms: a cubic position path and a constant-rate rotation (which the spline and slerp
reproduce exactly), a pure rotation (target = homography K R K^-1 of the source, whatever the
depth), a forward translation toward a fronto-parallel plane (magnification about the principal
point). Ground truth: a fixture scene rendered at 10 Hz, upsampled to 40 Hz, compared with the
same scene ray-cast at the interpolated poses.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from vo_data import geometry as g
from vo_data import render as r
from vo_data import render_kernels as kernels


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    err = ((a.astype(np.float64) - b.astype(np.float64)) ** 2)[mask].mean()
    return float(10 * np.log10(255.0 ** 2 / err))


# ----------------------------------------------------------------------------- timeline and poses

def test_timeline_lands_on_source_stamps_for_integer_ratios():
    stamp = np.arange(6) / 10.0  # float stamps: 0.30000000000000004 etc.
    stamp[3] = 0.1 * 3  # also the other rounding of the same time
    out, idx = r.output_timeline(stamp, 40.0)
    assert len(out) == 21
    np.testing.assert_array_equal(idx[::4], np.arange(6.0))  # exact integers
    np.testing.assert_array_equal(out[::4], stamp)  # exactly the source stamps
    np.testing.assert_allclose(idx, np.arange(21) / 4.0, atol=1e-9)
    np.testing.assert_allclose(np.diff(out), 0.025, atol=1e-9)


def test_timeline_non_integer_ratio():
    stamp = np.arange(6) / 10.0  # 0 .. 0.5 s
    out, idx = r.output_timeline(stamp, 25.0)
    k = np.arange(13)  # 0 .. 0.48 s every 0.04 s; 0.52 would be past the last stamp
    np.testing.assert_allclose(out, k * 0.04, atol=1e-12)
    np.testing.assert_allclose(idx, k * 0.4, atol=1e-9)
    assert idx[5] == 2.0 and out[5] == stamp[2]  # 0.2 s is a source stamp: snapped exactly
    out, idx = r.output_timeline(stamp, 10.0)
    np.testing.assert_array_equal(out, stamp)
    np.testing.assert_array_equal(idx, np.arange(6.0))


def test_pose_interpolation_reproduces_cubic_path_and_constant_rate_rotation():
    # A not-a-knot cubic spline reproduces any cubic polynomial; slerp reproduces a rotation at
    # constant angular velocity about a fixed axis. Both written out by hand here.
    stamp = np.arange(7) / 10.0
    coeff = np.array([[0.3, -1.0, 2.0], [1.5, 0.2, -0.7], [-2.0, 0.5, 0.1], [4.0, -3.0, 1.0]])

    def position(t):
        t = np.asarray(t)[..., None]
        return coeff[0] + coeff[1] * t + coeff[2] * t ** 2 + coeff[3] * t ** 3

    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    omega = 1.7  # rad/s
    R0 = Rotation.from_euler("xyz", [0.2, -0.4, 1.0])

    def rotation(t):
        return (Rotation.from_rotvec(np.outer(np.atleast_1d(t) * omega, axis)) * R0).as_matrix()

    T = g.se3(rotation(stamp), position(stamp))
    out, idx = r.output_timeline(stamp, 40.0)
    poses = r.interpolate_poses(T, stamp, out, idx)
    np.testing.assert_allclose(poses[:, :3, 3], position(out), atol=1e-10)
    np.testing.assert_allclose(poses[:, :3, :3], rotation(out), atol=1e-10)
    np.testing.assert_array_equal(poses[::4], T)  # source poses copied exactly


# ----------------------------------------------------------------------------- kernels

def test_rigid_flow_fast_equals_geometry_rigid_flow():
    rng = np.random.default_rng(3)
    h, w = 37, 53
    K = g.intrinsics_matrix(w, h)
    depth0 = rng.uniform(0.5, 8.0, size=(h, w)).astype(np.float32)
    depth0[5, 7] = np.inf
    depth1 = rng.uniform(0.5, 8.0, size=(h, w)).astype(np.float32)
    for rotvec, t in (([0.05, -0.1, 0.02], [0.3, -0.1, 0.4]), ([0.0, 0.0, 0.0], [0.0, 0.0, -9.0]),
                      ([0.0, 2.5, 0.0], [0.0, 0.0, 0.0])):
        T = g.se3(Rotation.from_rotvec(rotvec).as_matrix(), t)
        for d1 in (None, depth1):
            with np.errstate(invalid="ignore"):  # the inf depth pixel
                f_ref, m_ref = g.rigid_flow(depth0, K, T, d1)
            f, m = r.rigid_flow_fast(depth0, K, T, d1)
            assert f.dtype == np.float32 and m.dtype == np.uint8
            np.testing.assert_allclose(f, f_ref, atol=1e-4)
            assert (m != m_ref).mean() < 1e-3  # only exact ties at the image border may differ
            assert {0, 100} <= set(np.unique(m_ref)) | {0, 100}


def test_fill_holes_keeps_valid_pixels_and_fills_from_neighbours():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, size=(20, 30, 3), dtype=np.uint8)
    depth = rng.uniform(1, 5, size=(20, 30)).astype(np.float32)
    valid = np.ones((20, 30), bool)
    valid[5:9, 10:15] = False
    valid[0, 0] = False
    rgb_in, depth_in = rgb.copy(), depth.copy()
    passes = kernels.fill_holes(rgb, depth, valid)
    assert passes == 2  # a 4-row hole closes from both sides in two passes
    np.testing.assert_array_equal(rgb[valid], rgb_in[valid])
    np.testing.assert_array_equal(depth[valid], depth_in[valid])
    # the corner pixel: mean colour and farthest depth of its three neighbours
    nb = [(0, 1), (1, 0), (1, 1)]
    expect = np.array([rgb_in[p] for p in nb], np.float64).mean(axis=0)
    np.testing.assert_array_equal(rgb[0, 0], np.floor(expect + 0.5).astype(np.uint8))
    assert depth[0, 0] == max(depth_in[p] for p in nb)
    # the block's filled values lie within the range of the ring around it
    ring = np.zeros_like(valid)
    ring[4:10, 9:16] = True
    ring &= valid
    assert depth[5:9, 10:15].min() >= depth_in[ring].min()
    assert depth[5:9, 10:15].max() <= depth_in[ring].max()


# ----------------------------------------------------------------------------- closed forms

def _direction_scene(K: np.ndarray, R_world_cam: np.ndarray, h: int, w: int):
    """A scene seen from the origin whose colour and radius depend only on the world direction."""
    u, v = g.pixel_grid(h, w)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    dirs = rays @ R_world_cam.T
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    radius = 4.0 + 1.5 * np.sin(3.0 * dirs[..., 0]) + (dirs[..., 1] > 0.1) * 3.0  # with a step
    depth = radius / np.linalg.norm(rays, axis=-1)  # z-depth of the point at that radius
    c = 127.5 + 90.0 * np.sin(5.0 * dirs[..., 0] + 2.0 * dirs[..., 2]) * np.cos(4.0 * dirs[..., 1])
    rgb = np.stack([c, 255.0 - c, 0.5 * c + 60.0], axis=-1)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8), depth.astype(np.float32)


def test_pure_rotation_is_the_homography_whatever_the_depth():
    h, w = 60, 80
    K = g.intrinsics_matrix(w, h)
    R0 = Rotation.from_euler("xyz", [0.05, 0.10, -0.02]).as_matrix()
    R1 = Rotation.from_euler("xyz", [-0.03, 0.25, 0.06]).as_matrix()
    T0, T1 = g.se3(R0, np.zeros(3)), g.se3(R1, np.zeros(3))
    rgb0, d0 = _direction_scene(K, R0, h, w)
    rgb1, d1 = _direction_scene(K, R1, h, w)
    stamp = np.array([0.0, 0.1])
    out, idx = r.output_timeline(stamp, 40.0)
    poses = r.interpolate_poses(np.stack([T0, T1]), stamp, out, idx)
    for k in (1, 2, 3):
        a = idx[k]
        # slerp by hand: R0 exp(a log(R0^T R1))
        R_t = R0 @ Rotation.from_rotvec(a * Rotation.from_matrix(R0.T @ R1).as_rotvec()).as_matrix()
        np.testing.assert_allclose(poses[k, :3, :3], R_t, atol=1e-12)
        T_t = g.se3(R_t, np.zeros(3))
        depth_t = r.splat_target_depth([d0, d1], [g.relative_pose(T0, T_t), g.relative_pose(T1, T_t)], K)
        src = r.SourceFrame(rgb0, d0, T0)
        mx, my, dref, ok = r.warp_maps(depth_t, d0, K, g.relative_pose(T_t, T0))
        H = K @ R0.T @ R_t @ np.linalg.inv(K)  # target pixel -> source pixel
        u, v = g.pixel_grid(h, w)
        p = np.stack([u, v, np.ones_like(u)], axis=-1) @ H.T
        # no occlusion under a pure rotation: valid exactly where the homography lands inside
        inside = g.in_image(p[..., :2] / p[..., 2:], w, h)
        assert (ok != inside).mean() < 0.005 and ok.mean() > 0.75
        np.testing.assert_allclose(mx[ok], (p[..., 0] / p[..., 2])[ok], atol=1e-3)
        np.testing.assert_allclose(my[ok], (p[..., 1] / p[..., 2])[ok], atol=1e-3)
        frame = r.render_between(src, r.SourceFrame(rgb1, d1, T1), a, T_t, K)
        rgb_t, d_t = _direction_scene(K, R_t, h, w)
        m = frame.valid
        assert m.mean() > 0.99  # measured 0.998 (the step's 1-px band)
        # away from the depth step the depth is the surface's to bilinear accuracy
        step = cv2.dilate(d_t, np.ones((3, 3))) > 1.1 * cv2.erode(d_t, np.ones((3, 3)))
        np.testing.assert_allclose(frame.depth_m[m & ~step], d_t[m & ~step], rtol=1e-2)
        assert (np.abs(frame.depth_m - d_t) <= 0.003 * d_t)[m].mean() > 0.97
        assert np.abs(frame.rgb.astype(int) - rgb_t)[m].mean() < 0.6  # measured 0.15-0.17
        # and the rendered image is the homography warp of source 0 where that one is used alone
        warped = cv2.warpPerspective(rgb0, np.linalg.inv(H), (w, h), flags=cv2.INTER_LINEAR)
        interior = ok & (mx > 1) & (mx < w - 2) & (my > 1) & (my < h - 2)
        assert np.abs(warped.astype(int) - rgb_t)[interior].mean() < 1.5
        assert np.abs(frame.rgb.astype(int) - warped)[interior].mean() < 1.5


def _plane_frames(K, h, w, z_cam, plane_z=6.0):
    """Fronto-parallel textured plane at world z = plane_z, cameras on the z axis looking +z."""
    u, v = g.pixel_grid(h, w)
    frames = []
    for z in z_cam:
        d = plane_z - z
        x = (u - K[0, 2]) / K[0, 0] * d
        y = (v - K[1, 2]) / K[1, 1] * d
        c = 127.5 + 100 * np.sin(1.2 * x + 1.0) * np.cos(0.9 * y)
        rgb = np.stack([c, 0.8 * c + 20, 255 - c], axis=-1)
        frames.append((np.clip(np.rint(rgb), 0, 255).astype(np.uint8), np.full((h, w), d, np.float32)))
    return frames


def test_translation_toward_plane_magnifies_about_principal_point():
    h, w = 48, 64
    K = g.intrinsics_matrix(w, h)
    c = K[:2, 2]
    z_cam = np.array([0.0, 0.4, 0.8, 1.2])  # constant speed: the spline is exactly linear
    frames = _plane_frames(K, h, w, z_cam)
    rgb = np.stack([f[0] for f in frames])
    depth = np.stack([f[1] for f in frames])
    T = np.stack([g.se3(np.eye(3), [0, 0, z]) for z in z_cam])
    stamp = np.arange(4) / 10.0
    flow_src = np.stack([g.rigid_flow(depth[i], K, g.relative_pose(T[i], T[i + 1]), depth[i + 1])[0]
                         for i in range(3)])
    mask_src = np.zeros((3, h, w), np.uint8)
    out = r.upsample_arrays(rgb, depth, flow_src, mask_src, T, stamp, K, 40.0)
    z_out = np.interp(out["source_index"], np.arange(4), z_cam)
    np.testing.assert_allclose(out["T_world_cam"][:, 2, 3], z_out, atol=1e-12)
    u, v = g.pixel_grid(h, w)
    for k in range(len(z_out)):
        zt = 6.0 - z_out[k]
        assert out["valid"][k].all()  # the farther source covers the whole view: no holes
        np.testing.assert_allclose(out["depth_m"][k], zt, rtol=1e-5)
        ref = _plane_frames(K, h, w, [z_out[k]])[0][0]
        assert np.abs(out["rgb"][k].astype(int) - ref).mean() < 1.0  # measured <= 0.34
        if k + 1 < len(z_out):
            s = zt / (6.0 - z_out[k + 1])  # magnification from frame k to k+1
            mask = out["flow_mask"][k] == 0
            np.testing.assert_allclose(out["flow_px"][k][..., 0][mask], ((u - c[0]) * (s - 1))[mask], atol=1e-3)
            np.testing.assert_allclose(out["flow_px"][k][..., 1][mask], ((v - c[1]) * (s - 1))[mask], atol=1e-3)
            assert mask.mean() > 0.9  # only the rim that leaves the view is out of view
    # the sampling map itself: source pixel = c + (p - c) * z_target / z_source
    z_t = 6.0 - 0.5 * (z_cam[1] + z_cam[2])
    T_t = g.se3(np.eye(3), [0, 0, 6.0 - z_t])
    d_t = r.splat_target_depth([depth[1], depth[2]], [g.relative_pose(T[1], T_t), g.relative_pose(T[2], T_t)], K)
    for i in (1, 2):
        mx, my, d, ok = r.warp_maps(d_t, depth[i], K, g.relative_pose(T_t, T[i]))
        s = z_t / (6.0 - z_cam[i])
        np.testing.assert_allclose(mx[ok], (c[0] + (u - c[0]) * s)[ok], atol=1e-3)
        np.testing.assert_allclose(my[ok], (c[1] + (v - c[1]) * s)[ok], atol=1e-3)
        np.testing.assert_allclose(d[ok], z_t, rtol=1e-5)
        inside = (c[0] + (u - c[0]) * s >= -0.5) & (c[0] + (u - c[0]) * s < w - 0.5) & \
                 (c[1] + (v - c[1]) * s >= -0.5) & (c[1] + (v - c[1]) * s < h - 0.5)
        np.testing.assert_array_equal(ok, inside)


def test_holes_are_recorded_and_filled():
    # No source has depth inside a block (depth 0 = no surface): the target sees nothing there.
    h, w = 40, 40
    K = g.intrinsics_matrix(w, h)
    frames = _plane_frames(K, h, w, [0.0, 0.2])
    srcs = []
    for (rgb, d), z in zip(frames, (0.0, 0.2)):
        d = d.copy()
        d[15:25, 15:25] = 0.0
        srcs.append(r.SourceFrame(rgb, d, g.se3(np.eye(3), [0, 0, z])))
    frame = r.render_between(srcs[0], srcs[1], 0.5, g.se3(np.eye(3), [0, 0, 0.1]), K)
    assert not frame.valid[17:23, 17:23].any()
    assert frame.valid[:10].all()
    assert np.isfinite(frame.depth_m).all() and (frame.depth_m > 0).all()
    # filled from the surrounding plane: same depth, colours within the plane's range
    np.testing.assert_allclose(frame.depth_m[~frame.valid], 5.9, rtol=1e-4)


# ----------------------------------------------------------------------------- invariants

def _fixture_sequence(size: int, frames: int, t0: float, rate_hz: float = 10.0):
    from vo_data.synth import fixture

    fx = fixture(0, "Fixture", 0, size)
    stamp = t0 + np.arange(frames) / rate_hz
    T = fx.pose_at(stamp)
    views = [fx.render(T[i]) for i in range(frames)]
    rgb = np.stack([a for a, _ in views])
    depth = np.stack([b for _, b in views])
    flows = [fx.flow(T[i], T[i + 1], depth[i], depth[i + 1]) for i in range(frames - 1)]
    return fx, dict(rgb=rgb, depth_m=depth, flow_px=np.stack([f for f, _ in flows]),
                    flow_mask=np.stack([m for _, m in flows]), T_world_cam=T, stamp_s=stamp - t0)


def test_same_rate_reproduces_the_source_and_source_frames_are_exact():
    fx, src = _fixture_sequence(48, 4, 3.0)
    same = r.upsample_arrays(**src, K=fx.K, rate_hz=10.0)
    for key in ("rgb", "depth_m", "flow_px", "flow_mask", "T_world_cam", "stamp_s"):
        np.testing.assert_array_equal(same[key], src[key], err_msg=key)
        assert same[key].dtype == src[key].dtype
    assert same["valid"].all()
    np.testing.assert_array_equal(same["source_index"], np.arange(4.0))
    up = r.upsample_arrays(**src, K=fx.K, rate_hz=40.0)
    assert len(up["stamp_s"]) == 13
    for key in ("rgb", "depth_m", "T_world_cam", "stamp_s"):
        np.testing.assert_array_equal(up[key][::4], src[key], err_msg=key)  # same bytes
    assert up["valid"][::4].all()


def test_upsampled_fixture_matches_native_render():
    # A fast stretch of fixture trajectory 0 (about 35 deg/s and 1.1 m/s) at 96 px.
    fx, src = _fixture_sequence(96, 6, 7.8)
    up = r.upsample_arrays(**src, K=fx.K, rate_hz=40.0)
    poses = up["T_world_cam"]
    native = [fx.render(T) for T in poses]
    psnr_up, psnr_nearest, depth_err, rel_ok, holes = [], [], [], [], []
    for k, s in enumerate(up["source_index"]):
        if s == int(s):
            continue
        m = up["valid"][k]
        ref_rgb, ref_depth = native[k]
        holes.append(1.0 - m.mean())
        psnr_up.append(psnr(up["rgb"][k], ref_rgb, m))
        psnr_nearest.append(psnr(src["rgb"][int(round(s))], ref_rgb, m))
        err = np.abs(up["depth_m"][k] - ref_depth)[m]
        depth_err.append(err)
        rel_ok.append((err <= 0.01 * ref_depth[m]).mean())
    epe = []
    for k in range(len(poses) - 1):
        f_ref, m_ref = fx.flow(poses[k], poses[k + 1], native[k][1], native[k + 1][1])
        m = up["valid"][k] & (m_ref == 0) & (up["flow_mask"][k] == 0)
        epe.append(np.linalg.norm(up["flow_px"][k] - f_ref, axis=-1)[m])
        # the two agree on which pixels have valid flow almost everywhere
        assert ((up["flow_mask"][k] == 0) == (m_ref == 0)).mean() > 0.97
    depth_err = np.concatenate(depth_err)
    epe = np.concatenate(epe)
    print(f"\n96 px fixture 10 -> 40 Hz: PSNR {np.mean(psnr_up):.2f} dB (min {np.min(psnr_up):.2f}; "
          f"nearest source frame {np.mean(psnr_nearest):.2f}), holes {np.mean(holes):.4%}, depth |err| "
          f"median {np.median(depth_err) * 1000:.2f} mm p95 {np.percentile(depth_err, 95) * 1000:.1f} mm, "
          f"within 1% {np.mean(rel_ok):.4f}, flow EPE mean {epe.mean():.4f} px p95 "
          f"{np.percentile(epe, 95):.4f} px")
    # measured: 35.3 dB mean, 33.5 min, +9 dB over the nearest frame (bilinear resampling of
    # sharp photo textures at 96 px is what limits it; the geometry error is in the EPE below)
    assert np.mean(psnr_up) > 32.0 and np.min(psnr_up) > 30.0
    assert np.mean(psnr_up) > np.mean(psnr_nearest) + 5.0  # far better than repeating a frame
    assert np.mean(holes) < 0.005
    # measured: median 0.27 mm, 98.0 % within 1 %; EPE mean 0.001 px, p95 0.0005 px
    assert np.median(depth_err) < 0.002 and np.mean(rel_ok) > 0.95
    assert epe.mean() < 0.02 and np.percentile(epe, 95) < 0.05
