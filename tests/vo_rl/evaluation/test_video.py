"""Track-overlay video: every container the headless wheel writes reads back with cv2.VideoCapture
with one frame per update at the store's rate; the drawing puts each kind of point where the
update says, in its colour."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from vo_data import store as vstore
from vo_data.errors import UserError
from vo_data.regimes import Regime
from vo_rl.evaluation import video as V
from vo_rl.evaluation.track import run_track
from vo_rl.frontend.config import FrontendConfig, FrontendParams

TRAJ = "Fixture/Data_easy/P000"


def read_all(path) -> tuple[list[np.ndarray], float]:
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened()
    fps = cap.get(cv2.CAP_PROP_FPS)
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    return frames, fps


@pytest.mark.parametrize("suffix", sorted(V.CODECS))
def test_track_video_reads_back_one_frame_per_update(suffix, fixture_store, tmp_path):
    out = tmp_path / f"tracks{suffix}"
    res = run_track(fixture_store, TRAJ, Regime.BLUR, FrontendParams(), FrontendConfig(), max_frames=12,
                    video_out=out, progress=False)
    frames, fps = read_all(out)
    assert len(frames) == len(res.records) == 12
    assert fps == pytest.approx(res.rate_hz)  # real time: one video frame per store frame
    grp = vstore.open_store(fixture_store)[TRAJ]
    probe = V.TrackVideo(tmp_path / "probe.mp4", grp.attrs["width"], grp.attrs["height"], 10.0, (5, 5))
    probe.abort()
    assert frames[0].shape == (probe.size[1], probe.size[0], 3)
    assert not list(tmp_path.glob(".*tmp*"))  # the temporary file was renamed


def _update(ids, pts, ages, rejected=()):
    return SimpleNamespace(ids=np.array(ids, np.int64), pts=np.array(pts, np.float32).reshape(-1, 2),
                           ages=np.array(ages, np.int32), n_lost_klt=0,
                           rejected_pts=np.array(rejected, np.float32).reshape(-1, 2))


def test_points_drawn_in_place_and_colour(tmp_path):
    vid = V.TrackVideo(tmp_path / "x.avi", 64, 48, 10.0, grid=(4, 3), budget_ms=5.0)
    s = vid.scale
    assert s == 10 and vid.image_wh == (640, 480)  # whole-factor upscale to 640 x 480
    gray = np.full((48, 64), 128, np.uint8)
    rec = {"frame": 3, "over_budget": False, "fast_threshold": 20, "patch_size": 15, "ransac_px": 2.0,
           "n_features": 3, "epe_px_mean": 0.5, "runtime_model_ms": 1.0}
    vid.render(gray, _update([7], [(10, 10)], [4]), rec)  # track 7's first position
    img = vid.render(gray, _update([7, 8], [(20, 10), (40, 30)], [5, 0], rejected=[(50, 5)]), rec)

    def at(x, y):  # pixel centre of image pixel (x, y) in the upscaled frame
        return img[int(y * s + (s - 1) / 2), int(x * s + (s - 1) / 2)].astype(int)

    np.testing.assert_allclose(at(20, 10), V.KEPT_BGR, atol=30)      # kept track: filled green dot
    assert np.abs(at(15, 10) - np.array(V.TAIL_BGR)).max() < 40      # its tail back to (10, 10)
    assert np.abs(at(30, 20) - 128).max() <= 1                       # untouched grey elsewhere
    ring = img[int(30 * s + 4.5), int(40 * s + 4.5) + (max(3, s // 2 + 2))].astype(int)
    assert np.abs(ring - np.array(V.NEW_BGR)).max() < 90             # new detection: yellow ring
    np.testing.assert_allclose(at(50, 5), V.REJECTED_BGR, atol=80)   # RANSAC-rejected: red cross
    # grid line between cells 1 and 2 of 4 (x = 32 px), and the text strip below the image
    assert np.abs(img[200, 32 * s].astype(int) - np.array(V.GRID_BGR)).max() < 3
    assert img[vid.image_wh[1]:].max() > 200 and img.shape[:2] == (vid.size[1], vid.size[0])
    vid.abort()
    assert not (tmp_path / "x.avi").exists()


def test_bad_suffix_is_one_line(fixture_store, tmp_path):
    from typer.testing import CliRunner

    from vo_rl.cli import app

    with pytest.raises(UserError, match="expected one of"):
        V.fourcc_for(tmp_path / "x.gif")
    res = CliRunner().invoke(app, ["track", fixture_store, "--trajectory", TRAJ, "--video",
                                   str(tmp_path / "t.gif")])
    assert isinstance(res.exception, UserError) and ".gif" in str(res.exception)
