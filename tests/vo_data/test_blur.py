"""Motion blur from flow: identities, closed-form edge ramps, conserved mean, exposure motion."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vo_data.blur import (
    MAX_TAP_SPACING_PX,
    exposure_motion,
    fill_invalid,
    invert_flow,
    motion_blur,
    motion_blur_linear,
    tap_count,
)

GAMMA = 2.2


def _decode(u8: np.ndarray) -> np.ndarray:
    return (u8.astype(np.float64) / 255.0) ** GAMMA


def _random_image(shape, seed=0):
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def _const_flow(h, w, u, v):
    flow = np.empty((h, w, 2), np.float32)
    flow[..., 0] = u
    flow[..., 1] = v
    return flow


@pytest.mark.parametrize("shape", [(32, 40), (32, 40, 3)])
def test_zero_motion_or_zero_exposure_is_identity(shape):
    img = _random_image(shape)
    h, w = shape[:2]
    assert np.array_equal(motion_blur(img, np.zeros((h, w, 2), np.float32)), img)
    flow = _const_flow(h, w, 7.3, -2.1)
    motion = exposure_motion(flow, flow, None, None, exposure_s=0.0, rate_hz=10.0)
    assert not motion.any()
    assert np.array_equal(motion_blur(img, motion), img)


def test_pixels_without_motion_keep_their_bytes():
    img = _random_image((40, 48, 3), seed=1)
    motion = np.zeros((40, 48, 2), np.float32)
    motion[:, 24:, 0] = 5.0
    out = motion_blur(img, motion)
    assert np.array_equal(out[:, :24], img[:, :24])
    assert not np.array_equal(out[:, 30:], img[:, 30:])


@pytest.mark.parametrize("d_px", [0.05, 0.3, 4.2])  # 0.05: two taps
def test_rgb_blur_is_per_channel_and_tiles_agree_with_one_tap_count(d_px):
    rng = np.random.default_rng(4)
    linear = rng.random((37, 45, 3), dtype=np.float32)
    motion = (rng.standard_normal((37, 45, 2)) * d_px).astype(np.float32)
    ref = motion_blur_linear(linear, motion, tile_px=10)
    for c in range(3):
        assert np.array_equal(motion_blur_linear(np.ascontiguousarray(linear[..., c]), motion, tile_px=10),
                              ref[..., c])
    # One tile (every pixel at the count of the fastest one) and 10 px tiles (each its own count):
    # two trapezoidal quadratures of the same integral, taps under half a pixel apart in both.
    whole = motion_blur_linear(linear, motion, tile_px=64)
    assert np.abs(whole - ref).max() < 0.04 and np.abs(whole - ref).mean() < 0.003


def test_slow_tiles_take_fewer_taps_and_keep_their_pixels():
    # Left tile still, right tile moving: the still tile is a copy (1 tap), however fast the other.
    linear = np.random.default_rng(5).random((16, 32), dtype=np.float32)
    motion = np.zeros((16, 32, 2), np.float32)
    motion[:, 16:, 0] = 9.0
    out = motion_blur_linear(linear, motion, tile_px=16)
    assert np.array_equal(out[:, :16], linear[:, :16])
    assert not np.allclose(out[:, 20:], linear[:, 20:])


def test_tap_count_is_minimal_under_half_pixel_spacing():
    for length in [0.01, 0.3, 0.5, 0.99, 1.0, 6.3, 12.5, 100.0]:
        n = tap_count(length)
        assert length / (n - 1) < MAX_TAP_SPACING_PX
        assert n == 2 or length / (n - 2) >= MAX_TAP_SPACING_PX
    assert tap_count(0.0) == 1


def _ramp_profile(x, edge_left, d, lo, hi):
    """Closed-form mean over [x - d/2, x + d/2] of the bilinear step lo -> hi on [edge_left, edge_left + 1]."""
    def prim(u):  # antiderivative of clip(u, 0, 1)
        return np.where(u < 0, 0.0, np.where(u <= 1, 0.5 * u * u, u - 0.5))
    return lo + (hi - lo) * (prim(x + d / 2 - edge_left) - prim(x - d / 2 - edge_left)) / d


@pytest.mark.parametrize("d_px", [0.3, 1.0, 3.0, 6.3, 12.55])
def test_step_edge_gives_closed_form_linear_ramp(d_px):
    h, w, lo_u8, hi_u8 = 6, 64, 40, 200
    img = np.full((h, w), lo_u8, np.uint8)
    img[:, 32:] = hi_u8
    rate_hz, exposure_s = 10.0, 0.0125
    flow = _const_flow(h, w, d_px / (exposure_s * rate_hz), 0.0)  # px per frame interval
    motion = exposure_motion(None, flow, None, None, exposure_s, rate_hz)
    np.testing.assert_allclose(motion[..., 0], d_px, rtol=1e-6)
    lo, hi = _decode(np.uint8(lo_u8)), _decode(np.uint8(hi_u8))
    expected = _ramp_profile(np.arange(w, dtype=np.float64), 31.0, d_px, lo, hi)
    # Error budget: trapezoidal rule over a kinked ramp (slope jump (hi-lo) per px, spacing s):
    # (hi-lo) s^2 / (8 d) per kink, two kinks; OpenCV's 1/32 px sample positions: (hi-lo)/64;
    # 8-bit re-encoding: half a code step in linear intensity (slope gamma at the top).
    s = d_px / (tap_count(d_px) - 1)
    tol_core = 2 * (hi - lo) * s * s / (8 * d_px) + (hi - lo) / 64
    tol_u8 = tol_core + 0.5 * GAMMA / 255
    lin_core = motion_blur_linear(_decode(img).astype(np.float32), motion)
    out = motion_blur(img, motion)
    for row in range(h):
        assert np.abs(lin_core[row] - expected).max() <= tol_core
        assert np.abs(_decode(out[row]) - expected).max() <= tol_u8
    # The ramp is exactly as wide as the displacement: bytes far from it are untouched.
    far = np.abs(np.arange(w) - 31.5) > d_px / 2 + 0.5 + 1 / 32
    assert np.array_equal(out[:, far], img[:, far])
    assert np.all(np.diff(out[0].astype(int)) >= 0)


def test_blur_integrates_linear_not_encoded_intensity():
    # One-pixel black/white stripes blurred across 8 px: linear mean 1/2, i.e. code 186, not 128.
    img = np.zeros((16, 64), np.uint8)
    img[:, ::2] = 255
    motion = np.zeros((16, 64, 2), np.float32)
    motion[..., 0] = 8.0
    out = motion_blur(img, motion)
    expected = round(255 * 0.5 ** (1 / GAMMA))
    assert np.abs(out[:, 8:-8].astype(int) - expected).max() <= 1


def test_blur_keeps_mean_linear_intensity_of_periodic_image():
    rng = np.random.default_rng(3)
    h, w = 48, 64
    linear = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.5)
    motion = _const_flow(h, w, 5.37, -2.81)
    out = motion_blur_linear(linear, motion, border=cv2.BORDER_WRAP)
    assert np.abs(out - linear).max() > 1e-2  # it did blur
    assert out.mean(dtype=np.float64) == pytest.approx(linear.mean(dtype=np.float64), rel=1e-5)
    # Also for an RGB image with a periodic pattern (np.roll-periodic by construction).
    rgb = np.stack([np.roll(linear, 7 * c, axis=1) for c in range(3)], axis=-1)
    out = motion_blur_linear(rgb, motion, border=cv2.BORDER_WRAP)
    np.testing.assert_allclose(out.mean(axis=(0, 1)), rgb.mean(axis=(0, 1)), rtol=1e-5)


def test_bad_shapes_are_rejected():
    img = _random_image((10, 12))
    with pytest.raises(Exception, match="motion_px"):
        motion_blur(img, np.zeros((10, 11, 2), np.float32))
    with pytest.raises(Exception, match="uint8"):
        motion_blur(img.astype(np.float32), np.zeros((10, 12, 2), np.float32))


def test_exposure_motion_scales_flow_by_exposure_times_rate():
    h, w = 20, 24
    motion = exposure_motion(None, _const_flow(h, w, 8.0, -4.0), None, None, 0.0125, 20.0)
    np.testing.assert_allclose(motion[..., 0], 8.0 * 0.25)
    np.testing.assert_allclose(motion[..., 1], -4.0 * 0.25)
    # Both sides: half the exposure from each (constant flows need no resampling).
    motion = exposure_motion(_const_flow(h, w, 2.0, 0.0), _const_flow(h, w, 6.0, 2.0), None, None,
                             0.05, 10.0)
    np.testing.assert_allclose(motion[:, 2:, 0], 0.25 * 2.0 + 0.25 * 6.0, rtol=1e-6)
    np.testing.assert_allclose(motion[:, 2:, 1], 0.25 * 2.0, rtol=1e-6)
    # Columns 0-1 came into view at frame i (their source in i-1 is outside): forward side only.
    np.testing.assert_allclose(motion[:, :2], np.broadcast_to([0.5 * 6.0, 0.5 * 2.0], (h, 2, 2)))
    # Last frame: only the backward flow.
    motion = exposure_motion(_const_flow(h, w, 3.0, 1.0), None, None, None, 0.1, 10.0)
    np.testing.assert_allclose(motion[..., 0], 3.0, rtol=1e-6)


def test_invert_flow_matches_affine_closed_form():
    h, w = 40, 50
    a = np.array([[0.04, -0.02], [0.03, 0.05]])
    c = np.array([1.5, -0.8])
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    p = np.stack([xx, yy], axis=-1)
    flow = (p @ a.T + c).astype(np.float32)  # a -> b displacement at a's pixels
    g, ok = invert_flow(flow, np.ones((h, w), bool))
    # q = (I + A) p + c  =>  p = (I + A)^-1 (q - c), and the flow arriving at q is q - p.
    expected = p - (p - c) @ np.linalg.inv(np.eye(2) + a).T
    interior = ok.copy()
    assert interior[5:-5, 5:-5].all()
    assert np.abs(g[interior] - expected[interior]).max() < 0.02


def test_invalid_flow_takes_neighbours_motion_never_garbage():
    h, w = 30, 30
    flow = _const_flow(h, w, 4.0, 2.0)
    mask = np.zeros((h, w), np.uint8)
    flow[10:20, 10:20] = 1e6
    mask[10:20, 10:20] = 1
    flow[0, 0] = np.nan
    motion = exposure_motion(None, flow, None, mask, 0.0125, 40.0)
    np.testing.assert_allclose(motion[..., 0], 4.0 * 0.5)
    np.testing.assert_allclose(motion[..., 1], 2.0 * 0.5)
    # Backward side invalid in a block: the forward side stands for both halves there.
    prev = _const_flow(h, w, 2.0, 0.0)
    mask_prev = np.zeros((h, w), np.uint8)
    mask_prev[:, :15] = 100
    motion = exposure_motion(prev, _const_flow(h, w, 6.0, 0.0), mask_prev, None, 0.1, 10.0)
    assert np.allclose(motion[:, :12, 0], 6.0 * 1.0)
    assert np.allclose(motion[:, 20:, 0], 0.5 * 2.0 + 0.5 * 6.0)
    # No valid flow anywhere: zero motion.
    motion = exposure_motion(None, flow, None, np.ones((h, w), np.uint8), 0.0125, 40.0)
    assert not motion.any()


def test_fill_invalid_uses_nearest_valid_pixel():
    motion = np.zeros((5, 7, 2), np.float32)
    motion[:, :3] = (1.0, 2.0)
    motion[:, 3:] = (-5.0, 9.0)
    valid = np.ones((5, 7), bool)
    valid[:, 1:6] = False
    garbage = motion.copy()
    garbage[~valid] = 1e9
    filled = fill_invalid(garbage, valid)
    np.testing.assert_array_equal(filled[:, :3], motion[:, :3])   # nearest is column 0
    np.testing.assert_array_equal(filled[:, 4:], motion[:, 4:])   # nearest is column 6


def _numpy_exposure_motion(flow_prev, flow_next, mask_prev, mask_next, scale, tol=0.25):
    """exposure_motion written with whole-image numpy: the backward half's one fixed-point step
    and its residual look-up as bilinear samples (scipy, exact positions), the validity test
    (residual, source inside, every bilinear neighbour with non-zero weight valid) with explicit
    weights, the mean of the valid halves; no fill. Returns (motion, valid)."""
    from scipy.ndimage import map_coordinates

    h, w = flow_next.shape[:2]
    ok_next = np.isfinite(flow_next).all(-1) & (mask_next == 0)
    ok_prev = np.isfinite(flow_prev).all(-1) & (mask_prev == 0)
    neg_f = np.where(ok_prev[..., None], -flow_prev.astype(np.float64), 0.0)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)

    def sample(field, gx, gy):
        coords = [np.clip(yy + gy, 0, h - 1), np.clip(xx + gx, 0, w - 1)]  # border replicated
        return np.stack([map_coordinates(field[..., c], coords, order=1) for c in (0, 1)], -1)

    g = sample(neg_f, neg_f[..., 0], neg_f[..., 1])  # -g after one step
    f_src = sample(neg_f, g[..., 0], g[..., 1])
    sx, sy = xx + g[..., 0], yy + g[..., 1]
    inside = (sx >= -0.5) & (sx <= w - 0.5) & (sy >= -0.5) & (sy <= h - 0.5)
    converged = ((g - f_src) ** 2).sum(-1) <= tol ** 2
    pad = np.pad(ok_prev, 1).astype(np.float64)
    px, py = np.clip(sx + 1, 0, w), np.clip(sy + 1, 0, h)
    x0, y0 = px.astype(int), py.astype(int)
    a, b = px - x0, py - y0
    x1, y1 = np.minimum(x0 + 1, w + 1), np.minimum(y0 + 1, h + 1)
    support = ((1 - a) * (1 - b) * pad[y0, x0] + a * (1 - b) * pad[y0, x1] + (1 - a) * b * pad[y1, x0]
               + a * b * pad[y1, x1])
    ok_bwd = inside & converged & (support >= 1 - 1e-4)
    n = ok_next.astype(int) + ok_bwd
    total = np.where(ok_next[..., None], flow_next, 0.0) - np.where(ok_bwd[..., None], g, 0.0)
    return total * (scale / np.maximum(n, 1))[..., None], n > 0


def test_exposure_motion_matches_a_whole_image_numpy_computation():
    # Smooth rotating + zooming flows with masked blocks, NaNs and an out-of-view strip: the
    # compiled pass (with its all-valid-cell shortcut) against explicit weights everywhere. The
    # look-ups differ by OpenCV's 1/32 px sample positions, so the motion agrees to within
    # the flow's gradient x 1/32 px x scale, and validity everywhere but where a residual or
    # position lies within that of a threshold.
    h, w = 90, 110
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    rng = np.random.default_rng(4)
    prev = np.stack([0.08 * (xx - 55) - 0.05 * (yy - 45) + 3.0, 0.05 * (xx - 55) + 0.08 * (yy - 45)], -1)
    nxt = prev * 1.1 + 0.5
    mask_prev, mask_next = np.zeros((h, w), np.uint8), np.zeros((h, w), np.uint8)
    mask_prev[30:45, 20:40] = 1
    mask_prev[:, :4] = 100
    mask_next[60:80, 70:95] = 10
    mask_next[50:70, 10:30] = 1  # overlaps nothing of prev's holes: some pixels keep one half only
    mask_prev[55:65, 15:25] = 1  # ... and some have neither
    nxt[rng.integers(0, h, 20), rng.integers(0, w, 20)] = np.nan
    scale = 0.125
    motion = exposure_motion(prev.astype(np.float32), nxt.astype(np.float32), mask_prev, mask_next,
                             0.0125, 10.0)
    ref, valid = _numpy_exposure_motion(prev, nxt, mask_prev, mask_next, scale)
    gradient = 0.13 * 1.1  # largest flow gradient, px per px
    err = np.abs(motion - ref).max(-1)
    agree = err <= gradient * (1 / 32) * scale + 1e-5
    assert agree[valid].mean() > 0.995, np.sort(err[valid])[-10:]
    assert (~valid).sum() > 100  # the neither-valid block is there
    # every filled pixel takes the motion of a valid pixel, within 2 % of the nearest's distance
    # (chamfer, not Euclidean)
    from scipy.ndimage import distance_transform_edt

    dist = distance_transform_edt(~valid)
    vy, vx = np.nonzero(valid)
    for y, x in zip(*np.nonzero(~valid)):
        match = (motion[vy, vx] == motion[y, x]).all(-1)
        d = np.hypot(vy[match] - y, vx[match] - x)
        assert d.size and d.min() <= 1.02 * dist[y, x] + 1e-6, (y, x)
