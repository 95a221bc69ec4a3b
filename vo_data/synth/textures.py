"""Photographic textures for the fixture scenes, with alias-free (trilinear mip-mapped) sampling.

The photographs are the ones scikit-image bundles (no download). Each is turned into a Gaussian
pyramid with ``cv2.pyrDown`` (a 5x5 Gaussian prefilter, then decimation), tiled with mirrored
repeats (so tile borders are seamless) and sampled trilinearly: the mip level comes from the pixel's
footprint on the surface, so far or oblique surfaces are low-passed before sampling instead of
aliasing. Written by hand (a numba kernel over an atlas of all pyramids) because OpenCV's ``remap``
has no per-pixel mip level and the scenes need no GPU or mesh library.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from numba import njit, prange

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
# Hard scenes only (``vo-data synth --difficulty hard``): photographs at a fraction of their
# contrast, a truly uniform surface, and repetitive patterns (regular tiles, stripes, a checker,
# a dot lattice: corners KLT can mistake for their neighbours; stripes also give edges with no
# corner at all). Procedural patterns are drawn by hand: they are a few lines of numpy.
LOW_CONTRAST = ("low_brick", "low_gravel", "low_page", "low_camera", "low_grass", "low_moon")
LOW_CONTRAST_GAIN = 0.25
FLAT = ("flat",)
PATTERNS = ("tiles", "stripes", "checker", "dots")
HARD_TEXTURES = LOW_CONTRAST + FLAT + PATTERNS
TEXTURE_NAMES = tuple(PHOTOS) + PLAIN + HARD_TEXTURES
PLAIN_CONTRAST = 0.03
CHUNK = 4096  # samples per parallel work item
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


def _pattern(name: str, n: int = MAX_SIDE) -> np.ndarray:
    """(n, n, 3) float32 grey procedural pattern; each is an integer number of periods of a
    mirror-symmetric cell, so the mirrored tiling stays regular across tile borders."""
    y, x = np.mgrid[0:n, 0:n].astype(np.float64) + 0.5
    if name == "tiles":  # 8 x 8 tiles with 3 px grout on each side, each tile a fixed brightness
        cell = 64
        shade = 0.55 + 0.08 * np.random.default_rng(12345).uniform(-1, 1, size=(n // cell, n // cell))
        g = np.kron(shade, np.ones((cell, cell)))
        grout = (np.minimum(x % cell, cell - x % cell) < 3) | (np.minimum(y % cell, cell - y % cell) < 3)
        g = np.where(grout, 0.25, g)
    elif name == "stripes":  # bars 16 px wide, period 32 px
        g = np.where((x // 16) % 2 == 0, 0.3, 0.7)
    elif name == "checker":  # 16 px squares
        g = np.where(((x // 16) + (y // 16)) % 2 == 0, 0.3, 0.7)
    elif name == "dots":  # a square lattice of discs, period 32 px, radius 6 px
        d = np.hypot(x % 32 - 16, y % 32 - 16)
        g = np.where(d < 6, 0.25, 0.65)
    else:  # pragma: no cover - names come from PATTERNS
        raise ValueError(name)
    g = cv2.GaussianBlur(g.astype(np.float32), (0, 0), 0.8)  # printed, not razor sharp
    return np.repeat(g[..., None], 3, axis=2)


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
    elif name in LOW_CONTRAST:  # the grey photograph, its deviations from the mean scaled down
        g = _photo(PHOTOS[name.removeprefix("low_")]).mean(axis=2, keepdims=True)
        img = np.repeat(np.clip(0.5 + LOW_CONTRAST_GAIN * (g - g.mean()), 0, 1), 3, axis=2)
    elif name in FLAT:
        img = np.full((4, 4, 3), 0.5, np.float32)
    elif name in PATTERNS:
        img = _pattern(name)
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


@dataclass(frozen=True)
class Atlas:
    """Mip pyramids of several textures packed into one flat float32 array (for the numba sampler).

    ``data[offset[k, l]:]`` holds level l of texture k, (height[k, l], width[k, l], 3) row-major.
    """

    names: tuple[str, ...]
    data: np.ndarray
    offset: np.ndarray
    height: np.ndarray
    width: np.ndarray
    levels: np.ndarray


@lru_cache(maxsize=16)
def pack_textures(names: tuple[str, ...]) -> Atlas:
    """The :class:`Atlas` of the named textures (cached per set of names)."""
    texs = [load_texture(n) for n in names]
    n_lv = max(len(t.levels) for t in texs)
    offset = np.zeros((len(texs), n_lv), np.int64)
    height = np.ones((len(texs), n_lv), np.int64)
    width = np.ones((len(texs), n_lv), np.int64)
    chunks, pos = [], 0
    for k, tex in enumerate(texs):
        for lv, img in enumerate(tex.levels):
            offset[k, lv], height[k, lv], width[k, lv] = pos, img.shape[0], img.shape[1]
            chunks.append(img.ravel())
            pos += img.size
    data = np.concatenate(chunks).astype(np.float32)
    data.setflags(write=False)
    return Atlas(tuple(names), data, offset, height, width,
                 np.array([len(t.levels) for t in texs], np.int64))


@njit(cache=True, inline="always")
def _mirror(i: int, n: int) -> int:
    m = i % (2 * n)
    if m < 0:
        m += 2 * n
    return m if m < n else 2 * n - 1 - m


@njit(cache=True)
def _bilinear(data: np.ndarray, off: int, h: int, w: int, x: float, y: float, out: np.ndarray) -> None:
    """Bilinear, mirror-repeated sample of one level at texel coordinates (centres at k + 0.5)."""
    x -= 0.5
    y -= 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    xa = _mirror(int(x0), w)
    xb = _mirror(int(x0) + 1, w)
    ya = _mirror(int(y0), h)
    yb = _mirror(int(y0) + 1, h)
    for c in range(3):
        top = data[off + (ya * w + xa) * 3 + c] * (1 - fx) + data[off + (ya * w + xb) * 3 + c] * fx
        bot = data[off + (yb * w + xa) * 3 + c] * (1 - fx) + data[off + (yb * w + xb) * 3 + c] * fx
        out[c] = top * (1 - fy) + bot * fy


@njit(cache=True)
def trilinear(data, offset, height, width, levels, k: int, s: float, t: float, footprint: float,
              out: np.ndarray, tmp: np.ndarray) -> None:
    """One trilinear sample of atlas texture k into ``out`` (3,) (``tmp`` (3,) is scratch).

    s, t and footprint are in units of the texture's width; the mip level is log2 of the footprint
    in level-0 texels (pyrDown's rounded-up sizes honoured exactly).
    """
    w0 = width[k, 0]
    h0 = height[k, 0]
    level = np.log2(max(footprint * w0, 1.0))
    level = min(level, levels[k] - 1.0)
    lo = int(np.floor(level))
    frac = level - lo
    _bilinear(data, offset[k, lo], height[k, lo], width[k, lo], s * width[k, lo],
              t * w0 * height[k, lo] / h0, out)
    if frac > 0 and lo + 1 < levels[k]:
        hi = lo + 1
        _bilinear(data, offset[k, hi], height[k, hi], width[k, hi], s * width[k, hi],
                  t * w0 * height[k, hi] / h0, tmp)
        for c in range(3):
            out[c] = out[c] * (1 - frac) + tmp[c] * frac


@njit(cache=True, parallel=True)
def _sample_kernel(tex_id, s, t, footprint, data, offset, height, width, levels, out) -> None:
    n = tex_id.shape[0]
    for chunk in prange((n + CHUNK - 1) // CHUNK):  # parallel over independent samples
        a = np.empty(3)
        b = np.empty(3)
        for i in range(chunk * CHUNK, min(n, (chunk + 1) * CHUNK)):
            trilinear(data, offset, height, width, levels, tex_id[i], s[i], t[i], footprint[i], a, b)
            for c in range(3):
                out[i, c] = a[c]


def sample(atlas: Atlas, tex_id: np.ndarray, s: np.ndarray, t: np.ndarray,
           footprint: np.ndarray) -> np.ndarray:
    """Trilinear, mirror-repeated samples of the atlas's textures.

    Args:
        atlas: the packed textures.
        tex_id: (N,) int index into ``atlas.names`` per sample.
        s, t: (N,) float coordinates in units of the texture's width (1.0 = one tile across);
            s runs along texture columns, t along rows.
        footprint: (N,) size of the pixel's footprint in the same units (picks the mip level:
            log2 of the footprint in level-0 texels, with pyrDown sizes honoured exactly).
    Returns:
        (N,3) float32 RGB in [0, 1].
    """
    out = np.empty((len(tex_id), 3), dtype=np.float64)
    _sample_kernel(np.ascontiguousarray(tex_id, np.int64), np.ascontiguousarray(s, np.float64),
                   np.ascontiguousarray(t, np.float64), np.ascontiguousarray(footprint, np.float64),
                   atlas.data, atlas.offset, atlas.height, atlas.width, atlas.levels, out)
    return out.astype(np.float32)
