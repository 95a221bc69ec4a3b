"""The contact sheet: the PNG opens with the announced size, each panel shows the frame it names
(checked against the store's pixels), flow colours follow the HSV wheel (checked with colorsys),
every store kind previews, bad options give one line."""

from __future__ import annotations

import colorsys

import cv2
import numpy as np
import pytest

from conftest import run_vo_data
from vo_data import store
from vo_data.geometry import FlowMask
from vo_data.preview import MASK_STYLE, flow_to_rgb, flow_wheel, frame_label, mask_to_rgb, preview
from vo_data.stages.upsample import UpsampleConfig, upsample

KEY = "Fixture/Data_easy/P000"


def panel(png: np.ndarray, box) -> np.ndarray:
    x0, y0, x1, y1 = box
    return png[y0:y1, x0:x1].astype(np.float64)


def test_sheet_size_and_panels_show_the_named_frames(fixture_store, tmp_path):
    out = tmp_path / "sheet.png"
    sheet = preview(fixture_store, KEY, out, frames="0,10,-1", panel_px=192)
    png = cv2.cvtColor(cv2.imread(str(out), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert png.shape == (sheet.height, sheet.width, 3)
    assert sheet.frames == [0, 10, 39]
    assert sheet.columns == ["RGB", "depth [m]", "flow t -> t+1", "flow mask", "nominal", "blur", "blur_noise"]
    grp = store.open_store(fixture_store)[KEY]
    for r, i in enumerate(sheet.frames):
        x0, y0, x1, y1 = sheet.boxes[(r, "RGB")]
        want = cv2.resize(np.asarray(grp["rgb"][i]), (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
        got = panel(png, (x0, y0, x1, y1))
        assert np.abs(got - want).mean() < 6, (i, np.abs(got - want).mean())
        others = [j for j in (0, 10, 39) if j != i]  # and it is not some other frame
        for j in others:
            other = cv2.resize(np.asarray(grp["rgb"][j]), (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
            assert np.abs(got - other).mean() > np.abs(got - want).mean() + 3
        gray = cv2.resize(np.asarray(grp["images/blur"][i]), (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST)
        assert np.abs(panel(png, sheet.boxes[(r, "blur")]) - gray[..., None]).mean() < 6
    # mask panel of frame 0: the colours of its codes
    m = cv2.resize(np.asarray(grp["flow_mask"][0]), (192, 192), interpolation=cv2.INTER_NEAREST)
    got = panel(png, sheet.boxes[(0, "flow mask")])
    inner = cv2.erode((m == FlowMask.VALID).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    np.testing.assert_allclose(got[inner].mean(axis=0), MASK_STYLE[FlowMask.VALID][0], atol=3)
    # the last frame has no flow: a grey placeholder, not a colour
    last_flow = panel(png, sheet.boxes[(2, "flow t -> t+1")])[10:-10, 10:-10]
    assert np.ptp(last_flow.reshape(-1, 3).mean(axis=0)) < 3


def test_flow_colours_follow_the_hsv_wheel():
    angles = np.deg2rad(np.arange(0, 360, 45))
    for mag_frac in (1.0, 0.5):
        flow = np.stack([np.cos(angles), np.sin(angles)], axis=-1)[None].astype(np.float32) * 4.0 * mag_frac
        rgb = flow_to_rgb(flow, max_px=4.0)[0].astype(float)
        for k, a in enumerate(np.rad2deg(angles)):
            want = np.array(colorsys.hsv_to_rgb(a / 360.0, 1.0, mag_frac)) * 255
            np.testing.assert_allclose(rgb[k], want, atol=4, err_msg=f"{a} deg, {mag_frac}")
    # right is red, down (image v > 0) is a quarter turn on; over the scale saturates
    assert tuple(flow_to_rgb(np.array([[[9.0, 0.0]]], np.float32), 3.0)[0, 0]) == (255, 0, 0)
    wheel = flow_wheel(65, 2.0)
    assert tuple(wheel[32, 64]) == tuple(flow_to_rgb(np.array([[[2.0, 0.0]]], np.float32), 2.0)[0, 0])
    assert tuple(wheel[0, 0]) == (255, 255, 255) and tuple(wheel[32, 32]) == (0, 0, 0)


def test_mask_colours():
    codes = np.array([[FlowMask.VALID, FlowMask.OCCLUDED, FlowMask.OUT_OF_VIEW, 7]], np.uint8)
    rgb = mask_to_rgb(codes)
    assert [tuple(c) for c in rgb[0]] == [MASK_STYLE[FlowMask.VALID][0], MASK_STYLE[FlowMask.OCCLUDED][0],
                                         MASK_STYLE[FlowMask.OUT_OF_VIEW][0], (255, 0, 255)]


def test_labels_tell_source_from_re_rendered():
    assert frame_label(8, 0.2, 2.0).splitlines() == ["frame 8", "t = 0.200 s", "source frame 2"]
    assert "re-rendered" in frame_label(9, 0.225, 2.25) and "(2..3)" in frame_label(9, 0.225, 2.25)
    assert frame_label(3, 0.3, None).endswith("source frame")


def test_every_store_kind_previews(fixture_store, tmp_path, monkeypatch, capsys):
    up = tmp_path / "up.zarr"
    upsample(fixture_store, up, UpsampleConfig(rate_hz=30.0), trajectories=[KEY], show_progress=False)
    out = tmp_path / "up.png"
    code, stdout, err = run_vo_data(monkeypatch, capsys, "preview", up, "--trajectory", KEY, "--frames",
                                    "0,1,2", "--out", out)
    assert code == 0, err
    assert "valid (holes red)" in stdout and str(out) in stdout
    png = cv2.imread(str(out))
    sheet = preview(str(up), KEY, out, frames="0,1,2")
    assert png.shape[:2] == (sheet.height, sheet.width) and "valid (holes red)" in sheet.columns
    # holes are drawn red where valid is False, grey elsewhere
    grp = store.open_store(str(up))[KEY]
    valid = np.asarray(grp["valid"][1])
    x0, y0, x1, y1 = sheet.boxes[(1, "valid (holes red)")]
    v = cv2.resize(valid.astype(np.uint8), (x1 - x0, y1 - y0), interpolation=cv2.INTER_NEAREST).astype(bool)
    got = cv2.cvtColor(png, cv2.COLOR_BGR2RGB)[y0:y1, x0:x1].astype(int)
    grey = np.abs(got[..., 0] - got[..., 1]) < 3
    assert grey[cv2.erode(v.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)].mean() > 0.99
    # the default: first complete trajectory, evenly spaced frames
    sheet = preview(fixture_store, None, tmp_path / "d.png")
    assert sheet.frames == [0, 13, 26, 39]


@pytest.mark.parametrize("args, needle", [
    (("--frames", "0,99"), "frame 99 is outside"),
    (("--frames", "zero"), "'zero' is not an integer"),
    (("--out", "sheet.jpg"), "expected a .png path"),
    (("--trajectory", "Fixture/Data_easy/P777"), "no trajectory 'Fixture/Data_easy/P777'"),
])
def test_bad_options_one_line(args, needle, fixture_store, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    code, _, err = run_vo_data(monkeypatch, capsys, "preview", fixture_store, *args)
    assert code == 2 and needle in err and err.count("\n") == 1, err
    assert not list(tmp_path.glob("*.png"))
