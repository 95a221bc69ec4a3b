"""The bad-input corpus: every defect gives ONE stderr line naming the file and the problem, a
non-zero exit, and no trajectory marked complete unless all of it was written."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
from conftest import run_vo_data
from factories.raw_tree import write_raw

from vo_data import store
from vo_data.tartanair import depth_name, flow_name, rgb_name

VO_DATA = str(Path(sys.executable).with_name("vo-data"))
T, H, W = 6, 8, 10


def _png(path: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    path.write_bytes(buf.tobytes())


def _img(p: Path, i: int) -> Path:
    return p / "image_lcam_front" / rgb_name(i)


def _depth(p: Path, i: int) -> Path:
    return p / "depth_lcam_front" / depth_name(i)


def _flow(p: Path, i: int) -> Path:
    return p / "flow_lcam_front" / flow_name(i)


def _pose(p: Path) -> Path:
    return p / "pose_lcam_front.txt"


def _set_pose_line(p: Path, index: int, text: str) -> Path:
    lines = _pose(p).read_text().splitlines()
    lines[index] = text
    _pose(p).write_text("\n".join(lines) + "\n")
    return _pose(p)


def truncated_rgb(p):
    f = _img(p, 2)
    f.write_bytes(f.read_bytes()[:60])
    return f, "truncated PNG"


def not_a_png(p):
    f = _img(p, 1)
    f.write_text("this is not an image\n")
    return f, "not a PNG file"


def corrupt_png_body(p):
    f = _depth(p, 4)
    data = bytearray(f.read_bytes())
    data[40:-20] = bytes(len(data) - 60)  # valid signature and IEND, garbage in between
    f.write_bytes(bytes(data))
    return f, "corrupt PNG"


def bit_flips(p):
    f = _img(p, 3)
    data = bytearray(f.read_bytes())
    for k in (45, len(data) // 2, len(data) - 25):
        data[k] ^= 0xFF
    f.write_bytes(bytes(data))
    return f, "corrupt PNG (CRC mismatch"


def depth_three_channels(p):
    f = _depth(p, 3)
    _png(f, np.zeros((H, W, 3), np.uint8))
    return f, "depth PNG has 3 channel(s)"


def rgb_wrong_size(p):
    f = _img(p, 4)
    _png(f, np.zeros((H, W + 2, 3), np.uint8))
    return f, f"RGB image is {W + 2}x{H} pixels; expected {W}x{H}"


def flow_wrong_size(p):
    f = _flow(p, 2)
    _png(f, np.full((H + 1, W, 3), 32768, np.uint16))
    return f, f"flow image is {W}x{H + 1} pixels"


def flow_8bit(p):
    f = _flow(p, 0)
    _png(f, np.zeros((H, W, 3), np.uint8))
    return f, "flow PNG has 3 channel(s) of uint8; expected 3 channels of uint16"


def rgb_gray(p):
    f = _img(p, 0)
    _png(f, np.zeros((H, W), np.uint8))
    return f, "RGB image has 1 channel(s)"


def flow_missing_one(p):
    _flow(p, T - 2).unlink()
    return p / "flow_lcam_front", f"{T - 2} flow files for {T} frames; expected {T - 1}"


def flow_one_too_many(p):
    extra = p / "flow_lcam_front" / flow_name(T - 1)
    extra.write_bytes(_flow(p, 0).read_bytes())
    return p / "flow_lcam_front", f"{T} flow files for {T} frames; expected {T - 1}"


def depth_missing_one(p):
    _depth(p, 2).unlink()
    return p / "depth_lcam_front", "depth frame 000002 is missing"


def pose_six_columns(p):
    return f"{_set_pose_line(p, 2, '1 2 3 0 0 1')}:3", "pose row has 6 column(s); expected 7"


def pose_eight_columns(p):
    return f"{_set_pose_line(p, 0, '1 2 3 0 0 0 1 9')}:1", "pose row has 8 column(s); expected 7"


def pose_nan(p):
    return f"{_set_pose_line(p, 1, '1 nan 3 0 0 0 1')}:2", "NaN"


def pose_quaternion_not_unit(p):
    return f"{_set_pose_line(p, 3, '1 2 3 0 0 0 1.5')}:4", "quaternion norm is 1.5"


def pose_too_few_rows(p):
    lines = _pose(p).read_text().splitlines()[:-1]
    _pose(p).write_text("\n".join(lines) + "\n")
    return _pose(p), f"{T - 1} pose rows for {T} frames"


def pose_file_missing(p):
    _pose(p).unlink()
    return p, "missing pose_lcam_front.txt"


def depth_folder_missing(p):
    for f in (p / "depth_lcam_front").iterdir():
        f.unlink()
    (p / "depth_lcam_front").rmdir()
    return p, "missing depth_lcam_front"


def flow_folder_missing(p):
    for f in (p / "flow_lcam_front").iterdir():
        f.unlink()
    (p / "flow_lcam_front").rmdir()
    return p, "missing flow_lcam_front"


def depth_non_finite(p):
    f = _depth(p, 5)
    d = np.ones((H, W), "<f4")
    d[2, 3] = np.inf
    _png(f, d.view(np.uint8).reshape(H, W, 4))
    return f, "non-finite"


CORPUS: list[Callable[[Path], tuple[object, str]]] = [
    truncated_rgb, not_a_png, corrupt_png_body, bit_flips, depth_three_channels, rgb_wrong_size, flow_wrong_size,
    flow_8bit, rgb_gray, flow_missing_one, flow_one_too_many, depth_missing_one, pose_six_columns,
    pose_eight_columns, pose_nan, pose_quaternion_not_unit, pose_too_few_rows, pose_file_missing,
    depth_folder_missing, flow_folder_missing, depth_non_finite,
]


def _complete(url: Path) -> list[str]:
    if not (url / "zarr.json").exists():
        return []
    return store.list_trajectories(store.open_store(str(url), consolidated=False))


@pytest.mark.parametrize("defect", CORPUS, ids=lambda f: f.__name__)
def test_defect_gives_one_line_and_nothing_complete(defect, tmp_path, monkeypatch, capfd):
    raw = tmp_path / "raw"
    c = write_raw(raw, frames=T, height=H, width=W)
    where, problem = defect(c.path)
    url = tmp_path / "s.zarr"
    code, out, err = run_vo_data(monkeypatch, capfd, "convert", raw, url, "--chunk-frames", "2")
    lines = err.strip().splitlines()
    assert code == 2
    assert len(lines) == 1, lines
    assert lines[0].startswith("vo-data: error: ")
    assert f"{where}:" in lines[0] and problem in lines[0], lines[0]
    assert "Traceback" not in err
    assert _complete(url) == []


def test_bad_trajectory_does_not_stop_the_others(tmp_path, monkeypatch, capfd):
    raw = tmp_path / "raw"
    write_raw(raw, name="P000", frames=T, height=H, width=W, seed=0)
    bad = write_raw(raw, name="P001", frames=T, height=H, width=W, seed=1)
    write_raw(raw, name="P002", frames=T, height=H, width=W, seed=2)
    f, problem = truncated_rgb(bad.path)  # frame 2: found after the first block was written
    url = tmp_path / "s.zarr"
    code, out, err = run_vo_data(monkeypatch, capfd, "convert", raw, url, "--chunk-frames", "2")
    assert code == 2
    assert err.strip().splitlines() == [err.strip()] and f"{f}: {problem}" in err
    assert "2 converted, 0 already complete, 1 failed" in out
    assert _complete(url) == ["Fixture/Data_easy/P000", "Fixture/Data_easy/P002"]
    root = store.open_store(str(url))
    assert store.list_trajectories(root, complete_only=False) == [f"Fixture/Data_easy/P00{i}" for i in range(3)]
    code, out, _ = run_vo_data(monkeypatch, capfd, "validate", url)
    assert code == 1 and "P001: incomplete" in out
    # fix the file, rerun: only the failed trajectory is converted
    write_raw(raw, name="P001", frames=T, height=H, width=W, seed=1)
    code, out, err = run_vo_data(monkeypatch, capfd, "convert", raw, url, "--chunk-frames", "2")
    assert code == 0 and "1 converted, 2 already complete, 0 failed" in out, err
    assert len(_complete(url)) == 3


@pytest.mark.parametrize("make_root, problem", [
    (lambda p: p.mkdir() or p, "no TartanAirV2 trajectories found"),
    (lambda p: p, "raw root not found"),
    (lambda p: (p.mkdir(), (p / "Env" / "Data_easy" / "notes").mkdir(parents=True)) and p,
     "no TartanAirV2 trajectories found"),
], ids=["empty", "missing", "no-trajectory-folders"])
def test_empty_or_missing_root(make_root, problem, tmp_path, monkeypatch, capfd):
    root = make_root(tmp_path / "raw")
    code, _, err = run_vo_data(monkeypatch, capfd, "convert", root, tmp_path / "s.zarr")
    assert code == 2
    assert err.strip().splitlines() == [f"vo-data: error: {root}: {err.split(': ', 3)[-1].strip()}"]
    assert problem in err


@pytest.mark.parametrize("args, problem", [
    (["--intrinsics", "1,2,3"], "--intrinsics '1,2,3': 3 values; expected four"),
    (["--intrinsics", "a,b,c,d"], "expected four numbers fx,fy,cx,cy"),
    (["--intrinsics", "-1,2,3,4"], "intrinsics fx = -1.0 is out of range"),
    (["--rate-hz", "0"], "rate_hz = 0.0 is out of range"),
    (["--chunk-frames", "0"], "chunk_frames = 0 is out of range"),
])
def test_bad_options(args, problem, tmp_path, monkeypatch, capfd):
    raw = tmp_path / "raw"
    write_raw(raw, frames=3, height=H, width=W)
    code, _, err = run_vo_data(monkeypatch, capfd, "convert", raw, tmp_path / "s.zarr", *args)
    assert code == 2 and len(err.strip().splitlines()) == 1 and problem in err, err


def test_store_path_not_a_store(tmp_path, monkeypatch, capfd):
    raw = tmp_path / "raw"
    write_raw(raw, frames=3, height=H, width=W)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "thesis.tex").write_text("keep me")
    code, _, err = run_vo_data(monkeypatch, capfd, "convert", raw, busy)
    assert code == 2 and f"{busy}: folder exists, is not empty and is not a zarr store" in err
    assert (busy / "thesis.tex").read_text() == "keep me"
    for cmd in ("info", "validate"):
        code, _, err = run_vo_data(monkeypatch, capfd, cmd, busy)
        assert code == 2 and err.strip() == f"vo-data: error: {busy}: not a zarr group; expected a " \
                                            "vo-adapt store written by `vo-data convert`"


def test_console_script_in_a_subprocess(tmp_path):
    """The installed entry point behaves the same: one line, exit 2, no traceback."""
    raw = tmp_path / "raw"
    c = write_raw(raw, frames=T, height=H, width=W)
    f, problem = bit_flips(c.path)  # libpng would print its own line on stderr too
    r = subprocess.run([VO_DATA, "convert", str(raw), str(tmp_path / "s.zarr")], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [r.stderr.strip()]
    assert f"{f}: {problem}" in r.stderr
