"""The upsample stage: store to store, streaming equals in-memory, same-rate identity, provenance,
SIGKILL and rerun, two workers, bounded memory, bad inputs through the CLI."""

from __future__ import annotations

import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import zarr
from conftest import run_vo_data, sigkill_when, tree_bytes

from vo_data import geometry as g
from vo_data import render, store
from vo_data.errors import UserError
from vo_data.stages.upsample import UpsampleConfig, stage_config, upsample

VO_DATA = str(Path(sys.executable).with_name("vo-data"))
BASE = ("rgb", "depth_m", "flow_px", "flow_mask", "T_world_cam", "stamp_s")


def write_plane_store(url: Path, frames: int, size: int = 32, keys=("Plane/Data_easy/P000",),
                      chunk_frames: int = 2, rate_hz: float = 10.0) -> str:
    """A store of cameras gliding over a textured slanted plane (analytic frames, no ray caster)."""
    root = store.create_store(str(url))
    K = g.intrinsics_matrix(size, size)
    u, v = g.pixel_grid(size, size)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    normal, offset = np.array([0.1, -0.3, -1.0]) / np.linalg.norm([0.1, -0.3, -1.0]), -8.0
    for n, key in enumerate(keys):
        t = np.arange(frames) / rate_hz
        T = g.se3(np.stack([np.eye(3)] * frames),
                  np.stack([0.8 * np.sin(t + n), 0.3 * t, 1.2 * t], axis=-1))
        group = store.begin_trajectory(root, key, {
            "rate_hz": rate_hz, "width": size, "height": size, "K": K.tolist(), "camera": "lcam_front",
            "world_frame": "ned", "camera_axes": "opencv", "source": "synthetic plane"},
            store.base_arrays(frames, size, size), chunk_frames)
        rgb = np.empty((frames, size, size, 3), np.uint8)
        depth = np.empty((frames, size, size), np.float32)
        for i in range(frames):
            dirs = rays @ T[i, :3, :3].T
            lam = (offset - normal @ T[i, :3, 3]) / (dirs @ normal)
            p = T[i, :3, 3] + lam[..., None] * dirs
            c = 127.5 + 100 * np.sin(2.0 * p[..., 0]) * np.cos(1.7 * p[..., 1])
            rgb[i] = np.clip(np.stack([c, 255 - c, 0.5 * c + 50], axis=-1), 0, 255).astype(np.uint8)
            depth[i] = lam
        flows = [g.rigid_flow(depth[i], K, g.relative_pose(T[i], T[i + 1]), depth[i + 1])
                 for i in range(frames - 1)]
        store.write_frames(group["rgb"], 0, rgb)
        store.write_frames(group["depth_m"], 0, depth)
        store.write_frames(group["flow_px"], 0, np.stack([f for f, _ in flows]))
        store.write_frames(group["flow_mask"], 0, np.stack([m for _, m in flows]))
        store.write_frames(group["T_world_cam"], 0, T)
        store.write_frames(group["stamp_s"], 0, t)
        store.append_stage(group, "synthetic", {})
        store.mark_complete(group)
    return str(url)


def read_group(url: str, key: str) -> dict[str, np.ndarray]:
    grp = store.open_store(url)[key]
    names = [n for n, _ in grp.arrays()]
    return {n: np.asarray(grp[n][:]) for n in names}


def test_same_rate_reproduces_every_array(fixture_store, tmp_path):
    out = tmp_path / "same.zarr"
    report = upsample(fixture_store, out, UpsampleConfig(rate_hz=10.0), show_progress=False)
    assert report.count("upsampled") == 2
    for key in store.list_trajectories(store.open_store(fixture_store)):
        a, b = read_group(fixture_store, key), read_group(str(out), key)
        for name in BASE:
            assert a[name].dtype == b[name].dtype
            np.testing.assert_array_equal(b[name], a[name], err_msg=name)
        assert b["valid"].all()
        np.testing.assert_array_equal(b["source_index"], np.arange(len(a["stamp_s"]), dtype=float))
        assert "images" not in b  # regime streams are rebuilt per rate by augment, not copied


def test_store_40hz_equals_in_memory_render_and_records_provenance(tmp_path):
    src = write_plane_store(tmp_path / "in.zarr", frames=7, chunk_frames=3)
    out = tmp_path / "out.zarr"
    report = upsample(src, out, UpsampleConfig(rate_hz=40.0), show_progress=False)
    assert [o.status for o in report.outcomes] == ["upsampled"]
    key = "Plane/Data_easy/P000"
    a = read_group(src, key)
    b = read_group(str(out), key)
    K = np.asarray(store.open_store(src)[key].attrs["K"])
    ref = render.upsample_arrays(a["rgb"], a["depth_m"], a["flow_px"], a["flow_mask"],
                                 a["T_world_cam"], a["stamp_s"], K, 40.0)
    assert set(ref) | {"valid", "source_index"} == set(b)
    for name, arr in ref.items():  # streamed in chunks of 3 == the whole trajectory in memory
        np.testing.assert_array_equal(b[name], arr, err_msg=name)
    assert len(b["stamp_s"]) == 25 and b["valid"].dtype == bool
    np.testing.assert_array_equal(b["rgb"][::4], a["rgb"])  # source frames, same bytes
    np.testing.assert_array_equal(b["depth_m"][::4], a["depth_m"])
    np.testing.assert_allclose(b["source_index"], np.arange(25) / 4.0)
    grp = store.open_store(str(out))[key]
    attrs = grp.attrs.asdict()
    assert attrs["rate_hz"] == 40.0 and attrs["source_rate_hz"] == 10.0 and attrs["complete"] is True
    assert attrs["source_store"] == str(Path(src).resolve()) and attrs["source_trajectory"] == key
    assert [s["name"] for s in attrs["stages"]] == ["synthetic", "upsample"]
    # re-rendered flow is stored without a compressor (store.RERENDERED_CODECS)
    assert [type(c) for c in grp["flow_px"].metadata.codecs] == [zarr.codecs.BytesCodec, zarr.codecs.Crc32cCodec]
    assert attrs["stages"][-1]["config"] == stage_config(UpsampleConfig(rate_hz=40.0))
    assert grp["rgb"].chunks[0] == 3  # the source's chunking
    # a rerun skips it; other options on the same OUT are refused
    assert upsample(src, out, UpsampleConfig(rate_hz=40.0), show_progress=False).count("skipped") == 1
    with pytest.raises(UserError, match="already upsampled"):  # refused before any write
        upsample(src, out, UpsampleConfig(rate_hz=30.0), show_progress=False)


def test_non_integer_rate(tmp_path):
    src = write_plane_store(tmp_path / "in.zarr", frames=6)
    out = tmp_path / "out.zarr"
    upsample(src, out, UpsampleConfig(rate_hz=25.0), show_progress=False)
    b = read_group(str(out), "Plane/Data_easy/P000")
    np.testing.assert_allclose(b["stamp_s"], np.arange(13) * 0.04, atol=1e-12)
    np.testing.assert_allclose(b["source_index"], np.arange(13) * 0.4, atol=1e-9)
    a = read_group(src, "Plane/Data_easy/P000")
    for k, i in ((0, 0), (5, 2), (10, 4)):  # 0, 0.2 and 0.4 s are source stamps
        np.testing.assert_array_equal(b["rgb"][k], a["rgb"][i])
    assert b["flow_px"].shape[0] == 12


def _groups(url: Path) -> dict[str, bool]:
    root = store.open_store(str(url))
    return {k: store.is_complete(root[k]) for k in store.list_trajectories(root, complete_only=False)}


def _killable(url: Path) -> bool:
    """True once some output chunk is written but not every trajectory is complete.

    Polls a store another process is writing: zarr writes each ``zarr.json`` through a temporary
    ``zarr.<uuid>.partial`` next to it, which a listing at that moment warns about (and which the
    writer renames a moment later), so those warnings are silenced here."""
    import warnings

    from zarr.errors import ZarrUserWarning

    if not (url / "zarr.json").exists():
        return False
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ZarrUserWarning)
            groups = _groups(url)
    except Exception:  # metadata being written at this very moment
        return False
    chunks = list(url.glob("*/*/*/rgb/c/*"))
    return bool(chunks) and bool(groups) and not all(groups.values())


@pytest.mark.slow
def test_sigkill_then_rerun_equals_uninterrupted(tmp_path):
    keys = tuple(f"Plane/Data_easy/P00{i}" for i in range(3))
    src = write_plane_store(tmp_path / "in.zarr", frames=40, size=64, keys=keys)
    ref, url = tmp_path / "ref.zarr", tmp_path / "killed.zarr"
    subprocess.run([VO_DATA, "upsample", src, str(ref), "--rate-hz", "40"], check=True,
                   capture_output=True)
    proc = subprocess.Popen([VO_DATA, "upsample", src, str(url), "--rate-hz", "40"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert sigkill_when(proc, lambda: _killable(url)), "upsample finished before it could be killed"
    groups = _groups(url)
    at_kill = sorted(k for k, done in groups.items() if done)
    assert len(at_kill) < 3 and not all(groups.values()), groups  # one group cut part way
    assert store.list_trajectories(store.open_store(str(url))) == at_kill
    done = subprocess.run([VO_DATA, "upsample", src, str(url), "--rate-hz", "40"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert f"{len(at_kill)} already complete" in done.stdout
    a, b = tree_bytes(url), tree_bytes(ref)
    assert a.keys() == b.keys()
    assert all(a[k] == b[k] for k in a)  # every chunk and every zarr.json


@pytest.mark.slow
def test_two_workers_write_the_same_bytes(tmp_path):
    keys = ("Plane/Data_easy/P000", "Plane/Data_easy/P001")
    src = write_plane_store(tmp_path / "in.zarr", frames=5, keys=keys)
    upsample(src, tmp_path / "one.zarr", UpsampleConfig(rate_hz=20.0), show_progress=False)
    report = upsample(src, tmp_path / "two.zarr", UpsampleConfig(rate_hz=20.0), workers=2,
                      show_progress=False)
    assert report.count("upsampled") == 2
    a, b = tree_bytes(tmp_path / "one.zarr"), tree_bytes(tmp_path / "two.zarr")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)


def test_the_shared_parent_group_exists_before_any_worker_starts(tmp_path, monkeypatch):
    """Sibling trajectories share their env/difficulty group; it is created before the tasks are
    dispatched, so parallel workers never race to create it (they did: ContainsGroupError)."""
    import zarr

    from vo_data.stages import upsample as up

    keys = ("Plane/Data_easy/P000", "Plane/Data_easy/P001")
    src = write_plane_store(tmp_path / "in.zarr", frames=3, keys=keys)
    seen = {}

    def fake_run_stage(fn, tasks, totals, **kw):
        root = zarr.open_group(str(tmp_path / "out.zarr"), mode="r")
        seen["parent"] = "Plane/Data_easy" in root
        seen["trajectories"] = [k for k in keys if k in root]
        raise SystemExit(0)

    monkeypatch.setattr(up, "run_stage", fake_run_stage)
    with pytest.raises(SystemExit):
        upsample(src, tmp_path / "out.zarr", UpsampleConfig(rate_hz=20.0), workers=2, show_progress=False)
    assert seen == {"parent": True, "trajectories": []}


def test_memory_stays_bounded_with_trajectory_length(tmp_path):
    cfg = UpsampleConfig(rate_hz=40.0)
    srcs = {t: write_plane_store(tmp_path / f"in{t}.zarr", frames=t) for t in (6, 48)}
    # first a full run: imports and every compiled kernel it needs (loaded lazily) are in place
    upsample(srcs[48], tmp_path / "warm_out.zarr", cfg, show_progress=False)
    peaks = {}
    for t, src in srcs.items():
        tracemalloc.start()
        upsample(src, tmp_path / f"out{t}.zarr", cfg, show_progress=False)
        peaks[t] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    frame_bytes = 32 * 32 * (3 + 4 + 1 + 8 + 1)
    # holding the output would add 168 frames (~2.9 MB); the window is a few chunks of 2 frames
    # (one filling, one in the writer thread, Zarr's encode copies: what is in flight at the peak
    # depends on the thread's timing, by about a chunk)
    assert peaks[48] - peaks[6] < 48 * frame_bytes, peaks


# ----------------------------------------------------------------------------- bad input

def _one_error_line(err: str, *needles: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("vo-data: error:"), err
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.mark.parametrize("rate, needle", [("0", "rate_hz = 0.0"), ("-5", "rate_hz = -5.0"),
                                          ("5", "below the source rate 10")])
def test_bad_rate(tmp_path, monkeypatch, capsys, rate, needle):
    src = write_plane_store(tmp_path / "in.zarr", frames=3)
    code, _, err = run_vo_data(monkeypatch, capsys, "upsample", src, tmp_path / "out.zarr", "--rate-hz", rate)
    assert code == 2
    _one_error_line(err, needle)
    assert not (tmp_path / "out.zarr").exists()  # nothing written


def test_missing_and_incomplete_trajectories(tmp_path, monkeypatch, capsys):
    src = write_plane_store(tmp_path / "in.zarr", frames=3)
    code, _, err = run_vo_data(monkeypatch, capsys, "upsample", src, tmp_path / "o1.zarr",
                               "--trajectory", "Plane/Data_easy/P999")
    assert code == 2
    _one_error_line(err, "no trajectory 'Plane/Data_easy/P999'")
    root = store.open_store(src, "r+")  # a trajectory a convert run left unfinished
    store.begin_trajectory(root, "Plane/Data_easy/P001", {
        "rate_hz": 10.0, "width": 32, "height": 32, "K": g.intrinsics_matrix(32, 32).tolist(),
        "camera": "lcam_front", "world_frame": "ned", "camera_axes": "opencv", "source": "x"},
        store.base_arrays(3, 32, 32))
    code, out, err = run_vo_data(monkeypatch, capsys, "upsample", src, tmp_path / "o2.zarr")
    assert code == 2
    _one_error_line(err, "Plane/Data_easy/P001: source trajectory is incomplete")
    assert "1 upsampled" in out  # the complete one is still done
    assert store.list_trajectories(store.open_store(str(tmp_path / "o2.zarr"))) == ["Plane/Data_easy/P000"]


def test_other_schema_version_and_other_bad_stores(tmp_path, monkeypatch, capsys):
    src = write_plane_store(tmp_path / "in.zarr", frames=3)
    zarr.open_group(src, mode="r+").update_attributes({"schema_version": 99})
    code, _, err = run_vo_data(monkeypatch, capsys, "upsample", src, tmp_path / "out.zarr")
    assert code == 2
    _one_error_line(err, "schema_version 99", "expected schema_version 1 or 2")
    code, _, err = run_vo_data(monkeypatch, capsys, "upsample", tmp_path / "nope.zarr", tmp_path / "out.zarr")
    assert code == 2
    _one_error_line(err, "store not found")
    good = write_plane_store(tmp_path / "good.zarr", frames=3)
    code, _, err = run_vo_data(monkeypatch, capsys, "upsample", good, good)
    assert code == 2
    _one_error_line(err, "OUT_STORE is IN_STORE")
    code, _, err = run_vo_data(monkeypatch, capsys, "upsample", good, src)  # OUT of another schema
    assert code == 2
    _one_error_line(err, "schema_version 99")


def test_cli_help_and_success(tmp_path, monkeypatch, capsys):
    code, out, _ = run_vo_data(monkeypatch, capsys, "upsample", "--help")
    assert code == 0 and "--rate-hz" in out and "--scheduler" in out
    src = write_plane_store(tmp_path / "in.zarr", frames=3)
    code, out, err = run_vo_data(monkeypatch, capsys, "upsample", src, tmp_path / "out.zarr",
                                 "--rate-hz", "20")
    assert code == 0, err
    assert "1 upsampled to 20 Hz" in out
    code, out, _ = run_vo_data(monkeypatch, capsys, "validate", tmp_path / "out.zarr")
    assert code == 0, out
