"""OpenVINS grid FAST: per-cell agreement with cv2.FastFeatureDetector and the grid rules."""

from __future__ import annotations

import cv2
import numpy as np
from skimage import data

from vo_rl.frontend.config import FrontendConfig
from vo_rl.frontend.fast_grid import GridCounts, GridDetector


def _image(size: int = 128) -> np.ndarray:
    img = cv2.resize(data.brick()[:384, :384], (size, size), interpolation=cv2.INTER_AREA)
    return cv2.equalizeHist(img)


def test_grid_constants_follow_openvins():
    c = GridCounts.of(FrontendConfig())  # 200 points, 5x5
    assert (c.per_cell, c.eligible_below, c.skip_below) == (9, 4, 20)
    c = GridCounts.of(FrontendConfig(num_pts=30, grid_x=4, grid_y=4))
    assert (c.per_cell, c.eligible_below, c.skip_below) == (2, 1, 15)


def _opencv_cells(img, mask, cells, thr, k, sx, sy):
    """Step 4 with plain OpenCV at the given threshold, every cell searched once."""
    fast = cv2.FastFeatureDetector_create(thr, True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16)
    expected = []
    for cx, cy in cells:
        kps = fast.detect(img[cy * sy:(cy + 1) * sy, cx * sx:(cx + 1) * sx].copy())
        kps = sorted(kps, key=lambda kp: -kp.response)[:k]  # sorted() is stable
        for kp in kps:
            x, y = kp.pt[0] + cx * sx, kp.pt[1] + cy * sy
            if mask[int(y), int(x)] <= 127:
                expected.append((x, y))
    return np.array(expected, np.float32).reshape(-1, 2)


def test_cells_match_opencv_on_crops():
    img = _image(128)
    cfg = FrontendConfig(num_pts=64, grid_x=4, grid_y=3)
    det = GridDetector(cfg)
    k = GridCounts.of(cfg).per_cell
    cells = [(cx, cy) for cx in range(4) for cy in range(3)]
    mask = np.zeros_like(img)
    mask[40:60, 40:90] = 255
    for thr in (5, 20, 60):
        det.reset()
        expected = _opencv_cells(img, mask, cells, thr, k, 128 // 4, 128 // 3)
        np.testing.assert_array_equal(det.detect_cells(img, mask, cells, thr), expected)
        assert len(expected) > 0


class _CountingFast:
    """cv2.FastFeatureDetector that records the thresholds it is run at."""

    def __init__(self, fast):
        self.fast, self.thresholds = fast, []

    def setThreshold(self, t):
        self._t = t
        self.fast.setThreshold(t)

    def detect(self, img):
        self.thresholds.append(self._t)
        return self.fast.detect(img)


def test_threshold_hints_keep_opencvs_corners():
    """The second search of a cell starts at a higher threshold (the hint); whether that finds
    enough corners (noisy frames) or not (a smooth frame after a noisy one: the fallback to the
    requested threshold), the corners are plain OpenCV's at the requested threshold."""
    rng = np.random.default_rng(3)
    base = _image(160).astype(np.float64)
    noisy = [np.clip(base + rng.normal(0, s, base.shape), 0, 255).astype(np.uint8) for s in (25, 12, 40)]
    smooth = cv2.GaussianBlur(_image(160), (0, 0), 2.5)
    cfg = FrontendConfig(num_pts=100, grid_x=4, grid_y=4)
    det = GridDetector(cfg)
    det._fast = spy = _CountingFast(det._fast)
    k = GridCounts.of(cfg).per_cell
    cells = [(cx, cy) for cx in range(4) for cy in range(4)]
    mask = np.zeros((160, 160), np.uint8)
    mask[50:80, 20:140] = 255
    hinted = fell_back = 0
    for thr in (0, 10, 25):
        for img in noisy + [smooth] + noisy[:1]:
            spy.thresholds.clear()
            got = det.detect_cells(img, mask, cells, thr)
            np.testing.assert_array_equal(got, _opencv_cells(img, mask, cells, thr, k, 40, 40))
            hinted += sum(t > thr for t in spy.thresholds)
            fell_back += len(spy.thresholds) - len(cells)  # cells searched twice
    assert hinted > 0, "the hinted path was never taken"
    assert fell_back > 0, "the fallback path was never taken"


def test_prune_border_min_distance_and_mask():
    cfg = FrontendConfig(num_pts=50, grid_x=2, grid_y=2, min_px_dist=10, border_px=5)
    det = GridDetector(cfg)
    pts = np.array([[3, 50],     # within 5 px of the border: dropped
                    [50, 50],    # kept
                    [55, 57],    # same 10-px cell as the previous one: dropped
                    [50.5, 61],  # next cell down: kept
                    [60, 7],     # kept, but its mask square would leave the image
                    [120, 15]],  # in the partial last occupancy column (128 // 10 = 12): dropped
                   np.float32)
    keep, occ, counts, mask = det.prune((128, 128), pts)
    np.testing.assert_array_equal(keep, [False, True, False, True, True, False])
    assert occ.shape == (12, 12)
    assert occ.sum() == 3 and occ[5, 5] and occ[6, 5] and occ[0, 6]
    np.testing.assert_array_equal(counts, [[3, 0], [0, 0]])
    expected = np.zeros((128, 128), np.uint8)
    expected[40:61, 40:61] = 255
    expected[51:72, 40:61] = 255
    np.testing.assert_array_equal(mask, expected)


def test_top_up_rules():
    img = _image(128)
    cfg = FrontendConfig(num_pts=40, grid_x=2, grid_y=2, min_px_dist=8)
    det = GridDetector(cfg)
    keep, new = det.top_up(img, np.zeros((0, 2), np.float32), 10)
    assert keep.shape == (0,) and new.shape[0] > 10
    assert new.shape[0] <= 4 * GridCounts.of(cfg).per_cell
    cell = (new // 8).astype(int)
    assert len({tuple(c) for c in cell}) == len(cell)  # one corner per occupancy cell
    # sub-pixel refinement happened (FAST corners are integers)
    assert np.any(np.abs(new - np.round(new)) > 1e-3)
    # enough points already: fewer than min(20, 0.5 num_pts) = 20 missing -> no detection,
    # even though the top-right cell is empty
    spread = np.array([[x, y] for x in (12, 22, 32, 42, 52) for y in (12, 30, 70, 90, 110)], np.float32)
    keep2, new2 = det.top_up(img, spread, 10)
    assert keep2.all() and new2.shape[0] == 0
    keep2, new2 = det.top_up(img, spread[:19], 10)  # 21 missing: detect
    assert keep2.all() and new2.shape[0] > 0
    full = np.array([[x, y] for x in range(12, 120, 9) for y in range(12, 120, 9)], np.float32)
    keep3, new3 = det.top_up(img, full, 10)
    assert keep3.all() and new3.shape[0] == 0
    # a cell already holding enough points is not searched
    quarter = full[(full[:, 0] < 64) & (full[:, 1] < 64)][:12]
    _, new4 = det.top_up(img, quarter, 10)
    assert new4.shape[0] > 0 and not np.any((new4[:, 0] < 64) & (new4[:, 1] < 64))
