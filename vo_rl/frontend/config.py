"""Frontend settings: the frozen OpenVINS configuration and the three per-frame knobs.

``FrontendConfig`` holds everything that stays fixed over a run, with OpenVINS's TrackKLT
defaults (monocular: all ``num_pts`` on the one camera). ``FrontendParams`` holds the three
values the policy may change at every update: FAST threshold, KLT window (patch) size and the
pixel RANSAC threshold. Presets for the OpenVINS datasets live in ``configs/frontend/*.yaml``
with a ``frontend:`` section (a ``FrontendConfig``) and a ``params:`` section (the dataset's
fixed ``FrontendParams``); load them with :func:`load_frontend_preset`.
"""

from __future__ import annotations

import enum
import numbers
from dataclasses import dataclass
from pathlib import Path

from vo_data.config import check_range, load_yaml_config, read_yaml_mapping
from vo_data.errors import UserError

FAST_THRESHOLD_MAX = 209
PATCH_SIZE_MIN = 3
PATCH_SIZE_MAX = 41


class HistogramMethod(enum.Enum):
    """Contrast normalisation applied to every grey frame before the pyramid (OpenVINS)."""

    NONE = "none"
    HISTOGRAM = "histogram"  # cv2.equalizeHist
    CLAHE = "clahe"  # cv2.createCLAHE(clahe_clip_limit, (clahe_tiles, clahe_tiles))


@dataclass(frozen=True)
class FrontendConfig:
    """Fixed settings of the OpenVINS-style monocular KLT frontend.

    Attributes:
        num_pts: target number of live tracks (OpenVINS ``num_pts``; monocular gets all).
        grid_x, grid_y: FAST extraction grid (cells).
        min_px_dist: minimum distance between features in px; also the size of the
            occupancy cells used to reject near-duplicates.
        border_px: existing points closer than this to the border are dropped before detection.
        pyr_levels: OpenCV ``maxLevel`` (levels 0..pyr_levels, so 6 images for 5); fewer are
            used when a level would not be larger than the KLT window (OpenCV's rule).
        klt_max_iter, klt_eps: KLT termination, COUNT|EPS (eps on the update step, in px).
        klt_min_eig: OpenCV's ``minEigThreshold`` (min eigenvalue of the normalised
            structure tensor below which a point is lost).
        ransac_confidence: RANSAC confidence for the adaptive iteration count.
        ransac_max_iter: RANSAC iteration cap (OpenCV's ``maxIters`` default 1000).
        ransac_min_points: with fewer correspondences RANSAC is skipped (all kept).
        ransac_seed: state of the RANSAC random generator, re-seeded at every call as OpenCV
            does; -1 (taken modulo 2**64) is OpenCV's own fixed state.
        histogram: contrast normalisation, see :class:`HistogramMethod`.
        clahe_clip_limit, clahe_tiles: CLAHE settings (OpenVINS: 10.0, 8x8).
        subpix_half_win: ``cornerSubPix`` half window (OpenVINS ``Size(5, 5)``: 11x11 window).
        subpix_max_iter, subpix_eps: ``cornerSubPix`` termination (COUNT|EPS 20, 0.001).
    """

    num_pts: int = 200
    grid_x: int = 5
    grid_y: int = 5
    min_px_dist: int = 10
    border_px: int = 10
    pyr_levels: int = 5
    klt_max_iter: int = 30
    klt_eps: float = 0.01
    klt_min_eig: float = 1e-4
    ransac_confidence: float = 0.999
    ransac_max_iter: int = 1000
    ransac_min_points: int = 10
    ransac_seed: int = -1
    histogram: HistogramMethod = HistogramMethod.HISTOGRAM
    clahe_clip_limit: float = 10.0
    clahe_tiles: int = 8
    subpix_half_win: int = 5
    subpix_max_iter: int = 20
    subpix_eps: float = 0.001

    def __post_init__(self) -> None:
        check_range("num_pts", self.num_pts, 1, 100000)
        check_range("grid_x", self.grid_x, 1, 100)
        check_range("grid_y", self.grid_y, 1, 100)
        if self.num_pts < self.grid_x * self.grid_y:
            raise UserError(f"num_pts = {self.num_pts} is smaller than grid_x * grid_y = "
                            f"{self.grid_x * self.grid_y}; expected at least one point per cell "
                            "(OpenVINS silently re-grids then; not supported)")
        check_range("min_px_dist", self.min_px_dist, 1, 1000)
        check_range("border_px", self.border_px, 0, 1000)
        check_range("pyr_levels", self.pyr_levels, 0, 10)
        check_range("klt_max_iter", self.klt_max_iter, 1, 100)
        check_range("klt_eps", self.klt_eps, 0.0, 10.0)
        check_range("klt_min_eig", self.klt_min_eig, 0.0)
        check_range("ransac_confidence", self.ransac_confidence, 0.0, 1.0, lo_open=True, hi_open=True)
        check_range("ransac_max_iter", self.ransac_max_iter, 1, 1000000)
        check_range("ransac_min_points", self.ransac_min_points, 8)
        check_range("ransac_seed", self.ransac_seed, -(2**63), 2**64 - 1)
        if not isinstance(self.histogram, HistogramMethod):
            raise UserError(f"histogram = {self.histogram!r} is not allowed; expected one of "
                            f"{[m.value for m in HistogramMethod]}")
        check_range("clahe_clip_limit", self.clahe_clip_limit, 0.0, lo_open=True)
        check_range("clahe_tiles", self.clahe_tiles, 1, 64)
        check_range("subpix_half_win", self.subpix_half_win, 1, 50)
        check_range("subpix_max_iter", self.subpix_max_iter, 1, 1000)
        check_range("subpix_eps", self.subpix_eps, 0.0)


@dataclass(frozen=True)
class FrontendParams:
    """The three knobs applied at one update (the paper's action, Table I).

    Attributes:
        fast_threshold: FAST score threshold, integer in [0, 209].
        patch_size: KLT window side in px, odd integer in [3, 41].
        ransac_px: RANSAC threshold rho in px (>= 0); applied as rho / max(fx, fy) on
            normalised coordinates. As in ``cv2.findFundamentalMat``, 0 means OpenCV's
            fallback threshold 3 (in normalised units, so nothing is rejected).
    """

    fast_threshold: int = 20
    patch_size: int = 15
    ransac_px: float = 2.0

    def __post_init__(self) -> None:
        ft, ps, rp = self.fast_threshold, self.patch_size, self.ransac_px
        if isinstance(ft, bool) or not isinstance(ft, numbers.Integral):
            raise UserError(f"fast_threshold = {ft!r}: expected an integer in [0, {FAST_THRESHOLD_MAX}]")
        if isinstance(ps, bool) or not isinstance(ps, numbers.Integral):
            raise UserError(f"patch_size = {ps!r}: expected an odd integer in "
                            f"[{PATCH_SIZE_MIN}, {PATCH_SIZE_MAX}]")
        if isinstance(rp, bool) or not isinstance(rp, numbers.Real):
            raise UserError(f"ransac_px = {rp!r}: expected a number >= 0")
        object.__setattr__(self, "fast_threshold", int(ft))
        object.__setattr__(self, "patch_size", int(ps))
        object.__setattr__(self, "ransac_px", float(rp))
        check_range("fast_threshold", self.fast_threshold, 0, FAST_THRESHOLD_MAX)
        check_range("patch_size", self.patch_size, PATCH_SIZE_MIN, PATCH_SIZE_MAX)
        if self.patch_size % 2 != 1:
            raise UserError(f"patch_size = {self.patch_size}: expected an odd integer in "
                            f"[{PATCH_SIZE_MIN}, {PATCH_SIZE_MAX}]")
        check_range("ransac_px", self.ransac_px, 0.0)


def load_frontend_preset(path: str | Path, require_params: bool = False) -> tuple[FrontendConfig, FrontendParams]:
    """Load a preset YAML (``frontend:`` and ``params:`` sections; missing ones: defaults).

    ``require_params``: refuse a file without a ``params:`` mapping (a static baseline's preset
    must say which parameters it runs).
    """
    if require_params and not isinstance(read_yaml_mapping(path).get("params"), dict):
        raise UserError(f"{path}: no params: section; expected a frontend preset with params: "
                        "fast_threshold, patch_size, ransac_px (as configs/frontend/*.yaml)")
    return (load_yaml_config(FrontendConfig, path, "frontend"),
            load_yaml_config(FrontendParams, path, "params"))
