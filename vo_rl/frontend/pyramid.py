"""Padded image pyramids with Scharr gradients, laid out flat for the numba KLT kernel.

Level 0 is the (equalised) frame, level k+1 is ``cv2.pyrDown`` of level k with size
``((w+1)//2, (h+1)//2)``: the same images ``cv2.buildOpticalFlowPyramid`` makes. Every level is
stored with a ``pad``-pixel border, reflect-101 for the image (what OpenCV pads its pyramid
with) and zero for the gradients (OpenCV's constant border on the derivative buffer), so the
kernel can read a window hanging up to ``pad - 1`` px over the image edge without checks.
Gradients are ``cv2.Scharr`` (CV_16S, reflect-101), which equals OpenCV's internal
``calcSharrDeriv`` used by ``calcOpticalFlowPyrLK``.

All levels sit in one flat buffer per quantity (``img`` uint8, ``gx``/``gy`` int16); level ``k``
occupies ``[offset[k], offset[k] + (height[k] + 2 pad) * stride[k])`` with
``stride[k] = width[k] + 2 pad``. A frontend keeps the previous frame's pyramid and reuses the
buffers of the one before, so no frame builds a pyramid twice.

Speed (what a frontend update pays, 640 px): every level's image is written once, straight into
its padded buffer (level 0 through the histogram-equalisation table, ``cv2.LUT``; the others by
``cv2.pyrDown`` from the level above), then ``cv2.copyMakeBorder`` fills each border in place.
:func:`equalize_lut` is ``cv2.equalizeHist``'s table from a four-way numba histogram (about half
the time of ``cv2.calcHist`` here); applying it while level 0 is written saves a pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

# The KLT kernel reads window rows in chunks of 16 px plus one bilinear neighbour: a 41 px
# window reads 48 + 1 columns from its left edge, which may start 41 px left of the image.
DEFAULT_PAD = 48
MIN_LEVEL_SIZE = 4  # levels not larger than the smallest window (3) are never used


def level_sizes(width: int, height: int, max_level: int) -> list[tuple[int, int]]:
    """(width, height) of levels 0..L, stopping at max_level or before a level < MIN_LEVEL_SIZE."""
    sizes = [(int(width), int(height))]
    w, h = int(width), int(height)
    while len(sizes) <= max_level:
        w, h = (w + 1) // 2, (h + 1) // 2
        if w < MIN_LEVEL_SIZE or h < MIN_LEVEL_SIZE:
            break
        sizes.append((w, h))
    return sizes


def levels_for_window(width: int, height: int, win: int, max_level: int) -> int:
    """OpenCV's effective maxLevel for a window: the last level whose successor is still > win.

    Mirrors ``cv2.buildOpticalFlowPyramid``'s return value (and hence what
    ``calcOpticalFlowPyrLK`` uses when given plain images).
    """
    w, h = int(width), int(height)
    for level in range(max_level + 1):
        w, h = (w + 1) // 2, (h + 1) // 2
        if w <= win or h <= win:
            return level
    return max_level


@dataclass
class Pyramid:
    """Flat padded pyramid of one frame (see the module docstring for the layout)."""

    img: np.ndarray  # (total,) uint8
    gx: np.ndarray  # (total,) int16, d/dx Scharr (x32 of the intensity gradient)
    gy: np.ndarray  # (total,) int16
    offset: np.ndarray  # (L,) int64
    height: np.ndarray  # (L,) int64, unpadded
    width: np.ndarray  # (L,) int64, unpadded
    stride: np.ndarray  # (L,) int64
    pad: int

    @property
    def n_levels(self) -> int:
        return int(self.offset.shape[0])

    def _block(self, flat: np.ndarray, k: int) -> np.ndarray:
        o, s = int(self.offset[k]), int(self.stride[k])
        h = int(self.height[k]) + 2 * self.pad
        return flat[o:o + h * s].reshape(h, s)

    def level(self, k: int) -> np.ndarray:
        """Level k image (h, w) uint8, a view without the border."""
        p = self.pad
        return self._block(self.img, k)[p:-p, p:-p]

    def grad(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Level k Scharr gradients (gx, gy), each (h, w) int16 views without the border."""
        p = self.pad
        return self._block(self.gx, k)[p:-p, p:-p], self._block(self.gy, k)[p:-p, p:-p]


def allocate_pyramid(width: int, height: int, max_level: int, pad: int = DEFAULT_PAD) -> Pyramid:
    """Zeroed buffers for a pyramid of a (height, width) frame."""
    sizes = level_sizes(width, height, max_level)
    offs, hs, ws, ss = [], [], [], []
    total = 0
    for w, h in sizes:
        offs.append(total)
        hs.append(h)
        ws.append(w)
        ss.append(w + 2 * pad)
        total += (h + 2 * pad) * (w + 2 * pad)
    as64 = lambda v: np.asarray(v, dtype=np.int64)  # noqa: E731
    return Pyramid(np.zeros(total, np.uint8), np.zeros(total, np.int16), np.zeros(total, np.int16),
                   as64(offs), as64(hs), as64(ws), as64(ss), int(pad))


@njit(cache=True, nogil=True)
def _histogram(img):
    """(256,) int64 histogram of a 2-D uint8 image (any row stride), four interleaved counters."""
    h = np.zeros((4, 256), np.int32)
    rows, cols = img.shape
    n4 = cols - cols % 4
    for y in range(rows):
        row = img[y]
        for x in range(0, n4, 4):
            h[0, row[x]] += 1
            h[1, row[x + 1]] += 1
            h[2, row[x + 2]] += 1
            h[3, row[x + 3]] += 1
        for x in range(n4, cols):
            h[0, row[x]] += 1
    out = np.zeros(256, np.int64)
    for k in range(4):
        for v in range(256):
            out[v] += h[k, v]
    return out


@njit(cache=True, nogil=True)
def _equalize_table(hist, total):
    """OpenCV's equalizeHist table from a histogram (float32 scale, round half to even)."""
    lut = np.zeros(256, np.uint8)
    i = 0
    while hist[i] == 0:
        i += 1
    if hist[i] == total:  # constant image: OpenCV sets every pixel to that value
        lut[i] = i
        return lut
    scale = np.float32(255.0) / np.float32(total - hist[i])
    acc = 0
    i += 1
    while i < 256:
        acc += hist[i]
        v = np.rint(np.float32(acc) * scale)
        lut[i] = np.uint8(min(max(v, 0.0), 255.0))
        i += 1
    return lut


def equalize_lut(image_u8: np.ndarray) -> np.ndarray:
    """(256,) uint8 table with ``cv2.LUT(image, table) == cv2.equalizeHist(image)``."""
    if image_u8.ndim != 2 or image_u8.dtype != np.uint8 or image_u8.size == 0:
        raise ValueError(f"image must be a non-empty (H, W) uint8, got {image_u8.shape} {image_u8.dtype}")
    return _equalize_table(_histogram(image_u8), image_u8.size)


def build_pyramid(image_u8: np.ndarray, max_level: int, pad: int = DEFAULT_PAD,
                  out: Pyramid | None = None, *, lut: np.ndarray | None = None) -> Pyramid:
    """Fill (or allocate) the padded pyramid and gradients of one grey frame.

    Args:
        image_u8: (H, W) uint8 frame (already equalised, or raw with ``lut``).
        max_level: highest level wanted (fewer if the image gets too small).
        pad: border in px on every level; must exceed the largest KLT window.
        out: a pyramid of the same size and layout to overwrite (its zero gradient borders
            are kept), else a new one is allocated.
        lut: (256,) uint8 table applied to the frame as level 0 is written (e.g.
            :func:`equalize_lut`); then ``level(0)`` is the equalised frame.
    """
    if image_u8.ndim != 2 or image_u8.dtype != np.uint8:
        raise ValueError(f"image must be (H, W) uint8, got {image_u8.shape} {image_u8.dtype}")
    h, w = image_u8.shape
    n = len(level_sizes(w, h, max_level))
    if (out is None or out.pad != pad or out.n_levels != n
            or int(out.width[0]) != w or int(out.height[0]) != h):
        out = allocate_pyramid(w, h, max_level, pad)
    levels = [out.level(k) for k in range(n)]
    if lut is None:
        levels[0][...] = image_u8
    else:
        cv2.LUT(image_u8, lut, dst=levels[0])
    for k in range(1, n):
        # pyrDown reads only its (view) argument: reflect-101 at the view's own edges
        cv2.pyrDown(levels[k - 1], dst=levels[k], dstsize=(int(out.width[k]), int(out.height[k])))
    for k in range(n):
        # in place: the source is the destination's interior, so only the border is written
        cv2.copyMakeBorder(levels[k], pad, pad, pad, pad, cv2.BORDER_REFLECT_101,
                           dst=out._block(out.img, k))
    for k in range(n):
        gx, gy = out.grad(k)
        cv2.Scharr(levels[k], cv2.CV_16S, 1, 0, dst=gx)
        cv2.Scharr(levels[k], cv2.CV_16S, 0, 1, dst=gy)
    return out
