"""The faster frontend update tracks every point to the same bits as the implementation before it.

Issue 13 made the update cheaper without changing a single tracked position. What changed:
histogram equalisation (a numba histogram and OpenCV's table, applied while pyramid level 0 is
written), the pyramid build (levels written in place, borders filled in place), the FAST
bookkeeping (one keypoint conversion per frame, ranking and acceptance in numba) and the update's
own glue (normalisation, survivor tests). ``_ReferenceFrontend`` below is a frozen copy of the
computation before that change, built from OpenCV calls (``cv2.equalizeHist``,
``cv2.copyMakeBorder``, ``cv2.Scharr``, ``cv2.pyrDown``, ``cv2.FastFeatureDetector``,
``cv2.cornerSubPix``) and the unchanged KLT and RANSAC kernels; the tests compare the two bit for
bit on fixture frames in every regime and at several parameter settings.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vo_rl.frontend import FrontendConfig, FrontendParams, KLTFrontend
from vo_rl.frontend.fast_grid import GridDetector
from vo_rl.frontend.klt import track_klt
from vo_rl.frontend.pyramid import allocate_pyramid, build_pyramid, equalize_lut, levels_for_window
from vo_rl.frontend.ransac import ransac_fundamental


def _reference_pyramid(eq: np.ndarray, max_level: int):
    """build_pyramid before issue 13: copyMakeBorder of each level, then full-image Scharr."""
    h, w = eq.shape
    out = allocate_pyramid(w, h, max_level)
    p = out.pad
    prev = None
    for k in range(out.n_levels):
        src = eq if k == 0 else cv2.pyrDown(prev, dstsize=(int(out.width[k]), int(out.height[k])))
        cv2.copyMakeBorder(src, p, p, p, p, cv2.BORDER_REFLECT_101, dst=out._block(out.img, k))
        gx, gy = out.grad(k)
        cv2.Scharr(src, cv2.CV_16S, 1, 0, dst=gx)
        cv2.Scharr(src, cv2.CV_16S, 0, 1, dst=gy)
        prev = src
    return out


def _reference_top_up(det: GridDetector, image: np.ndarray, pts: np.ndarray, threshold: int):
    """GridDetector.top_up before issue 13 (per-cell numpy ranking, Python acceptance loop)."""
    cfg = det.cfg
    keep, occ, counts, mask = det.prune(image.shape, pts)
    if cfg.num_pts - int(keep.sum()) < det.counts.skip_below:
        return keep, np.zeros((0, 2), np.float32)
    cells = det.eligible_cells(counts)
    h, w = image.shape
    sx, sy = w // cfg.grid_x, h // cfg.grid_y
    fast = cv2.FastFeatureDetector_create(int(threshold), True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16)
    out = []
    for cx, cy in cells:
        x0, y0 = cx * sx, cy * sy
        if x0 + sx > w or y0 + sy > h:
            continue
        kps = fast.detect(np.ascontiguousarray(image[y0:y0 + sy, x0:x0 + sx]))
        if not kps:
            continue
        resp = np.fromiter((kp.response for kp in kps), np.float32, len(kps))
        order = np.argsort(-resp, kind="stable")[:det.counts.per_cell]
        xy = cv2.KeyPoint_convert(kps)[order] + np.float32([x0, y0])
        ok = mask[xy[:, 1].astype(np.int64), xy[:, 0].astype(np.int64)] <= 127
        out.append(xy[ok])
    if not out:
        return keep, np.zeros((0, 2), np.float32)
    corners = np.ascontiguousarray(np.concatenate(out), dtype=np.float32)
    if corners.shape[0] == 0:
        return keep, corners
    hw = cfg.subpix_half_win
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.subpix_max_iter, cfg.subpix_eps)
    corners = cv2.cornerSubPix(np.ascontiguousarray(image), corners.reshape(-1, 1, 2).copy(),
                               (hw, hw), (-1, -1), crit).reshape(-1, 2).astype(np.float32)
    d = np.float32(cfg.min_px_dist)
    accepted = np.zeros(corners.shape[0], bool)
    for i in range(corners.shape[0]):
        xc, yc = int(corners[i, 0] / d), int(corners[i, 1] / d)
        if 0 <= xc < occ.shape[1] and 0 <= yc < occ.shape[0] and not occ[yc, xc]:
            occ[yc, xc] = True
            accepted[i] = True
    return keep, corners[accepted]


class _ReferenceFrontend:
    """KLTFrontend.update before issue 13 (histogram method HISTOGRAM), reduced to its outputs."""

    def __init__(self, cfg: FrontendConfig, K: np.ndarray) -> None:
        self.cfg, self.K = cfg, np.asarray(K, np.float64)
        self.det = GridDetector(cfg)
        self.frame, self.next_id = -1, 0
        self.prev_pyr = self.prev_eq = None
        self.pts = np.zeros((0, 2), np.float32)
        self.ids = np.zeros(0, np.int64)
        self.birth = np.zeros(0, np.int64)

    def _normalise(self, pts: np.ndarray) -> np.ndarray:
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        out = np.empty(pts.shape, np.float64)
        out[:, 0] = (pts[:, 0] - cx) / fx
        out[:, 1] = (pts[:, 1] - cy) / fy
        return out.astype(np.float32)

    def update(self, gray: np.ndarray, p: FrontendParams) -> dict:
        cfg = self.cfg
        self.frame += 1
        h, w = gray.shape
        eq = cv2.equalizeHist(gray)
        pyr = _reference_pyramid(eq, cfg.pyr_levels)
        rec = dict(n_klt=0, n_ransac=0, N_ransac=0, lost=(0, 0, 0))
        if len(self.ids) == 0:
            _, new = _reference_top_up(self.det, eq, self.pts, p.fast_threshold)
            ids = np.arange(self.next_id, self.next_id + len(new), dtype=np.int64)
            self.next_id += len(new)
            pts, birth = new, np.full(len(new), self.frame, np.int64)
            prev_pts = np.full_like(pts, np.nan)
        else:
            keep, new = _reference_top_up(self.det, self.prev_eq, self.pts, p.fast_threshold)
            p0 = np.concatenate([self.pts[keep], new]).astype(np.float32)
            ids0 = np.concatenate([self.ids[keep],
                                   np.arange(self.next_id, self.next_id + len(new), dtype=np.int64)])
            self.next_id += len(new)
            birth0 = np.concatenate([self.birth[keep], np.full(len(new), self.frame - 1, np.int64)])
            lv = min(levels_for_window(w, h, p.patch_size, cfg.pyr_levels), pyr.n_levels - 1)
            p1, status, iters = track_klt(self.prev_pyr, pyr, p0, None, p.patch_size, lv,
                                          cfg.klt_max_iter, cfg.klt_eps, cfg.klt_min_eig)
            rec["n_klt"] = int(iters.sum())
            inlier = np.ones(len(p0), bool)
            if len(p0) >= cfg.ransac_min_points:
                res = ransac_fundamental(self._normalise(p0), self._normalise(p1),
                                         p.ransac_px / max(self.K[0, 0], self.K[1, 1]),
                                         cfg.ransac_confidence, cfg.ransac_max_iter, cfg.ransac_seed)
                inlier, rec["n_ransac"], rec["N_ransac"] = res.inliers, res.n_iter, len(p0)
            inside = ((p1[:, 0] >= 0) & (p1[:, 1] >= 0)
                      & (p1[:, 0].astype(np.int64) < w) & (p1[:, 1].astype(np.int64) < h))
            alive = status & inlier & inside
            rec["lost"] = (int((~status).sum()), int((status & ~inlier).sum()),
                           int((status & inlier & ~inside).sum()))
            ids, pts, birth, prev_pts = ids0[alive], p1[alive], birth0[alive], p0[alive]
        self.prev_pyr, self.prev_eq = pyr, eq
        self.pts, self.ids, self.birth = pts, ids, birth
        rec.update(ids=ids, pts=pts, prev_pts=prev_pts, ages=(self.frame - birth).astype(np.int32))
        return rec


@pytest.fixture(scope="module")
def regime_frames():
    """14 frames at 20 Hz of the demo's test scene (fixture room, 160 px) in all three regimes."""
    synth = pytest.importorskip("vo_data.synth")
    from vo_data.stages.augment import AugmentConfig, augment_frames

    fx = synth.fixture(1, "DemoTest", 0, size=160)
    n = 14
    poses = [fx.pose_at(0.3 + i / 20.0) for i in range(n)]
    views = [fx.render(pose) for pose in poses]
    flows = [fx.flow(poses[i], poses[i + 1], views[i][1], views[i + 1][1]) for i in range(n - 1)]
    out = augment_frames(np.stack([v[0] for v in views]), np.stack([f[0] for f in flows]),
                         np.stack([f[1] for f in flows]), 0, range(n), n, 20.0, "t", AugmentConfig())
    return {r.value: a for r, a in out.items()}, fx.K


def test_equalize_lut_is_opencvs_table():
    rng = np.random.default_rng(3)
    images = [rng.integers(0, 256, (57, 91), dtype=np.uint8),
              (rng.normal(90, 6, (64, 64)).clip(0, 255)).astype(np.uint8),  # narrow histogram
              np.full((9, 13), 77, np.uint8),  # constant: OpenCV sets every pixel to it
              np.array([[0, 255], [255, 255]], np.uint8),
              rng.integers(0, 256, (300, 301), dtype=np.uint8)[5:250, 3:299]]  # strided view
    for img in images:
        np.testing.assert_array_equal(cv2.LUT(img, equalize_lut(img)), cv2.equalizeHist(img))


@pytest.mark.parametrize("shape", [(160, 160), (97, 130), (37, 23)])
def test_pyramid_bytes_equal_the_reference(shape):
    rng = np.random.default_rng(shape[0])
    gray = cv2.GaussianBlur(rng.integers(0, 256, shape, dtype=np.uint8), (3, 3), 0)
    ref = _reference_pyramid(cv2.equalizeHist(gray), 5)
    reused = build_pyramid(rng.integers(0, 256, shape, dtype=np.uint8), 5)  # stale contents
    for out in (None, reused):
        mine = build_pyramid(gray, 5, out=out, lut=equalize_lut(gray))
        assert mine.n_levels == ref.n_levels
        for a, b in ((mine.img, ref.img), (mine.gx, ref.gx), (mine.gy, ref.gy)):
            np.testing.assert_array_equal(a, b)  # every level with its border, every gradient
    np.testing.assert_array_equal(build_pyramid(ref.level(0).copy(), 5).img, ref.img)  # no lut


@pytest.mark.parametrize("params", [(20, 15, 2.0), (40, 7, 1.0), (8, 31, 3.0), (5, 41, 0.5)])
def test_tracked_positions_bit_identical(regime_frames, params):
    scenes, K = regime_frames
    cfg = FrontendConfig(num_pts=120, grid_x=4, grid_y=4, min_px_dist=8)
    p = FrontendParams(*params)
    for regime, frames in scenes.items():
        mine, ref = KLTFrontend(cfg, K), _ReferenceFrontend(cfg, K)
        tracked = 0
        for t, frame in enumerate(frames):
            a, b = mine.update(frame, p), ref.update(frame, p)
            for key in ("ids", "pts", "prev_pts", "ages"):
                x, y = getattr(a, key), b[key]
                assert x.dtype == y.dtype and x.shape == y.shape, (regime, t, key)
                assert x.tobytes() == y.tobytes(), (regime, t, key)  # bits, NaN rows included
            assert (a.n_klt, a.n_ransac, a.N_ransac) == (b["n_klt"], b["n_ransac"], b["N_ransac"])
            assert (a.n_lost_klt, a.n_lost_ransac, a.n_lost_border) == b["lost"]
            tracked += a.n_tracked
        assert tracked > 20 * (len(frames) - 1), regime  # the comparison covered real tracks
