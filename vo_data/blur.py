"""Motion blur from optical flow: a per-pixel line integral over the exposure, in linear intensity.

No I/O. Two steps, kept apart ("sample, then apply"):

1. :func:`exposure_motion` turns the stored flows on both sides of a frame into the image-plane
   displacement of every pixel during the exposure, ``motion_px`` (H,W,2) float32, centred on the
   frame's stamp.
2. :func:`motion_blur` (any channels) and :func:`motion_blur_grey` (the augment stage's, grey)
   average the image along each pixel's own motion segment. A real sensor integrates light, so
   the average is taken in LINEAR intensity: the 8-bit gamma-encoded image is decoded
   (``(I/255)**gamma``), averaged, and re-encoded (``L**(1/gamma)``).

OpenCV has no spatially varying line-integral filter (``filter2D`` applies one kernel to the whole
image), so the integral is written here as ``n`` look-ups with ``cv2.remap``, one per tap,
accumulated in place on a float32 image, tile by tile; ``n`` is the smallest count that keeps
consecutive taps under half a pixel apart for the tile's fastest pixel. What is not a ``remap`` (the exact 8-bit encode,
the flow inversion's validity test, combining the two halves of the motion) runs as compiled
passes (:mod:`vo_data.blur_kernels`).
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from vo_data import blur_kernels as kernels
from vo_data.errors import expect

#: Largest distance between consecutive taps along a motion segment, in pixels (exclusive).
MAX_TAP_SPACING_PX = 0.5

#: Fixed-point iterations and convergence tolerance (px) of the backward half's flow inversion.
INVERT_ITERATIONS = 1
INVERT_TOL_PX = 0.25

#: Side of the tiles of :func:`motion_blur_linear` that each pick their own tap count, pixels.
TAP_TILE_PX = 128


def linear_lut(gamma: float) -> np.ndarray:
    """Decode table for 8-bit gamma-encoded values: ``(u/255)**gamma``, (256,) float32 in [0, 1]."""
    return ((np.arange(256, dtype=np.float64) / 255.0) ** gamma).astype(np.float32)


def to_linear(image_u8: np.ndarray, gamma: float) -> np.ndarray:
    """Gamma-decode an 8-bit image: same shape, float32 linear intensity in [0, 1]."""
    return cv2.LUT(image_u8, linear_lut(gamma))


@functools.lru_cache(maxsize=8)
def encode_tables(gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """Tables for the exact 8-bit encode of :func:`vo_data.blur_kernels.encode` (read-only).

    Returns thresholds (256,) float64, ``((k - 0.5)/255)**gamma`` at k (entry 0 unused), and the
    code of each bin start ``i / ENCODE_BINS``, (ENCODE_BINS + 1,) int16.
    """
    thresholds = np.full(256, -np.inf)
    thresholds[1:] = ((np.arange(1, 256, dtype=np.float64) - 0.5) / 255.0) ** gamma
    starts = np.arange(kernels.ENCODE_BINS + 1, dtype=np.float64) / kernels.ENCODE_BINS
    table = (np.searchsorted(thresholds[1:], starts, side="right")).astype(np.int16)
    for a in (thresholds, table):
        a.flags.writeable = False
    return thresholds, table


def from_linear(linear: np.ndarray, gamma: float) -> np.ndarray:
    """Gamma-encode linear intensity in [0, 1] to 8 bits, rounding to nearest (same shape, uint8)."""
    encoded = np.power(np.maximum(linear, np.float32(0.0)), np.float32(1.0 / gamma))
    return cv2.convertScaleAbs(encoded, alpha=255.0)  # rounds and saturates to [0, 255]


def tap_count(max_motion_px: float) -> int:
    """Taps ``n`` so that ``max_motion_px / (n - 1) < MAX_TAP_SPACING_PX``; 1 for no motion."""
    if max_motion_px <= 0.0:
        return 1
    return int(math.floor(max_motion_px / MAX_TAP_SPACING_PX)) + 2


def _check_motion(shape: tuple[int, ...], motion_px: np.ndarray) -> None:
    expect(motion_px.ndim == 3 and motion_px.shape[:2] == shape[:2] and motion_px.shape[2] == 2,
           f"motion_px: shape {motion_px.shape} does not match the image {shape}; expected (H,W,2)")


@functools.lru_cache(maxsize=8)
def _pixel_grid(h: int, w: int) -> np.ndarray:
    """Read-only (h,w,2) float32 pixel coordinates (x = column, y = row)."""
    grid = np.empty((h, w, 2), np.float32)
    grid[..., 0] = np.arange(w, dtype=np.float32)[None, :]
    grid[..., 1] = np.arange(h, dtype=np.float32)[:, None]
    grid.flags.writeable = False
    return grid


def max_motion_px(motion_px: np.ndarray) -> float:
    """Largest per-pixel displacement length of a (H,W,2) motion field, pixels."""
    if motion_px.size == 0:
        return 0.0
    mx, my = cv2.split(np.ascontiguousarray(motion_px, dtype=np.float32))
    return float(cv2.minMaxLoc(cv2.magnitude(mx, my))[1])


def motion_blur_linear(linear: np.ndarray, motion_px: np.ndarray,
                       border: int = cv2.BORDER_REPLICATE, tile_px: int = TAP_TILE_PX,
                       interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Average a linear-intensity image along each pixel's motion segment.

    The mean of ``L`` over the segment ``x + s * motion(x)``, s in [-1/2, 1/2], by the trapezoidal
    rule on the taps ``s_k = k/(n-1) - 1/2``, k = 0..n-1, with bilinear samples. The image is cut
    into ``tile_px`` x ``tile_px`` tiles on a fixed grid from the top-left corner, and each tile takes
    its own ``n = tap_count(max |motion| in the tile)``, so consecutive taps are under half a pixel
    apart everywhere while slow tiles do fewer look-ups (on the fixture scenes at 640 px, 128 px
    tiles average 5.6 taps where the whole frame's fastest pixel needs 9). OpenCV quantises sample
    positions to 1/32 px. Each tile's sample map and sums stay in cache (one ``cv2.remap`` per tap
    and tile, reading the whole image).

    Args:
        linear: (H,W) or (H,W,C) float32 linear intensity (>= 0).
        motion_px: (H,W,2) float32 displacement (x = columns, y = rows) in pixels over the exposure,
            centred on the frame.
        border: OpenCV border mode for samples that fall outside the image.
        tile_px: side of the tiles that pick their own tap count (the result depends on it, by
            the difference of two quadratures of the same integral).
        interpolation: ``cv2.INTER_LINEAR`` (bilinear, the default) or ``cv2.INTER_CUBIC``
            (about 3x slower; bilinear look-ups at fractional positions also low-pass the image,
            which cubic does less).

    Returns:
        Same shape, float32. A copy of ``linear`` where no pixel moves.
    """
    _check_motion(linear.shape, motion_px)
    expect(tile_px >= 1, f"tile_px = {tile_px!r}; expected a positive tile side")
    linear = np.ascontiguousarray(linear, dtype=np.float32)
    motion = np.ascontiguousarray(motion_px, dtype=np.float32)
    if not np.isfinite(motion).all():
        raise ValueError("motion_px holds non-finite values")
    h, w = linear.shape[:2]
    magnitude = cv2.magnitude(np.ascontiguousarray(motion[..., 0]), np.ascontiguousarray(motion[..., 1]))
    grid = _pixel_grid(h, w)
    out = np.empty_like(linear)
    for r0 in range(0, h, tile_px):
        r1 = min(h, r0 + tile_px)
        for c0 in range(0, w, tile_px):
            c1 = min(w, c0 + tile_px)
            n = tap_count(float(magnitude[r0:r1, c0:c1].max()))
            out[r0:r1, c0:c1] = (linear[r0:r1, c0:c1] if n == 1 else
                                 _tile_taps(linear, motion[r0:r1, c0:c1], grid[r0:r1, c0:c1], n, border,
                                            interpolation))
    return out


def _tile_taps(linear: np.ndarray, motion: np.ndarray, grid: np.ndarray, n: int, border: int,
               interpolation: int) -> np.ndarray:
    """The trapezoidal mean of ``n`` >= 2 taps for the pixels of one tile (its motion and pixel
    coordinates), sampling the whole image."""
    inv = 1.0 / (n - 1)
    # The sample map walks from x - motion/2 to x + motion/2 in n - 1 equal steps, updated in
    # place (float32 drift after 200 steps is ~1e-2 px, below OpenCV's 1/32 px positions).
    step = motion * np.float32(inv)
    sample_map = cv2.scaleAdd(motion, -0.5, grid)
    first = cv2.remap(linear, sample_map, None, interpolation, borderMode=border)
    acc = np.empty_like(first)
    sample = np.empty_like(first)
    for k in range(1, n):
        cv2.add(sample_map, step, dst=sample_map)
        dst = acc if k == 1 and n > 2 else sample
        cv2.remap(linear, sample_map, None, interpolation, dst=dst, borderMode=border)
        if 1 < k < n - 1:
            cv2.add(acc, sample, dst=acc)
    # Trapezoidal rule: interior taps weigh 1/(n-1), the two end taps half of that.
    if n == 2:
        return cv2.addWeighted(first, 0.5, sample, 0.5, 0.0)
    cv2.add(first, sample, dst=sample)
    return cv2.addWeighted(acc, inv, sample, 0.5 * inv, 0.0)


def motion_blur(image_u8: np.ndarray, motion_px: np.ndarray, gamma: float = 2.2,
                interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Motion-blur an 8-bit gamma-encoded image along per-pixel motion, integrating LINEAR intensity.

    The image is decoded to linear intensity (``(I/255)**gamma``), averaged along each pixel's own
    motion segment over the exposure (:func:`motion_blur_linear`, border replicated), and encoded
    back (``L**(1/gamma)``, rounded): a sensor sums photons, not gamma-encoded values.

    Args:
        image_u8: (H,W) or (H,W,3) uint8, gamma-encoded.
        motion_px: (H,W,2) float32 displacement in pixels over the exposure, centred on the frame
            (see :func:`exposure_motion`).
        gamma: display gamma of the encoding (> 0).
        interpolation: OpenCV interpolation of the taps (see :func:`motion_blur_linear`).

    Returns:
        Same shape, uint8. Exactly ``image_u8`` where the motion is zero everywhere; pixels with
        zero motion keep their bytes.
    """
    expect(image_u8.dtype == np.uint8 and image_u8.ndim in (2, 3),
           f"image: dtype {image_u8.dtype}, shape {image_u8.shape}; expected (H,W) or (H,W,3) uint8")
    expect(gamma > 0, f"gamma = {gamma!r}; expected a value > 0")
    _check_motion(image_u8.shape, motion_px)
    if not np.any(motion_px):
        return image_u8.copy()
    blurred = motion_blur_linear(to_linear(image_u8, gamma), motion_px, cv2.BORDER_REPLICATE,
                                 interpolation=interpolation)
    return from_linear(blurred, gamma).reshape(image_u8.shape)


def motion_blur_grey(image_u8: np.ndarray, motion_px: np.ndarray, gamma: float = 2.2,
                     interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
    """Motion-blur an 8-bit gamma-encoded grey image along per-pixel motion, in LINEAR intensity.

    :func:`motion_blur` for one channel, with the encode done exactly: the mean of each pixel's
    taps is mapped to the nearest 8-bit code of ``255 L**(1/gamma)`` by table and thresholds
    (:func:`encode_tables`, one compiled pass) instead of a float32 ``pow`` and rounding, so a
    decoded code always encodes back to itself. The augment stage's blur: the regime streams are
    grey, and blurring the grey image rather than each colour channel costs a third and changes
    the PSNR against a sub-frame rendered reference by under 0.2 dB (docs/augment.md).

    Args:
        image_u8: (H,W) uint8, gamma-encoded.
        motion_px: (H,W,2) float32 displacement over the exposure, centred on the frame.
        gamma: display gamma of the encoding (> 0).
        interpolation: ``cv2.INTER_LINEAR`` (bilinear taps) or ``cv2.INTER_CUBIC``.

    Returns:
        (H,W) uint8; ``image_u8`` itself (a copy) where no pixel moves, and pixels with zero motion
        keep their bytes.
    """
    expect(image_u8.dtype == np.uint8 and image_u8.ndim == 2,
           f"image: dtype {image_u8.dtype}, shape {image_u8.shape}; expected (H,W) uint8")
    expect(gamma > 0, f"gamma = {gamma!r}; expected a value > 0")
    _check_motion(image_u8.shape, motion_px)
    if not np.any(motion_px):
        return image_u8.copy()
    blurred = motion_blur_linear(to_linear(image_u8, gamma), motion_px, cv2.BORDER_REPLICATE,
                                 interpolation=interpolation)
    out = np.empty(image_u8.shape, np.uint8)
    thresholds, table = encode_tables(float(gamma))
    kernels.encode_image(blurred, thresholds, table, out)
    return out


def _fixed_point(neg_f: np.ndarray, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Iterate ``g = f(q - g)`` from ``g = f(q)`` on the negated flow ``neg_f`` = -f (0 where
    invalid): each step is one relative ``cv2.remap`` (-g is the look-up offset), bilinear, border
    replicated. Returns (-g, -f(q - g)): the solution and the look-up its residual needs."""
    relative = cv2.INTER_LINEAR | cv2.WARP_RELATIVE_MAP
    neg_g = neg_f.copy()
    nxt = np.empty_like(neg_f)
    for _ in range(iterations):
        cv2.remap(neg_f, neg_g, None, relative, dst=nxt, borderMode=cv2.BORDER_REPLICATE)
        neg_g, nxt = nxt, neg_g
    cv2.remap(neg_f, neg_g, None, relative, dst=nxt, borderMode=cv2.BORDER_REPLICATE)
    return neg_g, nxt


def _masked(flow: np.ndarray, mask: np.ndarray | None, sign: float) -> tuple[np.ndarray, np.ndarray]:
    """(sign * flow where valid else 0, validity (H,W) uint8); valid = finite and mask 0."""
    flow = np.ascontiguousarray(flow, dtype=np.float32)
    h, w = flow.shape[:2]
    out = np.empty((h, w, 2), np.float32)
    ok = np.empty((h, w), np.uint8)
    m = np.zeros((1, 1), np.uint8) if mask is None else np.ascontiguousarray(mask, dtype=np.uint8)
    kernels.masked_flow(flow, m, mask is not None, np.float32(sign), out, ok)
    return out, ok


def _padded(ok_u8: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the compiled inversion check reads: the validity mask with a border of zeros
    (H+2,W+2) and whether each of its 2x2 bilinear cells is all valid (H+1,W+1), uint8."""
    pad = cv2.copyMakeBorder(ok_u8, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)
    cells = np.empty((pad.shape[0] - 1, pad.shape[1] - 1), np.uint8)
    kernels.valid_cells(pad, cells)
    return pad, cells


def invert_flow(flow_px: np.ndarray, valid: np.ndarray, iterations: int = 5,
                tol_px: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Resample a flow a -> b, stored at a's pixels, onto b's pixels (the flow that arrives there).

    Solves ``g(q) = f(q - g(q))`` by fixed-point iteration, bilinear look-ups of ``f`` (0 where
    invalid) with a relative ``cv2.remap``, starting from ``g = f(q)`` (smooth motion; the error
    shrinks by the flow's gradient, about 0.1 for camera motion, per iteration). A pixel is valid
    where the iteration converged to within ``tol_px``, its source ``q - g`` lies inside the
    image, and every flow sample around the source with non-zero bilinear weight is valid (no
    mixing across masked pixels; the compiled check of :func:`vo_data.blur_kernels.combine_halves`
    with the backward half alone).
    Disoccluded pixels of b have no source and come out invalid.

    Args:
        flow_px: (H,W,2) float32 flow a -> b at a's pixels.
        valid: (H,W) bool validity of ``flow_px``.
        iterations: fixed-point iterations.
        tol_px: convergence tolerance, pixels.

    Returns:
        (flow at b's pixels (H,W,2) float32, finite everywhere; valid (H,W) bool).
    """
    ok = np.ascontiguousarray(valid, dtype=np.uint8)
    neg_f = cv2.copyTo(-np.ascontiguousarray(flow_px, dtype=np.float32), ok)  # 0 where invalid
    neg_g, neg_f_src = _fixed_point(neg_f, iterations)
    none2, none1 = np.zeros((1, 1, 2), np.float32), np.zeros((1, 1), np.uint8)
    invalid = np.empty(ok.shape, np.uint8)
    kernels.combine_halves(none2, none1, False, False, neg_g, neg_f_src, *_padded(ok), True, float(tol_px), 1.0,
                           np.empty(flow_px.shape, np.float32), invalid)
    good = invalid == 0
    return -neg_g, good


def fill_invalid(motion_px: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Give each invalid pixel the motion of its nearest valid pixel; zeros if none valid.

    Nearest by OpenCV's 5x5 chamfer distance (``cv2.distanceTransformWithLabels``, DIST_L2 with
    the 5x5 mask: within about 2 % of the Euclidean distance; exact along rows and columns),
    about 4x faster than an exact Euclidean transform at 640 px.

    Args:
        motion_px: (H,W,2) float32.
        valid: (H,W) bool.

    Returns:
        (H,W,2) float32 with no value taken from an invalid pixel.
    """
    if valid.all():
        return motion_px
    if not valid.any():
        return np.zeros_like(motion_px)
    out = motion_px.copy()
    _fill_labelled(out, (~valid).view(np.uint8))
    return out


def _fill_labelled(motion: np.ndarray, invalid: np.ndarray) -> None:
    """:func:`fill_invalid` in place, given (H,W) uint8 ``invalid`` (1 where invalid) with at
    least one valid pixel: chamfer labels, then a compiled gather."""
    _, labels = cv2.distanceTransformWithLabels(invalid, cv2.DIST_L2, cv2.DIST_MASK_5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    kernels.fill_from_labels(motion, invalid, labels)


def exposure_motion(flow_prev: np.ndarray | None, flow_next: np.ndarray | None,
                    mask_prev: np.ndarray | None, mask_next: np.ndarray | None,
                    exposure_s: float, rate_hz: float) -> np.ndarray:
    """Per-pixel image motion of frame i during an exposure centred on its stamp.

    A stored flow spans one frame interval, ``1/rate_hz`` s, so at constant velocity the motion in
    ``exposure_s / 2`` on each side of the stamp is ``flow * exposure_s * rate_hz / 2``:

    - forward half: ``flow_next`` (i -> i+1, already at frame i's pixels);
    - backward half: ``flow_prev`` (i-1 -> i, stored at frame i-1's pixels) resampled onto frame
      i's pixels with :func:`invert_flow`; it is the motion that arrived at each pixel.

    The sum of the halves is the displacement over the exposure; the blur segment is centred on the
    pixel (the acceleration-induced offset of its centre is ignored). Where only one side is valid,
    that side stands for both (constant velocity); where neither is, the pixel takes the motion
    of its nearest valid pixel; with no valid flow at all the motion is zero.

    Args:
        flow_prev: (H,W,2) float32 flow i-1 -> i at frame i-1's pixels, or None (first frame).
        flow_next: (H,W,2) float32 flow i -> i+1 at frame i's pixels, or None (last frame).
        mask_prev, mask_next: (H,W) uint8 masks of those flows (0 valid; 1/10 occlusion,
            100 out of view: invalid), or None for all valid.
        exposure_s: exposure time in seconds (>= 0).
        rate_hz: frame rate of the stored flow in Hz (> 0).

    Returns:
        motion_px (H,W,2) float32.
    """
    expect(exposure_s >= 0, f"exposure_s = {exposure_s!r}; expected a value >= 0")
    expect(rate_hz > 0, f"rate_hz = {rate_hz!r}; expected a value > 0")
    ref = flow_next if flow_next is not None else flow_prev
    expect(ref is not None, "exposure_motion: need at least one of flow_prev, flow_next")
    h, w = ref.shape[:2]
    for name, f in (("flow_prev", flow_prev), ("flow_next", flow_next)):
        expect(f is None or f.shape == (h, w, 2), f"{name}: shape {None if f is None else f.shape}; "
               f"expected {(h, w, 2)}")
    if exposure_s == 0:
        return np.zeros((h, w, 2), np.float32)

    none2, none1 = np.zeros((1, 1, 2), np.float32), np.zeros((1, 1), np.uint8)
    if flow_prev is not None:
        neg_prev, ok_prev = _masked(flow_prev, mask_prev, -1.0)
        neg_g, neg_f_src = _fixed_point(neg_prev, INVERT_ITERATIONS)
        ok_pad, cells = _padded(ok_prev)
    else:
        neg_g = neg_f_src = none2
        ok_pad = cells = none1
    fwd = none2 if flow_next is None else np.ascontiguousarray(flow_next, dtype=np.float32)
    mask = none1 if mask_next is None else np.ascontiguousarray(mask_next, dtype=np.uint8)
    motion = np.empty((h, w, 2), np.float32)
    invalid = np.empty((h, w), np.uint8)
    bad = kernels.combine_halves(fwd, mask, mask_next is not None, flow_next is not None, neg_g, neg_f_src,
                                 ok_pad, cells, flow_prev is not None, INVERT_TOL_PX,
                                 float(exposure_s * rate_hz), motion, invalid)
    if bad == h * w:
        return np.zeros((h, w, 2), np.float32)
    if bad:
        _fill_labelled(motion, invalid)
    return motion
