"""TartanAirV2 raw layout: codec round trips, channel conventions, NED poses, discovery, bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from vo_data import tartanair as ta
from vo_data.errors import UserError
from vo_data.geometry import ned_body_to_opencv, opencv_to_ned_body, relative_pose


# ----------------------------------------------------------------------------- round trips
def test_depth_round_trip_is_bit_exact(tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.05, 80.0, size=(7, 9)).astype(np.float32)
    depth[0, 0], depth[0, 1], depth[0, 2] = 0.0, 1e4, np.float32(np.finfo(np.float32).tiny)
    p = tmp_path / "d.png"
    ta.write_depth(p, depth)
    back = ta.read_depth(p)
    assert back.dtype == np.float32 and back.shape == depth.shape
    assert np.array_equal(back.view(np.uint32), depth.view(np.uint32))


def test_depth_png_byte_order_matches_the_toolkit_convention(tmp_path):
    # The OpenCV-decoded BGRA bytes are the little-endian float; Pillow sees RGBA, i.e. the float's
    # bytes 2, 1, 0, 3. Decode with Pillow independently of our reader.
    depth = np.array([[1.0, 2.5], [123.456, 0.001]], dtype=np.float32)
    p = tmp_path / "d.png"
    ta.write_depth(p, depth)
    rgba = np.asarray(Image.open(p))
    assert rgba.shape == (2, 2, 4)
    bgra = np.ascontiguousarray(rgba[..., [2, 1, 0, 3]])
    np.testing.assert_array_equal(bgra.view("<f4")[..., 0], depth)


def test_flow_round_trip_within_1_128_px(tmp_path):
    rng = np.random.default_rng(1)
    flow = rng.uniform(-511.9, 511.9, size=(6, 8, 2)).astype(np.float32)
    flow[0, 0] = (0.0, -512.0)
    mask = rng.choice([0, 1, 10, 100, 200], size=(6, 8)).astype(np.uint8)
    p = tmp_path / "000000_000001_flow.png"
    ta.write_flow_png(p, flow, mask)
    f2, m2 = ta.read_flow(p)
    assert f2.dtype == np.float32 and m2.dtype == np.uint8
    assert np.abs(f2 - flow).max() <= 1.0 / 128 + 1e-6
    np.testing.assert_array_equal(m2, mask)


def test_flow_png_channels_hand_encoded(tmp_path):
    # u = 1.5 px -> 32768 + 96; v = -2 px -> 32768 - 128; mask in the third OpenCV channel.
    p = tmp_path / "f.png"
    ta.write_flow_png(p, np.array([[[1.5, -2.0]]], np.float32), np.array([[10]], np.uint8))
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    assert raw[0, 0].tolist() == [32864, 32640, 10]
    # values beyond the encodable range are clipped, not wrapped
    ta.write_flow_png(p, np.array([[[900.0, -900.0]]], np.float32), np.array([[0]], np.uint8))
    assert cv2.imread(str(p), cv2.IMREAD_UNCHANGED)[0, 0, :2].tolist() == [65535, 0]


def test_flow_npz_reads_masks_as_codes(tmp_path):
    rng = np.random.default_rng(2)
    h, w = 5, 6
    flow = rng.normal(size=(h, w, 2)).astype(np.float32)
    fov = rng.uniform(size=(h, w)) > 0.2
    cov = rng.uniform(size=(h, w)) > 0.3
    p = tmp_path / "000000_000001_lcam_front_flow.npz"
    np.savez(p, flow_fwd=flow.transpose(2, 0, 1)[None], flow_bwd=flow.transpose(2, 0, 1)[None],
             fov_mask_fwd=fov, covisible_mask_fwd=cov, fov_mask_bwd=fov, covisible_mask_bwd=cov)
    f2, m2 = ta.read_flow(p)
    np.testing.assert_array_equal(f2, flow)
    expected = np.where(~fov, 100, np.where(~cov, 10, 0))
    np.testing.assert_array_equal(m2, expected)
    ta.write_flow_npz(tmp_path / "w.npz", flow, expected.astype(np.uint8))
    f3, m3 = ta.read_flow(tmp_path / "w.npz")
    np.testing.assert_array_equal(f3, flow)
    np.testing.assert_array_equal(m3, expected)


def test_rgb_round_trip_and_channel_order(tmp_path):
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    p = tmp_path / "000000_lcam_front.png"
    ta.write_rgb(p, rgb)
    np.testing.assert_array_equal(ta.read_rgb(p, expected_hw=(5, 7)), rgb)
    np.testing.assert_array_equal(np.asarray(Image.open(p).convert("RGB")), rgb)  # a true RGB PNG
    assert ta.png_size(p) == (5, 7)


def test_flow_png_decode_is_exact_for_every_16_bit_value():
    x = np.arange(65536, dtype=np.uint16)
    png = np.stack([x, x[::-1], x], axis=-1).reshape(256, 256, 3)
    flow, mask = ta.decode_flow_png(png)
    # (v - 32768) / 64 in float64 is exact and a multiple of 1/64 below 512: exact in float32 too
    np.testing.assert_array_equal(flow[..., 0].ravel(), (x.astype(np.float64) - 32768) / 64)
    np.testing.assert_array_equal(flow[..., 1].ravel(), (x[::-1].astype(np.float64) - 32768) / 64)
    np.testing.assert_array_equal(mask.ravel(), np.minimum(x, 255))


def test_readers_decode_into_given_buffers(tmp_path):
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)
    depth = rng.uniform(0.1, 50.0, size=(5, 7)).astype(np.float32)
    flow = (rng.integers(-900, 900, size=(5, 7, 2)) / 64).astype(np.float32)
    mask = rng.choice(np.array([0, 10, 100], np.uint8), size=(5, 7))
    ta.write_rgb(tmp_path / "r.png", rgb)
    ta.write_depth(tmp_path / "d.png", depth)
    ta.write_flow_png(tmp_path / "f.png", flow, mask)
    block_rgb, block_depth = np.zeros((2, 5, 7, 3), np.uint8), np.zeros((2, 5, 7), np.float32)
    block_flow, block_mask = np.zeros((2, 5, 7, 2), np.float32), np.zeros((2, 5, 7), np.uint8)
    ta.read_rgb(tmp_path / "r.png", (5, 7), out=block_rgb[1])
    ta.read_depth(tmp_path / "d.png", (5, 7), out=block_depth[1], finite=True)
    ta.read_flow(tmp_path / "f.png", (5, 7), out=(block_flow[1], block_mask[1]))
    np.testing.assert_array_equal(block_rgb[1], rgb)
    np.testing.assert_array_equal(block_depth[1].view(np.uint32), depth.view(np.uint32))
    np.testing.assert_array_equal(block_flow[1], flow)
    np.testing.assert_array_equal(block_mask[1], mask)
    assert not block_rgb[0].any() and not block_depth[0].any() and not block_flow[0].any()


def test_infinite_depth_is_read_unless_finite_is_required(tmp_path):
    d = np.ones((3, 4), np.float32)
    d[1, 2] = d[2, 3] = np.inf  # sky
    p = tmp_path / "inf.png"
    ta.write_depth(p, d)
    assert np.isinf(ta.read_depth(p)).sum() == 2
    _raises_naming(lambda: ta.read_depth(p, finite=True), p, "2 non-finite value(s)")
    neg = tmp_path / "neg.png"
    d[0, 0] = -np.inf
    ta.write_depth(neg, d)
    _raises_naming(lambda: ta.read_depth(neg), neg, "negative values (min -inf)")


def test_pose_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    R = Rotation.random(6, random_state=5).as_matrix()
    T = np.tile(np.eye(4), (6, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = rng.normal(scale=20, size=(6, 3))
    p = tmp_path / "pose_lcam_front.txt"
    ta.write_poses(p, T)
    back = ta.read_poses(p, expected_frames=6)
    np.testing.assert_allclose(back, T, atol=1e-14)
    assert all(len(line.split()) == 7 for line in p.read_text().splitlines())


# ----------------------------------------------------------------------------- NED -> OpenCV
def _pose_file(tmp_path, lines):
    p = tmp_path / "pose_lcam_front.txt"
    p.write_text("\n".join(lines) + "\n")
    return ned_body_to_opencv(ta.read_poses(p))


def test_pose_file_to_opencv_hand_computed(tmp_path):
    s = np.sqrt(0.5)
    T = _pose_file(tmp_path, [
        "1 2 3 0 0 0 1",                # identity attitude: looking north
        f"0 0 0 0 0 {s} {s}",           # yaw +90 deg about down: looking east
        f"0 0 0 0 {s} 0 {s}",           # pitch +90 deg about body y: nose up
    ])
    # identity: optical axis (cam z) = north, cam x (right) = east, cam y (down) = down
    np.testing.assert_allclose(T[0, :3, :3], [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(T[0, :3, 3], [1, 2, 3])
    # yaw 90: optical axis east, right = south, down = down
    np.testing.assert_allclose(T[1, :3, :3] @ [0, 0, 1], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(T[1, :3, :3] @ [1, 0, 0], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(T[1, :3, :3] @ [0, 1, 0], [0, 0, 1], atol=1e-12)
    # nose up: optical axis up (-z in NED), image-down direction points north, right stays east
    np.testing.assert_allclose(T[2, :3, :3] @ [0, 0, 1], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(T[2, :3, :3] @ [0, 1, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(T[2, :3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_opencv_pose_written_as_ned_line_hand_computed(tmp_path):
    # A camera at (1, 2, 3) looking east (optical axis +y), right = south (-x), image down = down
    # (+z) is the NED body yawed +90 degrees: the pose line must be "1 2 3 0 0 s s" (up to sign).
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = np.column_stack([[-1, 0, 0], [0, 0, 1], [0, 1, 0]])  # columns: cam x, y, z
    T_world_cam[:3, 3] = [1, 2, 3]
    p = tmp_path / "pose_lcam_front.txt"
    ta.write_poses(p, opencv_to_ned_body(T_world_cam)[None])
    vals = np.array(p.read_text().split(), float)
    np.testing.assert_allclose(vals[:3], [1, 2, 3])
    s = np.sqrt(0.5)
    q = vals[3:] * np.sign(vals[6])
    np.testing.assert_allclose(q, [0, 0, s, s], atol=1e-12)
    np.testing.assert_allclose(ned_body_to_opencv(ta.read_poses(p))[0], T_world_cam, atol=1e-12)


def test_relative_motion_from_pose_file_hand_computed(tmp_path):
    # Facing north, moving 1 m north then facing east: in camera-0 coordinates camera 1 sits 1 m
    # ahead (z = +1), so a point 1 m ahead of camera 0 is at the origin of camera 1.
    s = np.sqrt(0.5)
    T = _pose_file(tmp_path, ["0 0 0 0 0 0 1", f"1 0 0 0 0 {s} {s}"])
    T_c1_c0 = relative_pose(T[0], T[1])
    np.testing.assert_allclose(T_c1_c0 @ [0, 0, 1, 1], [0, 0, 0, 1], atol=1e-12)
    # camera-0 point (1, 0, 1) is world (north 1, east 1): 1 m ahead of camera 1, which faces east
    np.testing.assert_allclose(T_c1_c0 @ [1, 0, 1, 1], [0, 0, 1, 1], atol=1e-12)


# ----------------------------------------------------------------------------- discovery
def _make_traj(folder, frames=3, hw=(4, 5), flow_style="png", camera="lcam_front"):
    (folder / ta.image_dir(camera)).mkdir(parents=True)
    (folder / ta.depth_dir(camera)).mkdir()
    (folder / ta.flow_dir(camera)).mkdir()
    for i in range(frames):
        ta.write_rgb(folder / ta.image_dir(camera) / ta.rgb_name(i, camera), np.zeros(hw + (3,), np.uint8))
        ta.write_depth(folder / ta.depth_dir(camera) / ta.depth_name(i, camera), np.ones(hw, np.float32))
        if i + 1 < frames:
            name = ta.flow_name(i, camera, flow_style)
            f = np.zeros(hw + (2,), np.float32)
            if flow_style == "npz":
                ta.write_flow_npz(folder / ta.flow_dir(camera) / name, f, np.zeros(hw, np.uint8))
            else:
                ta.write_flow_png(folder / ta.flow_dir(camera) / name, f, np.zeros(hw, np.uint8))
    ta.write_poses(folder / ta.pose_file(camera), np.tile(np.eye(4), (frames, 1, 1)))


def test_discover_every_root_level(tmp_path):
    _make_traj(tmp_path / "EnvB" / "Data_easy" / "P001")
    _make_traj(tmp_path / "EnvB" / "Data_easy" / "P000", flow_style="png_camera")
    _make_traj(tmp_path / "EnvA" / "Data_hard" / "P000", flow_style="npz")
    (tmp_path / "EnvA" / "Data_hard" / ".P001.partial").mkdir()  # hidden: ignored
    keys = [t.key for t in ta.discover_trajectories(tmp_path)]
    assert keys == ["EnvA/Data_hard/P000", "EnvB/Data_easy/P000", "EnvB/Data_easy/P001"]
    assert [t.key for t in ta.discover_trajectories(tmp_path / "EnvB")] == keys[1:]
    assert [t.key for t in ta.discover_trajectories(tmp_path / "EnvB" / "Data_easy")] == keys[1:]
    (one,) = ta.discover_trajectories(tmp_path / "EnvA" / "Data_hard" / "P000")
    assert one.key == "EnvA/Data_hard/P000"
    assert one.frame_count() == 3 and len(one.flow_paths()) == 2
    assert one.flow_paths()[0].name == "000000_000001_lcam_front_flow.npz"
    assert one.image_size() == (4, 5) and one.validate() == 3
    t = ta.discover_trajectories(tmp_path / "EnvB" / "Data_easy" / "P000")[0]
    assert [p.name for p in t.flow_paths()] == ["000000_000001_lcam_front_flow.png",
                                                "000001_000002_lcam_front_flow.png"]
    assert [p.name for p in t.rgb_paths()] == ["000000_lcam_front.png", "000001_lcam_front.png",
                                               "000002_lcam_front.png"]


def _raises_naming(fn, path, *words):
    with pytest.raises(UserError) as e:
        fn()
    msg = str(e.value)
    assert str(path) in msg, msg
    for w in words:
        assert w in msg, msg
    assert "\n" not in msg
    return msg


def test_discovery_errors_name_the_folder(tmp_path):
    _raises_naming(lambda: ta.discover_trajectories(tmp_path / "nope"), tmp_path / "nope", "not found")
    (tmp_path / "empty").mkdir()
    _raises_naming(lambda: ta.discover_trajectories(tmp_path / "empty"), tmp_path / "empty",
                   "no TartanAirV2 trajectories")
    t = tmp_path / "E" / "Data_easy" / "P000"
    _make_traj(t)
    import shutil

    shutil.rmtree(t / "depth_lcam_front")
    _raises_naming(lambda: ta.discover_trajectories(tmp_path / "E"), t, "depth_lcam_front")
    _make_traj(tmp_path / "F" / "Data_easy" / "P000", frames=3)
    (tmp_path / "F" / "Data_easy" / "P000" / "flow_lcam_front" / "000001_000002_flow.png").unlink()
    _raises_naming(lambda: ta.discover_trajectories(tmp_path / "F"),
                   tmp_path / "F" / "Data_easy" / "P000" / "flow_lcam_front", "1 flow files", "expected 2")
    g = tmp_path / "G" / "Data_easy" / "P000"
    _make_traj(g, frames=4)
    (g / "image_lcam_front" / "000002_lcam_front.png").unlink()
    _raises_naming(lambda: ta.discover_trajectories(tmp_path / "G"), g / "image_lcam_front", "000002",
                   "missing")
    h = tmp_path / "H" / "Data_easy" / "P000"
    _make_traj(h, frames=2)
    ta.write_flow_png(h / "flow_lcam_front" / "000000_000001_lcam_front_flow.png",
                      np.zeros((4, 5, 2), np.float32), np.zeros((4, 5), np.uint8))
    _raises_naming(lambda: ta.discover_trajectories(tmp_path / "H"), h / "flow_lcam_front", "second flow")


# ----------------------------------------------------------------------------- bad input corpus
def test_bad_pngs_raise_user_errors_naming_the_file(tmp_path):
    good = tmp_path / "good.png"
    ta.write_rgb(good, np.zeros((4, 5, 3), np.uint8))
    data = good.read_bytes()
    trunc = tmp_path / "trunc.png"
    trunc.write_bytes(data[: len(data) // 2])
    _raises_naming(lambda: ta.read_rgb(trunc), trunc, "truncated")
    notpng = tmp_path / "notpng.png"
    notpng.write_text("hello, I am not an image\n")
    _raises_naming(lambda: ta.read_depth(notpng), notpng, "not a PNG")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    _raises_naming(lambda: ta.read_rgb(empty), empty, "not a PNG")
    # a complete-looking PNG with corrupt pixel data
    bad = bytearray(data)
    idat = data.index(b"IDAT")
    bad[idat + 6: idat + 14] = b"\xff" * 8
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(bytes(bad))
    _raises_naming(lambda: ta.read_rgb(corrupt), corrupt, "corrupt PNG", "CRC mismatch", "IDAT")
    _raises_naming(lambda: ta.read_rgb(tmp_path / "missing.png"), tmp_path / "missing.png", "not found")


def test_wrong_channels_and_sizes(tmp_path):
    rgb = tmp_path / "rgb.png"
    ta.write_rgb(rgb, np.zeros((4, 5, 3), np.uint8))
    _raises_naming(lambda: ta.read_depth(rgb), rgb, "3 channel", "expected 4")
    _raises_naming(lambda: ta.read_rgb(rgb, expected_hw=(8, 5)), rgb, "5x4", "expected 5x8")
    d = tmp_path / "d.png"
    ta.write_depth(d, np.ones((4, 5), np.float32))
    _raises_naming(lambda: ta.read_depth(d, expected_hw=(4, 6)), d, "expected 6x4")
    gray16 = tmp_path / "gray16.png"
    cv2.imwrite(str(gray16), np.zeros((4, 5), np.uint16))
    _raises_naming(lambda: ta.read_rgb(gray16), gray16, "1 channel")
    _raises_naming(lambda: ta.read_flow(gray16), gray16, "1 channel", "expected 3")
    flow4 = tmp_path / "flow4.png"
    cv2.imwrite(str(flow4), np.zeros((4, 5, 4), np.uint16))
    _raises_naming(lambda: ta.read_flow(flow4), flow4, "4 channel")
    _raises_naming(lambda: ta.read_flow(rgb), rgb, "uint8")  # 8-bit flow PNG
    nan_depth = tmp_path / "nan.png"
    ta.write_depth(nan_depth, np.full((2, 2), np.nan, np.float32))
    _raises_naming(lambda: ta.read_depth(nan_depth), nan_depth, "NaN")


def test_bad_npz_flow(tmp_path):
    p = tmp_path / "a_flow.npz"
    np.savez(p, something=np.zeros(3))
    _raises_naming(lambda: ta.read_flow(p), p, "flow_fwd")
    q = tmp_path / "b_flow.npz"
    np.savez(q, flow_fwd=np.zeros((1, 3, 4, 5), np.float32))
    _raises_naming(lambda: ta.read_flow(q), q, "2 flow channels")
    r = tmp_path / "c_flow.npz"
    r.write_bytes(b"PK\x03\x04 garbage")
    _raises_naming(lambda: ta.read_flow(r), r, "npz")


@pytest.mark.parametrize("lines, words", [
    (["0 0 0 0 0 0 1", "0 0 0 0 0 1"], [":2:", "6 column", "expected 7"]),
    (["0 0 0 0 0 0 1 5"], [":1:", "8 column"]),
    (["0 nan 0 0 0 0 1"], [":1:", "NaN"]),
    (["0 0 0 0 0 0 abc"], [":1:", "non-number"]),
    (["0 0 0 0 0 0 1", "0 0 0 0 0 0 1.01"], [":2:", "quaternion norm", "1.01"]),
    (["0 0 0 0 0 0 0"], [":1:", "quaternion norm"]),
    ([""], ["empty"]),
])
def test_bad_pose_rows(tmp_path, lines, words):
    p = tmp_path / "pose_lcam_front.txt"
    p.write_text("\n".join(lines) + "\n")
    _raises_naming(lambda: ta.read_poses(p), p, *words)


def test_pose_count_and_tolerated_quaternion_norm(tmp_path):
    p = tmp_path / "pose_lcam_front.txt"
    p.write_text("0 0 0 0 0 0 1.0005\n0 0 0 0 0 0 1\n")
    T = ta.read_poses(p)  # within 1e-3 of unit norm: accepted and normalised
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-15)
    _raises_naming(lambda: ta.read_poses(p, expected_frames=3), p, "2 pose rows", "3 frames")
