"""Photographic textures for the fixture scenes, with alias-free (trilinear mip-mapped) sampling.

The photographs are the ones scikit-image bundles (no download). Each is turned into a Gaussian
pyramid with ``cv2.pyrDown`` (a 5x5 Gaussian prefilter, then decimation), tiled with mirrored
repeats (so tile borders are seamless) and sampled trilinearly: the mip level comes from the pixel's
footprint on the surface, so far or oblique surfaces are low-passed before sampling instead of
aliasing. Written by hand because OpenCV's ``remap`` has no per-pixel mip level and the scenes need
no GPU or mesh library.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

# name -> (skimage.data function, kind). "plain" textures are the photograph blurred and reduced to
# a faint low-contrast variation: nearly textureless surfaces that starve a feature tracker.
PHOTOS = {
    "brick": "brick",
    "gravel": "gravel",
    "grass": "grass",
    "camera": "camera",
    "astronaut": "astronaut",
    "coffee": "coffee",
    "rocket": "rocket",
    "chelsea": "chelsea",
    "coins": "coins",
    "moon": "moon",
    "page": "page",
    "text": "text",
    "hubble": "hubble_deep_field",
    "ihc": "immunohistochemistry",
    "cell": "cell",
    "retina": "retina",
}
PLAIN = ("plain_moon", "plain_cell")
TEXTURE_NAMES = tuple(PHOTOS) + PLAIN
PLAIN_CONTRAST = 0.03
MAX_SIDE = 512


@dataclass(frozen=True)
class Texture:
    """A texture's mip pyramid: ``levels[k]`` is (h_k, w_k, 3) float32 RGB in [0, 1], level 0 full
    size, each level ``cv2.pyrDown`` of the one above (about half the size, down to 1-2 texels)."""

    name: str
    levels: tuple[np.ndarray, ...]

    @property
    def width(self) -> int:
        """Texels across level 0."""
        return self.levels[0].shape[1]


def _photo(fn_name: str) -> np.ndarray:
    from skimage import data

    img = np.asarray(getattr(data, fn_name)())
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    img = img[..., :3]
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    return img.astype(np.float32) / 255.0


@lru_cache(maxsize=None)
def load_texture(name: str) -> Texture:
    """The named texture's mip pyramid (cached per process). Names: :data:`TEXTURE_NAMES`."""
    if name in PHOTOS:
        img = _photo(PHOTOS[name])
    elif name in PLAIN:
        img = _photo(name.removeprefix("plain_"))
        img = cv2.GaussianBlur(img, (0, 0), 6.0)
        g = img.mean(axis=2, keepdims=True)
        img = np.repeat(0.5 + PLAIN_CONTRAST * (g - g.mean()) / (g.std() + 1e-6), 3, axis=2)
    else:
        raise ValueError(f"unknown texture {name!r}; expected one of {TEXTURE_NAMES}")
    scale = MAX_SIDE / max(img.shape[:2])
    if scale < 1:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    levels = [np.ascontiguousarray(img, dtype=np.float32)]
    while max(levels[-1].shape[:2]) > 2:
        levels.append(cv2.pyrDown(levels[-1]))
    for lv in levels:
        lv.setflags(write=False)
    return Texture(name, tuple(levels))


def _mirror(i: np.ndarray, n: int) -> np.ndarray:
    m = np.mod(i, 2 * n)
    return np.where(m < n, m, 2 * n - 1 - m)


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of (h,w,3) ``img`` at texel coordinates x, y (texel centres at k + 0.5)."""
    h, w = img.shape[:2]
    x = x - 0.5
    y = y - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0).astype(np.float32)[:, None]
    fy = (y - y0).astype(np.float32)[:, None]
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    xa, xb = _mirror(x0, w), _mirror(x0 + 1, w)
    ya, yb = _mirror(y0, h), _mirror(y0 + 1, h)
    top = img[ya, xa] * (1 - fx) + img[ya, xb] * fx
    bot = img[yb, xa] * (1 - fx) + img[yb, xb] * fx
    return top * (1 - fy) + bot * fy


def sample(tex: Texture, s: np.ndarray, t: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Trilinear, mirror-repeated samples of a texture.

    Args:
        tex: the texture.
        s, t: (N,) float coordinates in units of the texture's width (1.0 = one tile across);
            s runs along texture columns, t along rows.
        footprint: (N,) size of the pixel's footprint in the same units.
    Returns:
        (N,3) float32 RGB in [0, 1].
    """
    w0 = tex.width
    level = np.log2(np.maximum(np.asarray(footprint, dtype=np.float64) * w0, 1.0))
    level = np.minimum(level, len(tex.levels) - 1)
    lo = np.floor(level).astype(np.int64)
    frac = (level - lo).astype(np.float32)
    out = np.empty((s.shape[0], 3), dtype=np.float32)
    h0 = tex.levels[0].shape[0]

    def at_level(k: int, sel: np.ndarray) -> np.ndarray:
        hk, wk = tex.levels[k].shape[:2]  # pyrDown rounds odd sizes up: scale by the true ratio
        return _bilinear(tex.levels[k], s[sel] * wk, t[sel] * w0 * hk / h0)

    for k in np.unique(lo):
        sel = np.nonzero(lo == k)[0]
        a = at_level(k, sel)
        if k + 1 < len(tex.levels):
            b = at_level(k + 1, sel)
            f = frac[sel, None]
            a = a * (1 - f) + b * f
        out[sel] = a
    return out
