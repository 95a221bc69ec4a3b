"""OpenVINS grid FAST detection with min-distance masking (TrackKLT::perform_detection_monocular).

The FAST corners themselves come from ``cv2.FastFeatureDetector`` (TYPE_9_16, non-max
suppression) run on each grid cell's crop, as OpenVINS's Grider_GRID does; this module is the
OpenVINS bookkeeping around it:

1. Existing points are kept in order unless they lie within ``border_px`` of the border or share
   a ``min_px_dist`` occupancy cell with an earlier kept point. Each kept point marks its
   occupancy cell, counts toward its grid cell, and masks the square
   ``[x - d, x + d] x [y - d, y + d]`` (d = min_px_dist, inclusive) when it fits in the image.
2. Detection is skipped when fewer than ``min(20, int(0.5 num_pts))`` points are missing.
3. A grid cell (``int(W / grid_x)`` x ``int(H / grid_y)`` px) is eligible when it holds fewer
   than ``max(1, int(0.5 (int(num_pts / (gx gy)) + 1)))`` kept points. Cells are visited
   column-major (x outer, y inner) as in OpenVINS.
4. In each eligible cell, FAST(threshold) on the crop; the strongest
   ``int(num_pts / (gx gy)) + 1`` by response (ties: OpenCV's raster order, a stable sort; OpenVINS
   uses std::sort, whose tie order is unspecified), then those on the mask are dropped.
5. All new corners are refined with ``cv2.cornerSubPix`` (half window 5, COUNT|EPS 20, 0.001),
   then accepted in order unless their occupancy cell is already taken.

Step 4 keeps 9 of what can be tens of thousands of corners in a noisy 640 px image, and turning
OpenCV's keypoints into arrays costs as much as finding them. So a cell is searched first at a
higher threshold ``t' > t`` (a hint: :data:`HINT_FRACTION` of the cell's k-th strongest response
the last time it was searched) and at ``t`` only when ``t'`` finds fewer than k corners. The
result is the same corners in the same order, because with non-max suppression the corners
FAST(t) keeps with a response >= t' are exactly the corners FAST(t') keeps:

- a corner's response (OpenCV's ``cornerScore``) is A - 1, where A is the largest over the
  circle's 9-pixel arcs of the smallest brightness step along the arc, and it does not depend on
  the threshold; a pixel is a corner at t when A > t;
- non-max suppression keeps a corner when its response beats all 8 neighbours' (0 for
  non-corners). A neighbour that is a corner at t but not at t' (t < A_n <= t') has a response
  below t' <= the corner's, so it never decides the comparison either way.

So when FAST(t') finds k or more corners, the k strongest of FAST(t) are the k strongest of
FAST(t'), with the same ties in the same raster order. The hint only changes the time taken
(``tests/vo_rl/frontend/test_frontend_fast_grid.py`` checks the equality against plain OpenCV).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from vo_rl.frontend.config import FrontendConfig

MIN_FEAT_PERCENT = 0.5
#: A cell is searched first at this share of its k-th strongest response from its last search
#: (module docstring). Any value gives the same corners; 0.75 measured fastest on the hard 640 px
#: training scenes, and a minimum gap to the requested threshold bought nothing (docs/frontend.md).
HINT_FRACTION = 0.75


@njit(cache=True, nogil=True)
def _prune_existing(pts, width, height, edge, min_px_dist, grid_x, grid_y, keep, occ, cell_count, mask):
    """Step 1 of the module docstring; fills keep, occ, cell_count and mask in place."""
    size_x = np.float32(width) / np.float32(grid_x)
    size_y = np.float32(height) / np.float32(grid_y)
    close_w = occ.shape[1]
    close_h = occ.shape[0]
    d = min_px_dist
    for i in range(pts.shape[0]):
        keep[i] = False
        px = pts[i, 0]
        py = pts[i, 1]
        if not (np.isfinite(px) and np.isfinite(py)):
            continue
        x = int(px)
        y = int(py)
        if x < edge or x >= width - edge or y < edge or y >= height - edge:
            continue
        xc = int(px / np.float32(min_px_dist))
        yc = int(py / np.float32(min_px_dist))
        if xc < 0 or xc >= close_w or yc < 0 or yc >= close_h:
            continue
        xg = int(np.floor(px / size_x))
        yg = int(np.floor(py / size_y))
        if xg < 0 or xg >= grid_x or yg < 0 or yg >= grid_y:
            continue
        if occ[yc, xc]:
            continue
        keep[i] = True
        occ[yc, xc] = True
        if cell_count[yg, xg] < 255:
            cell_count[yg, xg] += 1
        if x - d >= 0 and x + d < width and y - d >= 0 and y + d < height:
            mask[y - d:y + d + 1, x - d:x + d + 1] = 255


@njit(cache=True, nogil=True)
def _select_cells(xy, resp, bounds, origins, k, mask, out):
    """Step 4 after FAST: per cell (kps ``bounds[c]:bounds[c+1]``, crop coords) the ``k``
    strongest (stable: ties keep OpenCV's raster order), shifted to image px, kept where
    ``mask <= 127``; written to ``out`` in cell order, returns how many."""
    n = 0
    for c in range(bounds.shape[0] - 1):
        lo = bounds[c]
        hi = bounds[c + 1]
        order = np.argsort(-resp[lo:hi], kind="mergesort")
        for j in range(min(k, hi - lo)):
            i = lo + order[j]
            x = xy[i, 0] + origins[c, 0]
            y = xy[i, 1] + origins[c, 1]
            if mask[int(y), int(x)] <= 127:
                out[n, 0] = x
                out[n, 1] = y
                n += 1
    return n


@njit(cache=True, nogil=True)
def _accept(corners, d, occ):
    """Step 5b: accept corners in order unless their occupancy cell is taken (marks it)."""
    accepted = np.zeros(corners.shape[0], np.bool_)
    for i in range(corners.shape[0]):
        xc = int(corners[i, 0] / d)  # truncation toward zero, OpenVINS's (int) cast
        yc = int(corners[i, 1] / d)
        if 0 <= xc < occ.shape[1] and 0 <= yc < occ.shape[0] and not occ[yc, xc]:
            occ[yc, xc] = True
            accepted[i] = True
    return accepted


@dataclass(frozen=True)
class GridCounts:
    """Derived OpenVINS grid constants for one config."""

    per_cell: int  # strongest corners kept per cell: int(num_pts / (gx gy)) + 1
    eligible_below: int  # a cell is eligible if it holds fewer kept points than this
    skip_below: int  # detection skipped when fewer points than this are missing

    @classmethod
    def of(cls, cfg: FrontendConfig) -> "GridCounts":
        per_cell = int(cfg.num_pts / (cfg.grid_x * cfg.grid_y)) + 1
        return cls(per_cell, max(1, int(MIN_FEAT_PERCENT * per_cell)),
                   min(20, int(MIN_FEAT_PERCENT * cfg.num_pts)))


class GridDetector:
    """OpenVINS top-up detection on one image; see the module docstring."""

    def __init__(self, cfg: FrontendConfig) -> None:
        self.cfg = cfg
        self.counts = GridCounts.of(cfg)
        self._fast = cv2.FastFeatureDetector_create(threshold=20, nonmaxSuppression=True,
                                                    type=cv2.FAST_FEATURE_DETECTOR_TYPE_9_16)
        self._subpix_crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                             cfg.subpix_max_iter, cfg.subpix_eps)
        self._kth: dict[tuple[int, int], float] = {}  # cell -> k-th strongest response, last search

    def reset(self) -> None:
        """Forget the per-cell threshold hints (they change only the time a search takes)."""
        self._kth.clear()

    def prune(self, image_shape: tuple[int, int], pts: np.ndarray):
        """Step 1: (keep (N,) bool, occupancy (H//d, W//d) bool, cell counts (gy, gx), mask (H, W) uint8)."""
        cfg = self.cfg
        h, w = image_shape
        occ = np.zeros((int(h / cfg.min_px_dist), int(w / cfg.min_px_dist)), np.bool_)
        counts = np.zeros((cfg.grid_y, cfg.grid_x), np.int64)
        mask = np.zeros((h, w), np.uint8)
        p = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 2)
        keep = np.zeros(p.shape[0], np.bool_)
        _prune_existing(p, w, h, cfg.border_px, cfg.min_px_dist, cfg.grid_x, cfg.grid_y,
                        keep, occ, counts, mask)
        return keep, occ, counts, mask

    def eligible_cells(self, counts: np.ndarray) -> list[tuple[int, int]]:
        """Step 3: (cell_x, cell_y) of eligible cells, x outer, y inner."""
        return [(cx, cy) for cx in range(self.cfg.grid_x) for cy in range(self.cfg.grid_y)
                if counts[cy, cx] < self.counts.eligible_below]

    def detect_cells(self, image: np.ndarray, mask: np.ndarray, cells: list[tuple[int, int]],
                     threshold: int) -> np.ndarray:
        """Step 4: raw integer FAST corners (M, 2) float32 in image px, in cell order."""
        h, w = image.shape
        sx, sy = w // self.cfg.grid_x, h // self.cfg.grid_y
        k = self.counts.per_cell
        threshold = int(threshold)
        xy_all: list[np.ndarray] = []
        resp_all: list[np.ndarray] = []
        bounds = [0]
        origins = []
        for cx, cy in cells:
            x0, y0 = cx * sx, cy * sy
            if x0 + sx > w or y0 + sy > h:
                continue
            crop = image[y0:y0 + sy, x0:x0 + sx]
            kps = ()
            hinted = int(HINT_FRACTION * self._kth.get((cx, cy), 0))
            if hinted > threshold:
                self._fast.setThreshold(hinted)
                kps = self._fast.detect(crop)
            if len(kps) < k:
                self._fast.setThreshold(threshold)
                kps = self._fast.detect(crop)
            resp = np.fromiter((kp.response for kp in kps), np.float32, len(kps))
            self._kth[(cx, cy)] = float(np.partition(resp, resp.size - k)[resp.size - k]) if resp.size >= k else 0
            if not kps:
                continue
            xy_all.append(cv2.KeyPoint_convert(kps).reshape(-1, 2))
            resp_all.append(resp)
            bounds.append(bounds[-1] + len(kps))
            origins.append((x0, y0))
        if not xy_all:
            return np.zeros((0, 2), np.float32)
        # the per-cell ranking and mask test run in numba
        out = np.empty((bounds[-1], 2), np.float32)
        n = _select_cells(np.concatenate(xy_all), np.concatenate(resp_all), np.array(bounds, np.int64),
                          np.array(origins, np.float32), k, mask, out)
        return out[:n]

    def refine(self, image: np.ndarray, corners: np.ndarray) -> np.ndarray:
        """Step 5a: ``cv2.cornerSubPix`` of (M, 2) corners."""
        if corners.shape[0] == 0:
            return corners
        hw = self.cfg.subpix_half_win
        ref = cv2.cornerSubPix(image, corners.reshape(-1, 1, 2).copy(), (hw, hw), (-1, -1),
                               self._subpix_crit)
        return ref.reshape(-1, 2).astype(np.float32)

    def top_up(self, image: np.ndarray, pts: np.ndarray, threshold: int
               ) -> tuple[np.ndarray, np.ndarray]:
        """Run steps 1-5 on ``image`` (H, W) uint8 with existing (N, 2) float32 ``pts``.

        Returns:
            keep: (N,) bool, existing points that survive step 1.
            new_pts: (M, 2) float32 refined new corners, in the order they get ids.
        """
        keep, occ, counts, mask = self.prune(image.shape, pts)
        needed = self.cfg.num_pts - int(keep.sum())
        if needed < self.counts.skip_below:
            return keep, np.zeros((0, 2), np.float32)
        cells = self.eligible_cells(counts)
        if not cells:
            return keep, np.zeros((0, 2), np.float32)
        corners = self.refine(image, self.detect_cells(image, mask, cells, threshold))
        accepted = _accept(corners, np.float32(self.cfg.min_px_dist), occ)
        return keep, corners[accepted]
