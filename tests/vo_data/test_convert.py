"""Ingest: raw trajectories -> store, checked against what the factory wrote; resume, kill -9,
parallel bytes, bounded memory, info and validate."""

from __future__ import annotations

import json
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import zarr
from scipy.spatial.transform import Rotation

from factories.raw_tree import write_raw
from conftest import run_vo_data, sigkill_when, tree_bytes
from vo_data import store
from vo_data.stages.convert import ConvertConfig, convert

# OpenCV camera axes in NED body coordinates, written out by hand: x right = body y,
# y down = body z, z forward = body x.
P_BODY_CV = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
VO_DATA = str(Path(sys.executable).with_name("vo-data"))


def test_store_holds_exactly_the_raw_data(tmp_path):
    raw = tmp_path / "raw"
    a = write_raw(raw, name="P000", frames=7, height=12, width=16, seed=1)
    b = write_raw(raw, name="P001", frames=5, height=12, width=16, seed=2, flow_style="png_camera")
    url = tmp_path / "s.zarr"
    report = convert(raw, url, ConvertConfig(chunk_frames=3), show_progress=False)
    assert [o.status for o in report.outcomes] == ["converted", "converted"]
    root = store.open_store(str(url))
    assert store.list_trajectories(root) == ["Fixture/Data_easy/P000", "Fixture/Data_easy/P001"]
    for key, c in (("Fixture/Data_easy/P000", a), ("Fixture/Data_easy/P001", b)):
        g = root[key]
        t = len(c.rgb)
        np.testing.assert_array_equal(g["rgb"][:], c.rgb)
        np.testing.assert_array_equal(g["depth_m"][:], c.depth_m)  # bit exact
        assert np.abs(g["flow_px"][:] - c.flow_px).max() <= 1 / 128
        np.testing.assert_array_equal(g["flow_mask"][:], c.flow_mask)
        np.testing.assert_array_equal(g["stamp_s"][:], np.arange(t) / 10.0)
        R_body = Rotation.from_quat(c.quat_xyzw).as_matrix()
        T = g["T_world_cam"][:]
        np.testing.assert_allclose(T[:, :3, :3], R_body @ P_BODY_CV, atol=1e-12)
        np.testing.assert_allclose(T[:, :3, 3], c.xyz, atol=0)
        np.testing.assert_array_equal(T[:, 3], np.tile([0, 0, 0, 1.0], (t, 1)))
        assert g.attrs["K"] == [[8.0, 0.0, 7.5], [0.0, 8.0, 5.5], [0.0, 0.0, 1.0]]
        assert (g.attrs["width"], g.attrs["height"], g.attrs["rate_hz"]) == (16, 12, 10.0)
        assert g.attrs["source"] == str(c.path.resolve())
        assert g.attrs["complete"] is True
        assert [s["name"] for s in g.attrs["stages"]] == ["convert"]
        assert g["rgb"].chunks == (3, 12, 16, 3) and g["flow_px"].chunks == (3, 12, 16, 2)


def test_pose_axes_hand_computed(tmp_path, monkeypatch, capsys):
    raw = tmp_path / "raw"
    c = write_raw(raw, frames=2, height=8, width=8)
    s = float(np.sqrt(0.5))
    # frame 0: identity at (1,2,3); frame 1: 90 degree yaw about NED down (body forward -> east)
    (c.path / "pose_lcam_front.txt").write_text(f"1 2 3 0 0 0 1\n0 0 0 0 0 {s!r} {s!r}\n")
    code, _, err = run_vo_data(monkeypatch, capsys, "convert", raw, tmp_path / "s.zarr")
    assert code == 0, err
    T = store.open_store(str(tmp_path / "s.zarr"))["Fixture/Data_easy/P000"]["T_world_cam"][:]
    # identity body: camera x (right) = east, y (down) = down, z (forward) = north
    np.testing.assert_allclose(T[0], [[0, 0, 1, 1], [1, 0, 0, 2], [0, 1, 0, 3], [0, 0, 0, 1]], atol=1e-12)
    # yawed right by 90 degrees: forward = east, right = south, down = down
    np.testing.assert_allclose(T[1][:3, :3], [[-1, 0, 0], [0, 0, 1], [0, 1, 0]], atol=1e-12)


def test_cli_intrinsics_rate_and_chunks(tmp_path, monkeypatch, capsys):
    raw = tmp_path / "raw"
    write_raw(raw, frames=5, height=8, width=10)
    url = tmp_path / "s.zarr"
    code, out, err = run_vo_data(monkeypatch, capsys, "convert", raw, url, "--intrinsics", "10,11,4.5,3.5",
                                 "--rate-hz", "20", "--chunk-frames", "2")
    assert code == 0 and err == ""
    assert "1 converted" in out
    g = store.open_store(str(url))["Fixture/Data_easy/P000"]
    assert g.attrs["K"] == [[10.0, 0.0, 4.5], [0.0, 11.0, 3.5], [0.0, 0.0, 1.0]]
    np.testing.assert_allclose(g["stamp_s"][:], [0, 0.05, 0.1, 0.15, 0.2], atol=1e-15)
    assert g["depth_m"].chunks == (2, 8, 10)
    code, out, err = run_vo_data(monkeypatch, capsys, "validate", url)
    assert code == 0, out


def test_rerun_skips_complete_and_redoes_incomplete(tmp_path, monkeypatch, capsys):
    raw = tmp_path / "raw"
    for i in range(2):
        write_raw(raw, name=f"P00{i}", frames=5, height=8, width=8, seed=i)
    fresh, url = tmp_path / "fresh.zarr", tmp_path / "s.zarr"
    convert(raw, fresh, ConvertConfig(chunk_frames=2), show_progress=False)
    convert(raw, url, ConvertConfig(chunk_frames=2), show_progress=False)
    done = url / "Fixture/Data_easy/P000"
    mtimes = {p: p.stat().st_mtime_ns for p in done.rglob("*") if p.is_file()}
    # make P001 look like a run died inside it: marker false, a chunk half written, an extra file
    broken = zarr.open_group(str(url / "Fixture/Data_easy/P001"), mode="r+")
    broken.attrs["complete"] = False
    chunk = url / "Fixture/Data_easy/P001/rgb/c/0/0/0/0"
    chunk.write_bytes(chunk.read_bytes()[:5])
    (url / "Fixture/Data_easy/P001/stray").write_text("left over")
    code, out, _ = run_vo_data(monkeypatch, capsys, "convert", raw, url, "--chunk-frames", "2")
    assert code == 0
    assert "1 converted, 1 already complete, 0 failed" in out
    assert {p: p.stat().st_mtime_ns for p in done.rglob("*") if p.is_file()} == mtimes
    assert tree_bytes(url) == tree_bytes(fresh)


def test_rerun_with_other_options_is_refused(tmp_path, monkeypatch, capsys):
    raw = tmp_path / "raw"
    write_raw(raw, frames=3, height=8, width=8)
    url = tmp_path / "s.zarr"
    assert run_vo_data(monkeypatch, capsys, "convert", raw, url)[0] == 0
    code, _, err = run_vo_data(monkeypatch, capsys, "convert", raw, url, "--rate-hz", "20")
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert "Fixture/Data_easy/P000: already converted with" in err and "'rate_hz': 10.0" in err


@pytest.mark.slow
def test_two_workers_and_a_scheduler_write_the_same_bytes(tmp_path, monkeypatch, capsys):
    from distributed import LocalCluster

    raw = tmp_path / "raw"
    for i in range(3):
        write_raw(raw, name=f"P00{i}", frames=5, height=8, width=8, seed=i)
    convert(raw, tmp_path / "one.zarr", ConvertConfig(chunk_frames=2), show_progress=False)
    report = convert(raw, tmp_path / "two.zarr", ConvertConfig(chunk_frames=2), workers=2, show_progress=False)
    assert report.count("converted") == 3
    assert tree_bytes(tmp_path / "one.zarr") == tree_bytes(tmp_path / "two.zarr")
    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=":0") as cluster:
        code, out, _ = run_vo_data(monkeypatch, capsys, "convert", raw, tmp_path / "sched.zarr",
                                   "--chunk-frames", "2", "--scheduler", cluster.scheduler_address)
    assert code == 0 and "3 converted" in out
    assert tree_bytes(tmp_path / "one.zarr") == tree_bytes(tmp_path / "sched.zarr")


def test_single_trajectory_folder_and_memory_url(tmp_path, monkeypatch, capsys):
    import uuid

    c = write_raw(tmp_path / "raw", env="Env", frames=3, height=8, width=8)
    url = f"memory://convert-{uuid.uuid4().hex}"
    report = convert(c.path, url, show_progress=False)  # RAW_ROOT = one trajectory folder
    assert [(o.key, o.status) for o in report.outcomes] == [("Env/Data_easy/P000", "converted")]
    np.testing.assert_array_equal(store.open_store(url)["Env/Data_easy/P000"]["rgb"][:], c.rgb)
    code, _, err = run_vo_data(monkeypatch, capsys, "convert", c.path, url, "--workers", "2")
    assert code == 2 and "memory:// store lives in one process" in err


def _groups(url: Path) -> dict[str, bool]:
    """Trajectory key -> complete, read from the group files as they are on disk right now."""
    groups = {}
    for meta in url.glob("*/*/*/zarr.json"):
        try:
            groups[str(meta.parent.relative_to(url))] = \
                json.loads(meta.read_text())["attributes"].get("complete") is True
        except (OSError, ValueError, KeyError):
            pass
    return groups


def _killable(url: Path) -> bool:
    """One trajectory complete and another one part written (has an RGB chunk)."""
    g = _groups(url)
    return any(g.values()) and any(not done and (url / k / "rgb" / "c").is_dir() for k, done in g.items())


@pytest.mark.slow
def test_sigkill_then_rerun_equals_uninterrupted(tmp_path):
    raw = tmp_path / "raw"
    for i in range(4):
        write_raw(raw, name=f"P00{i}", frames=60, height=48, width=48, seed=i)
    args = ["convert", str(raw), "--chunk-frames", "2", "--workers", "1"]
    ref, url = tmp_path / "ref.zarr", tmp_path / "killed.zarr"
    subprocess.run([VO_DATA, *args[:2], str(ref), *args[2:]], check=True, capture_output=True)

    proc = subprocess.Popen([VO_DATA, *args[:2], str(url), *args[2:]],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert sigkill_when(proc, lambda: _killable(url)), "convert finished before it could be killed"
    groups = _groups(url)
    at_kill = sorted(k for k, done in groups.items() if done)
    assert 1 <= len(at_kill) < 4 and not all(groups.values()), groups  # one group cut part way
    assert store.list_trajectories(store.open_store(str(url))) == at_kill

    done = subprocess.run([VO_DATA, *args[:2], str(url), *args[2:]], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert f"{len(at_kill)} already complete" in done.stdout
    a, b = tree_bytes(url), tree_bytes(ref)
    assert a.keys() == b.keys()
    assert all(a[k] == b[k] for k in a)  # every chunk, every zarr.json, consolidated root included


def test_memory_stays_bounded_with_trajectory_length(tmp_path):
    cfg = ConvertConfig(chunk_frames=2)
    write_raw(tmp_path / "warm", frames=3, height=64, width=64)
    convert(tmp_path / "warm", tmp_path / "warm.zarr", cfg, show_progress=False)  # imports, caches
    peaks = {}
    for t in (8, 64):
        write_raw(tmp_path / f"r{t}", frames=t, height=64, width=64)
        tracemalloc.start()
        convert(tmp_path / f"r{t}", tmp_path / f"s{t}.zarr", cfg, show_progress=False)
        peaks[t] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    frame_bytes = 64 * 64 * (3 + 4 + 8 + 1)
    # holding the trajectory would add 56 frames (~3.7 MB); a block is 2 frames
    assert peaks[64] - peaks[8] < 8 * frame_bytes, peaks


def _file_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def test_info_json_numbers(tmp_path, monkeypatch, capsys):
    raw = tmp_path / "raw"
    write_raw(raw, name="P000", frames=6, height=8, width=12, seed=0)
    write_raw(raw, name="P001", frames=4, height=8, width=12, seed=1)
    url = tmp_path / "s.zarr"
    convert(raw, url, ConvertConfig(chunk_frames=4), show_progress=False)
    code, out, _ = run_vo_data(monkeypatch, capsys, "info", url, "--json")
    assert code == 0
    info = json.loads(out)
    assert info["schema_version"] == 2
    assert info["totals"]["trajectories"] == 2 and info["totals"]["complete"] == 2
    assert info["totals"]["frames"] == 10
    t0 = info["trajectories"][0]
    assert (t0["key"], t0["frames"], t0["rate_hz"], t0["width"], t0["height"]) == \
        ("Fixture/Data_easy/P000", 6, 10.0, 12, 8)
    expect_nbytes = {"rgb": 6 * 8 * 12 * 3, "depth_m": 6 * 8 * 12 * 4, "flow_px": 5 * 8 * 12 * 8,
                     "flow_mask": 5 * 8 * 12, "T_world_cam": 6 * 128, "stamp_s": 6 * 8}
    for name, nb in expect_nbytes.items():
        a = t0["arrays"][name]
        assert a["nbytes"] == nb
        assert a["nbytes_stored"] == _file_bytes(url / t0["key"] / name)
        assert a["compression_ratio"] == pytest.approx(nb / a["nbytes_stored"], abs=1e-3)
    assert t0["nbytes"] == sum(expect_nbytes.values())
    total_stored = sum(_file_bytes(url / t["key"]) - (url / t["key"] / "zarr.json").stat().st_size
                       for t in info["trajectories"])
    assert info["totals"]["nbytes_stored"] == total_stored
    code, out, _ = run_vo_data(monkeypatch, capsys, "info", url)  # the table renders too
    assert code == 0 and "Fixture/Data_easy/P001" in out


def test_validate_catches_each_fault(tmp_path, monkeypatch, capsys):
    raw = tmp_path / "raw"
    for i in range(2):
        write_raw(raw, name=f"P00{i}", frames=6, height=8, width=8, seed=i)
    url = tmp_path / "s.zarr"
    convert(raw, url, ConvertConfig(chunk_frames=2), show_progress=False)
    assert run_vo_data(monkeypatch, capsys, "validate", url)[0] == 0

    g = zarr.open_group(str(url / "Fixture/Data_easy/P000"), mode="r+")
    depth = g["depth_m"][:]
    depth[3, 1, 1] = np.nan
    g["depth_m"][:] = depth
    g["stamp_s"][2:4] = [0.5, 0.4]
    K = g.attrs["K"]
    K[0][0] = 5.0
    g.attrs["K"] = K
    chunk = url / "Fixture/Data_easy/P001/rgb/c/1/0/0/0"  # frames 2-3 of P001's RGB
    chunk.write_bytes(b"garbage")
    zarr.open_group(str(url / "Fixture/Data_easy/P001"), mode="r+").attrs["complete"] = False
    (url / "Fixture/Data_easy/P001/flow_mask/c/2/0/0").unlink()  # a lost chunk (frames 4-5)

    code, out, _ = run_vo_data(monkeypatch, capsys, "validate", url)
    assert code == 1
    lines = out.strip().splitlines()
    assert len(lines) == 7, lines
    p0, p1 = f"{url}/Fixture/Data_easy/P000", f"{url}/Fixture/Data_easy/P001"
    expected = [f"{url}: consolidated metadata is stale for 2 node(s)", f"{p0}: K", f"{p0}/depth_m: non-finite values (first at frame 3)",
                f"{p0}/stamp_s: stamps not strictly increasing at frame 3", f"{p1}: incomplete",
                f"{p1}/rgb: unreadable", f"{p1}/flow_mask: 1 of 3 chunk(s) missing"]
    for want in expected:
        assert sum(want in line for line in lines) == 1, (want, lines)


def test_validate_catches_wrong_shapes(tmp_path, monkeypatch, capsys):
    raw = tmp_path / "raw"
    write_raw(raw, frames=4, height=8, width=8)
    url = tmp_path / "s.zarr"
    convert(raw, url, ConvertConfig(chunk_frames=2), show_progress=False)
    g = zarr.open_group(str(url / "Fixture/Data_easy/P000"), mode="r+")
    g.create_array("flow_mask", shape=(4, 8, 8), dtype="uint8", overwrite=True)  # T instead of T-1
    g.create_array("images/blur", shape=(3, 8, 8), dtype="uint8", attributes={"complete": True})
    code, out, _ = run_vo_data(monkeypatch, capsys, "validate", url)
    assert code == 1
    assert "flow_mask: is (4, 8, 8) uint8; expected (3, 8, 8) uint8" in out
    assert "images/blur: 3 frames; expected T = 4" in out
    assert "images/blur: 1 of 1 chunk(s) missing" in out  # created, never written
    assert "consolidated metadata is stale" in out  # the writes above bypassed vo_data.store
    assert len(out.strip().splitlines()) == 4


def test_fixture_geometry_survives_ingest(tmp_path):
    """Ray-cast scene points land on their pixels through the stored K and T_world_cam, and the
    stored flow equals reprojection of the stored depth by the stored relative pose."""
    from vo_data.synth.fixture import fixture
    from vo_data.synth.scene import cast_rays
    from vo_data.synth.writer import SynthConfig, write_synth

    size, frames = 40, 4
    write_synth(tmp_path / "raw", SynthConfig(env="Geo", trajectories=1, frames=frames, size=size, seed=3),
                progress=False)
    convert(tmp_path / "raw", tmp_path / "s.zarr", ConvertConfig(chunk_frames=3), show_progress=False)
    g = store.open_store(str(tmp_path / "s.zarr"))["Geo/Data_easy/P000"]
    K = np.asarray(g.attrs["K"])
    T = g["T_world_cam"][:]
    depth = g["depth_m"][:]
    fx = fixture(3, "Geo", 0, size)

    rng = np.random.default_rng(0)
    u = rng.integers(0, size, 50).astype(float)
    v = rng.integers(0, size, 50).astype(float)
    for i in range(frames):
        # ray-cast from the trajectory itself (not the pose file), through pixel centres
        Tt = fx.pose_at(i / 10.0)
        rays = np.stack([(u - (size - 1) / 2) / (size / 2), (v - (size - 1) / 2) / (size / 2), np.ones(50)], 1)
        X = cast_rays(fx.scene, Tt[:3, 3], rays @ Tt[:3, :3].T).point
        Xc = (X - T[i, :3, 3]) @ T[i, :3, :3]  # R^T (X - t): world -> stored camera
        uv = (Xc @ K.T)[:, :2] / Xc[:, 2:3]
        np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-6)
        np.testing.assert_allclose(Xc[:, 2], depth[i, v.astype(int), u.astype(int)], rtol=1e-5)

    flow, mask = g["flow_px"][:], g["flow_mask"][:]
    vv, uu = np.mgrid[0:size, 0:size].astype(float)
    for i in range(frames - 1):
        z = depth[i].astype(float)
        P0 = np.stack([(uu - K[0, 2]) / K[0, 0] * z, (vv - K[1, 2]) / K[1, 1] * z, z], -1)
        T_c1_c0 = np.linalg.inv(T[i + 1]) @ T[i]
        P1 = P0 @ T_c1_c0[:3, :3].T + T_c1_c0[:3, 3]
        expect = np.stack([K[0, 0] * P1[..., 0] / P1[..., 2] + K[0, 2] - uu,
                           K[1, 1] * P1[..., 1] / P1[..., 2] + K[1, 2] - vv], -1)
        ok = mask[i] == 0
        assert ok.mean() > 0.3
        assert np.abs(flow[i][ok] - expect[ok]).max() <= 1 / 128 + 1e-4
