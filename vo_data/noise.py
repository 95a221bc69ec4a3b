"""Gamma-domain sensor noise: additive Gaussian noise on linear intensity, and its seeding.

numpy and one compiled pass (:mod:`vo_data.blur_kernels`), no I/O. The model (seed paper, "Sensor Noise"): for a noise-free image ``I`` in [0, 1],
``I_noisy = clip(I**gamma + eps, 0, 1)**(1/gamma)`` with ``eps = sigma z``, ``z`` standard
normal, gamma 2.2 and sigma 0.0125 by default. Sample, then apply: :func:`sample_eps` draws
``eps`` from an explicit generator, :func:`apply_gamma_noise` is deterministic given it.
:func:`frame_rng` makes the noise of a frame depend only on (seed, trajectory key, frame index),
so any worker order gives the same bytes.

The normals come by inverse CDF from 16 uniform random bits per pixel (:func:`standard_normals`):
``z = Q[k]``, ``k`` uniform in 0..65535 from the generator's raw 64-bit output (four per word),
``Q`` the standard normal's quantiles at ``(k + 1/2) / 65536`` rescaled to unit variance
(:func:`normal_table`). That is a normal quantised to 1/65536 of probability and truncated at
+-4.33 (mean 0, std 1 exactly; a true normal exceeds 4.33 once in 67,000 draws), so ``eps`` has
std ``sigma``. It costs a 64-bit draw per four pixels (0.2 ms per 640 px frame) and a table
look-up in the compiled pass, where numpy's float32 ``standard_normal`` took 4.7-5.1 ms
(augment_version 3; before, ``standard_normal``). The raw output of numpy's bit generators is
fixed for a seed across numpy versions (its distributions' streams are not promised to be).
"""

from __future__ import annotations

import functools
import hashlib

import numpy as np
from scipy.special import ndtri

from vo_data import blur_kernels
from vo_data.blur import encode_tables, linear_lut
from vo_data.errors import expect

DEFAULT_SIGMA = 0.0125
DEFAULT_GAMMA = 2.2


def stable_hash(text: str) -> int:
    """A 64-bit integer hash of ``text`` that is the same in every process (unlike ``hash()``)."""
    return int.from_bytes(hashlib.blake2b(text.encode("utf-8"), digest_size=8).digest(), "little")


def frame_rng(seed: int, traj_key: str, frame_index: int) -> np.random.Generator:
    """The generator for one frame's noise: a function of (seed, trajectory key, frame index) only."""
    expect(seed >= 0 and frame_index >= 0,
           f"seed = {seed!r}, frame_index = {frame_index!r}; expected integers >= 0")
    return np.random.default_rng(np.random.SeedSequence([int(seed), stable_hash(traj_key),
                                                         int(frame_index)]))


#: Bits of each pixel's uniform index into :func:`normal_table`.
NORMAL_BITS = 16


@functools.lru_cache(maxsize=1)
def normal_table() -> np.ndarray:
    """The inverse-CDF table of :func:`standard_normals`: (65536,) float32, read-only; entry k is
    the standard normal's quantile at ``(k + 1/2) / 65536``, the whole table rescaled so that its
    values (each equally likely) have mean 0 and variance 1."""
    q = ndtri((np.arange(2 ** NORMAL_BITS, dtype=np.float64) + 0.5) / 2 ** NORMAL_BITS)
    q -= q.mean()  # 0 up to rounding: the quantiles are symmetric
    table = (q / np.sqrt(np.mean(q * q))).astype(np.float32)
    table.flags.writeable = False
    return table


def _uniform_bits(n: int, rng: np.random.Generator) -> np.ndarray:
    """ceil(n / 4) raw 64-bit words from ``rng``'s bit generator: 16 bits for each of n values."""
    return rng.bit_generator.random_raw(max(1, -(-n // 4)))


def standard_normals(shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Standard normals for ``shape``, float32, from 16 uniform bits each (module docstring):
    value i (raster order) is ``normal_table()[k_i]``, ``k_i`` bits 16 (i % 4) .. 16 (i % 4) + 15
    of raw word i // 4. What :func:`gamma_noise` draws, in numpy."""
    n = int(np.prod(shape))
    words = _uniform_bits(n, rng)
    lanes = (words[:, None] >> (np.arange(4, dtype=np.uint64) * np.uint64(16))) & np.uint64(0xFFFF)
    return normal_table()[lanes.reshape(-1)[:n]].reshape(shape)


def sample_eps(shape: tuple[int, ...], sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Draw linear-intensity noise ``eps = sigma z``, ``z`` :func:`standard_normals`, ``shape`` float32."""
    expect(sigma >= 0, f"sigma = {sigma!r}; expected a value >= 0")
    return standard_normals(shape, rng) * np.float32(sigma)


def apply_gamma_noise(image01: np.ndarray, eps: np.ndarray, gamma: float = DEFAULT_GAMMA) -> np.ndarray:
    """``clip(image01**gamma + eps, 0, 1)**(1/gamma)``: float32, same shape as ``image01`` in [0, 1]."""
    expect(gamma > 0, f"gamma = {gamma!r}; expected a value > 0")
    expect(eps.shape == image01.shape, f"eps: shape {eps.shape}; expected {image01.shape}")
    linear = np.power(np.asarray(image01, np.float32), np.float32(gamma)) + eps
    np.clip(linear, 0.0, 1.0, out=linear)
    return np.power(linear, np.float32(1.0 / gamma))


def gamma_noise(image_u8: np.ndarray, sigma: float = DEFAULT_SIGMA, gamma: float = DEFAULT_GAMMA,
                rng: np.random.Generator | None = None) -> np.ndarray:
    """Add gamma-domain Gaussian noise to an 8-bit gamma-encoded image.

    Args:
        image_u8: (H,W) or (H,W,C) uint8.
        sigma: std of the noise in linear intensity, [0, 1] scale (>= 0).
        gamma: encoding gamma (> 0).
        rng: the generator (e.g. :func:`frame_rng`); required when ``sigma > 0``.

    Returns:
        Same shape, uint8: the nearest 8-bit code of ``clip(decode(I) + sigma z, 0, 1)``, with ``z``
        :func:`standard_normals` of the image's shape from ``rng`` (drawn inside the compiled
        pass from the same bits), so the model of :func:`apply_gamma_noise` with ``eps = sigma z``.
        Exactly ``image_u8`` when ``sigma == 0``.
    """
    expect(image_u8.dtype == np.uint8, f"image: dtype {image_u8.dtype}; expected uint8")
    expect(sigma >= 0, f"sigma = {sigma!r}; expected a value >= 0")
    expect(gamma > 0, f"gamma = {gamma!r}; expected a value > 0")
    if sigma == 0:
        return image_u8.copy()
    expect(rng is not None, "gamma_noise: sigma > 0 needs an rng (numpy.random.Generator)")
    image = np.ascontiguousarray(image_u8)
    out = np.empty_like(image)
    thresholds, table = encode_tables(float(gamma))
    # one compiled pass: the normal's table look-up, decode (table), add sigma * z, clip, exact
    # 8-bit encode
    blur_kernels.gamma_noise(image.reshape(-1), _uniform_bits(image.size, rng), normal_table(), float(sigma),
                             linear_lut(float(gamma)), thresholds, table, out.reshape(-1))
    return out
