"""The OpenVINS-style monocular KLT frontend with per-frame parameters and measured counters.

Usage::

    fe = KLTFrontend(FrontendConfig(), K)          # K: (3, 3) pinhole intrinsics, px
    for gray in frames:                            # (H, W) uint8, same size every frame
        res = fe.update(gray, FrontendParams(fast_threshold=20, patch_size=15, ransac_px=2.0))
    fe.reset()                                     # back to the state of a new frontend

One ``update(gray_t, params)`` (OpenVINS TrackKLT::feed_monocular, monocular, no mask):

1. ``equalise``: histogram equalisation (``config.histogram``); for ``HISTOGRAM`` only
   ``cv2.equalizeHist``'s table is made here (``pyramid.equalize_lut``) and applied as level 0
   is written in step 2, so the section times differ from a separate equalisation pass.
2. ``pyramid``: padded pyramid and Scharr gradients of the equalised frame
   (``config.pyr_levels`` as OpenCV maxLevel); kept for the next update, so every frame's
   pyramid is built once. Its level 0 is the equalised frame detection runs on.
3. If there are no live tracks (first update, after ``reset()``, or after every track was
   lost): ``detect`` on the *current* frame (grid FAST, see ``fast_grid``); the detections
   become live tracks born at this update, nothing is tracked, counters are 0.
4. Otherwise:
   a. ``detect``: top up on the *previous* frame: prune the live tracks (border, min distance:
      pruned tracks are dropped for good), then grid FAST with ``params.fast_threshold``; new
      tracks are born on the previous frame at their refined corner.
   b. ``klt``: pyramidal LK from the previous to the current pyramid for all those points
      (the live tracks that survived pruning, then the new corners), initial guess = previous position, window
      ``params.patch_size``, levels ``min(pyr_levels, OpenCV's limit for that window)``.
   c. ``ransac``: if at least ``config.ransac_min_points`` points went into KLT, RANSAC
      fundamental matrix on all of them (KLT failures included, as OpenVINS does) in normalised
      coordinates ``((u - cx) / fx, (v - cy) / fy)`` (for a distorted camera: the undistorted
      normalised points of the ``undistort`` function, as OpenVINS does) with threshold
      ``params.ransac_px / max(fx, fy)`` (0 means OpenCV's fallback, 3 normalised units: no
      rejection in practice) and ``config.ransac_confidence``; else skipped.
   d. A track survives if KLT status, RANSAC inlier (or RANSAC skipped) and its new position is
      inside the image (``x >= 0, y >= 0, int(x) < W, int(y) < H``).

Deviations from OpenVINS, on purpose: OpenVINS resets all tracks when fewer than 10 points
reach ``perform_matching`` (FRONTEND.md instead skips RANSAC and keeps KLT's verdict: done
here), OpenCV runs LMedS instead of RANSAC for 10..14 points (RANSAC here), and OpenVINS builds
each pyramid with one fixed window while here the level count follows the current window.

UpdateResult (one per update; N = live tracks after the update, in id order of birth):

* ``ids`` (N,) int64: track ids from a counter that starts at 0 and only grows (``reset()``
  restarts it: ids are unique between resets).
* ``pts`` (N, 2) float32: current position (x right, y down, px, pixel centres at integers).
* ``ages`` (N,) int32: updates since the track's first observation; 0 for tracks born on the
  current frame (step 3), 1 for a track detected on the previous frame and tracked to this one.
* ``prev_pts`` (N, 2) float32: position in the previous frame (for new tracks, their refined
  corner there); NaN for tracks born on the current frame (only in step-3 updates, where all
  rows are NaN). ``pts - prev_pts`` is the measured flow for EPE against ground truth.
* ``n_features``: the raw feature count, points handed to KLT (live tracks that survived
  pruning + new detections); in a step-3 update, the number of detections.
* ``n_tracked``: tracks carried from the previous to this frame (rows with finite
  ``prev_pts``); 0 in a step-3 update.
* ``n_detected``: corners added this update (on the previous frame in step 4, current in 3).
* ``n_klt``: KLT iterations (computed updates) summed over all points and pyramid levels.
* ``n_ransac``: RANSAC iterations executed (0 when skipped).
* ``N_ransac``: correspondences given to RANSAC (0 when skipped).
* ``n_lost_klt``, ``n_lost_ransac``, ``n_lost_border``: points dropped in 4d by each test
  (a point failing several counts under the first of KLT, RANSAC, border).
* ``klt_levels``: coarsest pyramid level used by KLT (-1 if KLT did not run).
* ``detected_on_current``: True for a step-3 update.
* ``rejected_pts`` (M, 2) float32: KLT's new positions of the points RANSAC rejected (what a
  track-overlay video draws); empty when RANSAC did not run.
* ``timings_s``: wall seconds per section: ``equalise``, ``pyramid``, ``detect``, ``klt``,
  ``ransac`` (0.0 when a section did not run) and ``total`` (the whole call).
* ``params``: the FrontendParams applied.
* ``frame_index``: updates since the last reset, this one included, minus 1 (0 for the first).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from numba import njit

from vo_rl.frontend.config import FrontendConfig, FrontendParams, HistogramMethod
from vo_rl.frontend.fast_grid import GridDetector
from vo_rl.frontend.klt import track_klt
from vo_rl.frontend.pyramid import Pyramid, build_pyramid, equalize_lut, levels_for_window
from vo_rl.frontend.ransac import ransac_fundamental

SECTIONS = ("equalise", "pyramid", "detect", "klt", "ransac", "total")


@njit(cache=True, nogil=True)
def _normalise(pts, fx, fy, cx, cy):
    """(N, 2) px -> normalised image coordinates, float32 (what OpenCV RANSAC uses); the
    arithmetic is float64, rounded once, as numpy's ``((x - cx) / fx).astype(float32)``."""
    out = np.empty(pts.shape, np.float32)
    for i in range(pts.shape[0]):
        out[i, 0] = np.float32((np.float64(pts[i, 0]) - cx) / fx)
        out[i, 1] = np.float32((np.float64(pts[i, 1]) - cy) / fy)
    return out


@njit(cache=True, nogil=True)
def _survivors(p1, status, inlier, w, h):
    """Step 4d: (alive (N,) bool, lost to KLT, to RANSAC, to the border); a point failing several
    tests counts under the first of KLT, RANSAC, border."""
    n = p1.shape[0]
    alive = np.zeros(n, np.bool_)
    lost_klt = lost_ransac = lost_border = 0
    for i in range(n):
        x = p1[i, 0]
        y = p1[i, 1]
        inside = x >= 0 and y >= 0 and np.int64(x) < w and np.int64(y) < h
        if not status[i]:
            lost_klt += 1
        elif not inlier[i]:
            lost_ransac += 1
        elif not inside:
            lost_border += 1
        else:
            alive[i] = True
    return alive, lost_klt, lost_ransac, lost_border


@dataclass(frozen=True)
class UpdateResult:
    """What one frontend update produced; see the module docstring for every field."""

    ids: np.ndarray
    pts: np.ndarray
    ages: np.ndarray
    prev_pts: np.ndarray
    n_features: int
    n_tracked: int
    n_detected: int
    n_klt: int
    n_ransac: int
    N_ransac: int
    n_lost_klt: int
    n_lost_ransac: int
    n_lost_border: int
    klt_levels: int
    detected_on_current: bool
    timings_s: dict[str, float] = field(repr=False)
    params: FrontendParams
    frame_index: int
    rejected_pts: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32), repr=False)


class KLTFrontend:
    """OpenVINS-style monocular KLT frontend; see the module docstring.

    Args:
        config: fixed settings.
        K: (3, 3) camera matrix in px (fx = K[0, 0], fy = K[1, 1], cx = K[0, 2], cy = K[1, 2]).
        undistort: for a distorted camera, a function (N, 2) distorted px -> (N, 2) normalised
            undistorted coordinates (``vo_data.datasets.camera.CameraModel.undistort``, OpenCV's
            ``undistortPoints`` / ``fisheye.undistortPoints`` as OpenVINS calls them). Tracking
            stays in distorted pixels; only RANSAC sees undistorted points, with the same
            ``ransac_px / max(fx, fy)`` threshold. None: the images are undistorted (pinhole K).
    """

    def __init__(self, config: FrontendConfig, K: np.ndarray, undistort=None) -> None:
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"K must be a finite (3, 3) camera matrix with fx, fy > 0, got {K!r}")
        self.config = config
        self.K = K
        self._fx, self._fy, self._cx, self._cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        self._undistort = undistort
        self._detector = GridDetector(config)
        self._clahe = (cv2.createCLAHE(config.clahe_clip_limit, (config.clahe_tiles,) * 2)
                       if config.histogram is HistogramMethod.CLAHE else None)
        self.reset()

    def reset(self) -> None:
        """Forget all tracks, the previous frame and the id counter."""
        self._detector.reset()
        self._frame = -1
        self._next_id = 0
        self._prev_pyr: Pyramid | None = None
        self._spare_pyr: Pyramid | None = None
        self._prev_eq: np.ndarray | None = None
        self._pts = np.zeros((0, 2), np.float32)
        self._ids = np.zeros(0, np.int64)
        self._birth = np.zeros(0, np.int64)
        self._shape: tuple[int, int] | None = None
        self._levels: dict[int, int] = {}  # KLT levels per window, for this frame size

    @property
    def n_live(self) -> int:
        """Number of live tracks."""
        return int(self._ids.shape[0])

    def _equalise(self, gray: np.ndarray) -> np.ndarray:
        method = self.config.histogram
        if method is HistogramMethod.HISTOGRAM:
            return cv2.equalizeHist(gray)
        if method is HistogramMethod.CLAHE:
            return self._clahe.apply(gray)
        return np.ascontiguousarray(gray)

    def _new_ids(self, n: int) -> np.ndarray:
        ids = np.arange(self._next_id, self._next_id + n, dtype=np.int64)
        self._next_id += n
        return ids

    def update(self, gray_u8: np.ndarray, params: FrontendParams) -> UpdateResult:
        """Process one (H, W) uint8 grey frame with the given parameters."""
        t_start = time.perf_counter()
        gray = self._checked(gray_u8, params)
        cfg = self.config
        times = dict.fromkeys(SECTIONS, 0.0)
        self._frame += 1
        self._shape = gray.shape
        h, w = gray.shape

        t = time.perf_counter()
        if cfg.histogram is HistogramMethod.HISTOGRAM:
            src, lut = gray, equalize_lut(gray)  # applied while level 0 is written
        else:
            src, lut = self._equalise(gray), None
        times["equalise"] = time.perf_counter() - t

        t = time.perf_counter()
        pyr = build_pyramid(src, cfg.pyr_levels, out=self._spare_pyr, lut=lut)
        eq = pyr.level(0)
        times["pyramid"] = time.perf_counter() - t

        n_klt = n_ransac = N_ransac = 0
        lost_klt = lost_ransac = lost_border = 0
        klt_levels = -1
        rejected = np.zeros((0, 2), np.float32)
        if self.n_live == 0:
            t = time.perf_counter()
            keep, new_pts = self._detector.top_up(eq, self._pts, params.fast_threshold)
            times["detect"] = time.perf_counter() - t
            ids = self._new_ids(new_pts.shape[0])
            pts = new_pts
            birth = np.full(ids.shape[0], self._frame, np.int64)
            prev_pts = np.full_like(pts, np.nan)
            n_features = n_detected = int(pts.shape[0])
            n_tracked = 0
            on_current = True
        else:
            t = time.perf_counter()
            keep, new_pts = self._detector.top_up(self._prev_eq, self._pts, params.fast_threshold)
            times["detect"] = time.perf_counter() - t
            n_detected = int(new_pts.shape[0])
            p0 = np.concatenate([self._pts[keep], new_pts]).astype(np.float32)
            ids0 = np.concatenate([self._ids[keep], self._new_ids(n_detected)])
            birth0 = np.concatenate([self._birth[keep],
                                     np.full(n_detected, self._frame - 1, np.int64)])
            n_features = int(p0.shape[0])

            p1, status, n_klt, klt_levels = self._klt(pyr, p0, params.patch_size, w, h, times)
            inlier, n_ransac, N_ransac = self._ransac(p0, p1, params.ransac_px, times)

            alive, lost_klt, lost_ransac, lost_border = _survivors(p1, status, inlier, w, h)
            rejected = p1[status & ~inlier].astype(np.float32)
            ids, pts, birth, prev_pts = ids0[alive], p1[alive], birth0[alive], p0[alive]
            n_tracked = int(ids.shape[0])
            on_current = False

        self._spare_pyr, self._prev_pyr = self._prev_pyr, pyr
        self._prev_eq = eq
        self._pts, self._ids, self._birth = pts, ids, birth
        times["total"] = time.perf_counter() - t_start
        return UpdateResult(
            ids=ids.copy(), pts=pts.copy(), ages=(self._frame - birth).astype(np.int32),
            prev_pts=prev_pts.astype(np.float32), n_features=n_features, n_tracked=n_tracked,
            n_detected=n_detected, n_klt=n_klt, n_ransac=n_ransac, N_ransac=N_ransac,
            n_lost_klt=lost_klt, n_lost_ransac=lost_ransac, n_lost_border=lost_border,
            klt_levels=klt_levels, detected_on_current=on_current, timings_s=times,
            params=params, frame_index=self._frame, rejected_pts=rejected)

    def _checked(self, gray_u8: np.ndarray, params: FrontendParams) -> np.ndarray:
        """The frame as a (H, W) uint8 array of this frontend's size; TypeError/ValueError otherwise."""
        if not isinstance(params, FrontendParams):
            raise TypeError(f"params must be FrontendParams, got {type(params).__name__}")
        gray = np.asarray(gray_u8)
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"frame must be (H, W) uint8, got {gray.shape} {gray.dtype}")
        if self._shape is not None and gray.shape != self._shape:
            raise ValueError(f"frame size changed from {self._shape} to {gray.shape}; call reset()")
        return gray

    def _klt(self, pyr, p0: np.ndarray, win: int, w: int, h: int,
             times: dict[str, float]) -> tuple[np.ndarray, np.ndarray, int, int]:
        """KLT of ``p0`` from the previous pyramid into ``pyr``: (p1, status, iterations, levels)."""
        cfg = self.config
        t = time.perf_counter()
        klt_levels = self._levels.get(win)
        if klt_levels is None:
            klt_levels = min(levels_for_window(w, h, win, cfg.pyr_levels), pyr.n_levels - 1)
            self._levels[win] = klt_levels
        p1, status, iters = track_klt(self._prev_pyr, pyr, p0, None, win, klt_levels,
                                      cfg.klt_max_iter, cfg.klt_eps, cfg.klt_min_eig)
        times["klt"] = time.perf_counter() - t
        return p1, status, int(iters.sum(dtype=np.int64)), klt_levels

    def _ransac(self, p0: np.ndarray, p1: np.ndarray, ransac_px: float,
                times: dict[str, float]) -> tuple[np.ndarray, int, int]:
        """RANSAC on the normalised correspondences: (inlier mask, iterations, points), or all
        inliers and no iterations below ``ransac_min_points``."""
        cfg = self.config
        t = time.perf_counter()
        n = int(p0.shape[0])
        inlier, n_iter, n_points = np.ones(n, bool), 0, 0
        if n >= cfg.ransac_min_points:
            res = ransac_fundamental(self._normalise(p0), self._normalise(p1),
                                     ransac_px / max(self._fx, self._fy), cfg.ransac_confidence,
                                     cfg.ransac_max_iter, cfg.ransac_seed)
            inlier, n_iter, n_points = res.inliers, res.n_iter, n
        times["ransac"] = time.perf_counter() - t
        return inlier, n_iter, n_points

    def _normalise(self, pts: np.ndarray) -> np.ndarray:
        """(N, 2) px -> normalised (undistorted, when the camera is) image coordinates, float32
        (what OpenCV RANSAC uses)."""
        if self._undistort is not None:
            return np.asarray(self._undistort(pts), dtype=np.float32).reshape(-1, 2)
        return _normalise(pts, self._fx, self._fy, self._cx, self._cy)
