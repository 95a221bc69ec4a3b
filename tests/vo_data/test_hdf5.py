"""HDF5 export and import: store -> HDF5 -> store is identical array for array (checked against
plain h5py and zarr reads), a file written by plain h5py converts, bad files give one line and
leave nothing complete, the export is atomic, idempotent and streams in bounded memory."""

from __future__ import annotations

import json
import subprocess
import sys
import tracemalloc
from pathlib import Path

import h5py
import numpy as np
import pytest
import zarr

from conftest import run_vo_data, sigkill_when
from vo_data import geometry as g
from vo_data import hdf5, store
from vo_data.stages.export import ExportConfig, export
from vo_data.stages.import_h5 import import_h5
from vo_data.stages.upsample import UpsampleConfig, upsample

VO_DATA = str(Path(sys.executable).with_name("vo-data"))


def zarr_arrays(url: str, key: str) -> dict[str, np.ndarray]:
    """Every array of a trajectory, read with plain zarr (not vo_data.store)."""
    grp = zarr.open_group(url, mode="r")[key]
    out = {}
    for name, node in grp.members(max_depth=None):
        if isinstance(node, zarr.Array):
            out[name] = node[...]
    return out


def h5_arrays(path, key: str) -> dict[str, np.ndarray]:
    """Every dataset of a trajectory group, read with plain h5py."""
    out = {}
    with h5py.File(path, "r") as f:
        f[key].visititems(lambda n, o: out.__setitem__(n, o[()]) if isinstance(o, h5py.Dataset) else None)
    return out


def assert_same_arrays(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for name in a:
        assert a[name].dtype == b[name].dtype, name
        assert a[name].shape == b[name].shape, name
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


@pytest.fixture(scope="module")
def upsampled_store(fixture_store, tmp_path_factory) -> str:
    """One fixture trajectory re-rendered at 20 Hz (adds valid, source_index)."""
    out = tmp_path_factory.mktemp("up") / "up.zarr"
    upsample(fixture_store, out, UpsampleConfig(rate_hz=20.0), trajectories=["Fixture/Data_easy/P000"],
             show_progress=False)
    return str(out)


@pytest.mark.parametrize("which", ["fixture", "upsampled"])
def test_round_trip_is_identical(which, fixture_store, upsampled_store, tmp_path):
    src = fixture_store if which == "fixture" else upsampled_store
    h5, back = tmp_path / "out.h5", tmp_path / "back.zarr"
    assert export(src, h5, show_progress=False).count("exported") >= 1
    assert import_h5(h5, back, show_progress=False).count("imported") >= 1
    keys = store.list_trajectories(store.open_store(src))
    assert store.list_trajectories(store.open_store(str(back))) == keys
    with h5py.File(h5, "r") as f:
        assert hdf5.trajectory_keys(f) == keys
        assert f.attrs["format"] == "vo-adapt" and f.attrs["schema_version"] == store.SCHEMA_VERSION
    for key in keys:
        orig = zarr_arrays(src, key)
        assert_same_arrays(orig, h5_arrays(h5, key))  # the file, read with plain h5py
        assert_same_arrays(orig, zarr_arrays(str(back), key))  # and back in a store
        a = zarr.open_group(src, mode="r")[key].attrs.asdict()
        b = zarr.open_group(str(back), mode="r")[key].attrs.asdict()
        assert [s["name"] for s in b["stages"]] == [s["name"] for s in a["stages"]] + ["export", "import_h5"]
        assert b["stages"][:-2] == a["stages"]
        assert {k: v for k, v in b.items() if k != "stages"} == {k: v for k, v in a.items() if k != "stages"}
        for name, arr in zarr.open_group(src, mode="r")[key].members(max_depth=None):
            if isinstance(arr, zarr.Array):
                back_arr = zarr.open_group(str(back), mode="r")[key][name]
                assert back_arr.attrs.asdict() == arr.attrs.asdict(), name
                assert [type(c) for c in back_arr.compressors] == [type(c) for c in arr.compressors], name
    from vo_data.report import validate_store

    assert validate_store(str(back)) == []


def test_file_layout_chunks_and_filters(fixture_store, tmp_path):
    h5 = tmp_path / "out.h5"
    export(fixture_store, h5, show_progress=False)
    with h5py.File(h5, "r") as f:
        grp = f["Fixture/Data_easy/P000"]
        t = grp["stamp_s"].shape[0]
        assert grp["rgb"].chunks == (1,) + grp["rgb"].shape[1:]  # whole frames, one per chunk
        assert grp["stamp_s"].chunks == (t,) and grp["T_world_cam"].chunks == (t, 4, 4)
        for name in ("rgb", "depth_m", "flow_px", "flow_mask", "images/blur"):
            want = hdf5.filter_for(name, grp[name].dtype)
            assert grp[name].compression == want.compression and grp[name].shuffle == want.shuffle, name
            assert grp[name].compression_opts == want.level, name
        np.testing.assert_array_equal(grp.attrs["K"], store.open_store(fixture_store)["Fixture/Data_easy/P000"].attrs["K"])
        assert grp.attrs["K"].dtype == np.float64 and grp.attrs["rate_hz"] == 10.0
        stages = json.loads(grp.attrs["stages"])
        assert stages[-1]["name"] == "export" and grp.attrs["complete"]
        assert grp["images/blur"].attrs["regime"] == "blur"


def test_options_subset_lzf_and_chunks(fixture_store, tmp_path, monkeypatch, capsys):
    h5 = tmp_path / "sub.h5"
    code, out, err = run_vo_data(monkeypatch, capsys, "export", fixture_store, h5, "--trajectory",
                                 "Fixture/Data_easy/P001", "--arrays", "rgb,images", "--compression",
                                 "lzf", "--chunk-frames", "4")
    assert code == 0, err
    assert "1 exported" in out
    with h5py.File(h5, "r") as f:
        assert hdf5.trajectory_keys(f) == ["Fixture/Data_easy/P001"]
        names = sorted(n for n, _ in hdf5.datasets(f["Fixture/Data_easy/P001"]))
        assert names == ["images/blur", "images/blur_noise", "images/nominal", "rgb"]
        assert f["Fixture/Data_easy/P001/rgb"].compression == "lzf"
        assert f["Fixture/Data_easy/P001/rgb"].chunks[0] == 4
    # a subset lacks base arrays: it does not convert back, and says which one is missing
    code, _, err = run_vo_data(monkeypatch, capsys, "convert", h5, tmp_path / "b.zarr")
    assert code == 2 and "stamp_s: missing" in err and "Traceback" not in err


def test_rerun_skips_other_options_refused_overwrite_replaces(fixture_store, tmp_path, monkeypatch, capsys):
    h5 = tmp_path / "out.h5"
    assert run_vo_data(monkeypatch, capsys, "export", fixture_store, h5)[0] == 0
    before = h5.read_bytes()
    code, out, _ = run_vo_data(monkeypatch, capsys, "export", fixture_store, h5)
    assert code == 0 and "0 exported, 2 already complete" in out and h5.read_bytes() == before
    code, _, err = run_vo_data(monkeypatch, capsys, "export", fixture_store, h5, "--compression", "gzip-6")
    assert code == 2 and "--overwrite" in err and err.count("\n") == 1
    code, _, err = run_vo_data(monkeypatch, capsys, "export", fixture_store, h5, "--compression",
                               "gzip-6", "--overwrite")
    assert code == 0, err
    with h5py.File(h5, "r") as f:
        assert f["Fixture/Data_easy/P000/rgb"].compression_opts == 6
    assert not list(tmp_path.glob(".*.tmp*"))


def test_export_bad_input(fixture_store, tmp_path, monkeypatch, capsys):
    for args, needle in [
        (("--compression", "zip"), "unknown filter"),
        (("--arrays", "nope"), "no complete array 'nope'"),
        (("--trajectory", "Fixture/Data_easy/P999"), "no trajectory"),
    ]:
        code, _, err = run_vo_data(monkeypatch, capsys, "export", fixture_store, tmp_path / "x.h5", *args)
        assert code == 2 and needle in err and err.count("\n") == 1, (args, err)
        assert not (tmp_path / "x.h5").exists()
    code, _, err = run_vo_data(monkeypatch, capsys, "export", tmp_path / "none.zarr", tmp_path / "x.h5")
    assert code == 2 and "store not found" in err
    code, _, err = run_vo_data(monkeypatch, capsys, "export", fixture_store, tmp_path)
    assert code == 2 and "is a folder" in err


def write_plain_h5(path: Path, t: int = 6, size: int = 16, **damage) -> dict[str, np.ndarray]:
    """A trajectory file written with plain h5py in the documented layout (no vo_data code):
    numpy attrs, no stages, no filters, odd chunks, big-endian depth. Returns the arrays."""
    rng = np.random.default_rng(3)
    K = np.array([[size / 2, 0, (size - 1) / 2], [0, size / 2, (size - 1) / 2], [0, 0, 1]])
    T = np.tile(np.eye(4), (t, 1, 1))
    T[:, :3, 3] = rng.normal(size=(t, 3))
    arrays = {
        "rgb": rng.integers(0, 256, (t, size, size, 3), dtype=np.uint8),
        "depth_m": rng.uniform(0.5, 20, (t, size, size)).astype(">f4"),
        "flow_px": rng.normal(0, 2, (t - 1, size, size, 2)).astype(np.float32),
        "flow_mask": rng.choice(np.array([0, 1, 10, 100], np.uint8), (t - 1, size, size)),
        "T_world_cam": T,
        "stamp_s": np.arange(t) / 20.0,
        "images/nominal": rng.integers(0, 256, (t, size, size), dtype=np.uint8),
        "valid": rng.random((t, size, size)) > 0.1,
    }
    for name, value in damage.items():
        if value is None:
            arrays.pop(name)
        else:
            arrays[name] = value
    with h5py.File(path, "w") as f:
        grp = f.create_group("Lab/Data_hard/run1")
        grp.attrs.update({"rate_hz": 20.0, "width": size, "height": size, "K": K, "camera": "cam0",
                          "world_frame": "ned", "camera_axes": "opencv", "source": "lab rig"})
        for name, value in arrays.items():
            kw = {"chunks": (min(3, len(value)),) + value.shape[1:]} if value.ndim >= 3 and len(value) else {}
            f.create_dataset(f"Lab/Data_hard/run1/{name}", data=value, **kw)
    return arrays


def test_plain_h5py_file_converts(tmp_path, monkeypatch, capsys):
    src = tmp_path / "plain.h5"
    arrays = write_plain_h5(src)
    code, out, err = run_vo_data(monkeypatch, capsys, "convert", src, tmp_path / "s.zarr", "--chunk-frames", "4")
    assert code == 0, err
    assert "1 imported" in out
    got = zarr_arrays(str(tmp_path / "s.zarr"), "Lab/Data_hard/run1")
    want = {k: v.astype(v.dtype.newbyteorder("=")) for k, v in arrays.items()}
    assert_same_arrays(want, got)
    grp = store.open_store(str(tmp_path / "s.zarr"))["Lab/Data_hard/run1"]
    assert grp.attrs["K"] == [[8.0, 0.0, 7.5], [0.0, 8.0, 7.5], [0.0, 0.0, 1.0]]
    assert grp.attrs["width"] == 16 and isinstance(grp.attrs["width"], int) and grp.attrs["rate_hz"] == 20.0
    assert [s["name"] for s in grp.attrs["stages"]] == ["import_h5"] and store.is_complete(grp)
    assert grp["rgb"].chunks[0] == 4
    assert run_vo_data(monkeypatch, capsys, "validate", tmp_path / "s.zarr")[0] == 0


T6 = 6


@pytest.mark.parametrize("damage, needle", [
    ({"depth_m": None}, "depth_m: missing"),
    ({"rgb": np.zeros((T6, 16, 16, 3), np.float32)}, "rgb: dtype float32; expected uint8"),
    ({"rgb": np.zeros((T6, 16, 15, 3), np.uint8)}, "rgb: shape (6, 16, 15, 3)"),
    ({"flow_px": np.zeros((T6, 16, 16, 2), np.float32)}, "flow_px: 6 frames, but stamp_s has T = 6; expected 5"),
    ({"valid": np.ones((T6 + 1, 16, 16), bool)}, "valid: 7 frames, but stamp_s has T = 6"),
    ({"valid": np.ones((T6, 16, 16), np.uint8)}, "valid: dtype uint8; expected bool"),
    ({"images/sharp": np.zeros((T6, 16, 16), np.uint8)}, "unknown regime 'sharp'"),
    ({"stamp_s": np.array([0.0, 0.1, 0.1, 0.2, 0.3, 0.4])}, "stamp_s: stamps not strictly increasing"),
    ({"depth_m": np.full((T6, 16, 16), np.nan, np.float32)}, "depth_m: non-finite values"),
])
def test_bad_file_one_line_nothing_complete(damage, needle, tmp_path, monkeypatch, capsys):
    src = tmp_path / "bad.h5"
    write_plain_h5(src, **damage)
    out_store = tmp_path / "s.zarr"
    code, _, err = run_vo_data(monkeypatch, capsys, "convert", src, out_store)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and str(src) in lines[0], err
    assert store.list_trajectories(store.open_store(str(out_store))) == []  # nothing complete


def test_not_hdf5_and_foreign_files(tmp_path, monkeypatch, capsys):
    txt = tmp_path / "notes.h5"
    txt.write_text("hello\n")
    code, _, err = run_vo_data(monkeypatch, capsys, "convert", txt, tmp_path / "s.zarr")
    assert code == 2 and "not an HDF5 file" in err and err.count("\n") == 1
    assert not (tmp_path / "s.zarr").exists()
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "lerobot"
    code, _, err = run_vo_data(monkeypatch, capsys, "convert", other, tmp_path / "s.zarr")
    assert code == 2 and "format attr is 'lerobot'" in err
    empty = tmp_path / "empty.h5"
    h5py.File(empty, "w").close()
    code, _, err = run_vo_data(monkeypatch, capsys, "convert", empty, tmp_path / "s.zarr")
    assert code == 2 and "no <env>/<difficulty>/<traj> group" in err
    write_plain_h5(tmp_path / "ok.h5")
    code, _, err = run_vo_data(monkeypatch, capsys, "convert", tmp_path / "ok.h5", tmp_path / "s.zarr",
                               "--rate-hz", "20")
    assert code == 2 and "--rate-hz apply to raw folders only" in err


def test_attr_encoding_inverts():
    attrs = {"K": [[1.0, 0.0, 2.0], [0.0, 1.0, 2.0], [0.0, 0.0, 1.0]], "width": 5, "flag": True,
             "mixed": [1, 2.5], "names": ["a", "b"], "empty": [], "none": None, "nested": {"a": [1]},
             "ints": [[1, 2], [3, 4]], "ragged": [[1.0], [1.0, 2.0]], "s": "x", "stages": [{"name": "c"}],
             "complete": True}
    path_attrs = hdf5.encode_attrs(attrs)
    assert isinstance(path_attrs["K"], np.ndarray) and path_attrs["K"].dtype == np.float64
    assert isinstance(path_attrs["ints"], np.ndarray) and path_attrs["ints"].dtype == np.int64
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        with h5py.File(Path(d) / "a.h5", "w") as f:
            f.attrs.update(path_attrs)
        with h5py.File(Path(d) / "a.h5", "r") as f:
            back = hdf5.decode_attrs(f.attrs, "a.h5")
    want = attrs
    assert back == want
    assert all(type(back[k]) is type(want[k]) for k in want)


def test_memory_stays_bounded_with_trajectory_length(tmp_path):
    def plane_store(t: int) -> str:
        url = tmp_path / f"s{t}.zarr"
        root = store.create_store(str(url))
        size = 64
        grp = store.begin_trajectory(root, "P/Data_easy/P000", {
            "rate_hz": 10.0, "width": size, "height": size, "K": g.intrinsics_matrix(size, size).tolist(),
            "camera": "c", "world_frame": "ned", "camera_axes": "opencv", "source": "test"},
            store.base_arrays(t, size, size), chunk_frames=2)
        rng = np.random.default_rng(0)
        for s, e in store.iter_chunk_ranges(t, 2):
            store.write_frames(grp["rgb"], s, rng.integers(0, 255, (e - s, size, size, 3), dtype=np.uint8))
            store.write_frames(grp["depth_m"], s, rng.uniform(1, 2, (e - s, size, size)).astype(np.float32))
        for s, e in store.iter_chunk_ranges(t - 1, 2):  # every chunk stored (a missing one is damage)
            store.write_frames(grp["flow_px"], s, np.zeros((e - s, size, size, 2), np.float32))
            store.write_frames(grp["flow_mask"], s, np.zeros((e - s, size, size), np.uint8))
        store.write_frames(grp["T_world_cam"], 0, np.tile(np.eye(4), (t, 1, 1)))
        store.write_frames(grp["stamp_s"], 0, np.arange(t) / 10.0)
        store.mark_complete(grp)
        return str(url)

    import gc

    srcs = {t: plane_store(t) for t in (6, 60, 240)}
    # warm-up runs: imports, caches and the allocator's first arenas outside the measurement
    for t in (6, 60):
        export(srcs[t], tmp_path / f"warm{t}.h5", show_progress=False)
        import_h5(tmp_path / f"warm{t}.h5", tmp_path / f"warm{t}.zarr", show_progress=False)
    peaks = {}
    for t in (60, 240):
        src = srcs[t]
        gc.collect()
        tracemalloc.start()
        export(src, tmp_path / f"o{t}.h5", show_progress=False)
        exp_peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.reset_peak()
        import_h5(tmp_path / f"o{t}.h5", tmp_path / f"b{t}.zarr", show_progress=False)
        peaks[t] = (exp_peak, tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    frame_bytes = 64 * 64 * (3 + 4 + 8 + 1)
    # holding the whole trajectory would add 180 frames (~11.8 MB) at T = 240; blocks are 2 frames.
    # What may grow with T is bookkeeping per chunk (zarr's list of stored chunk keys when the
    # import validates, HDF5 objects), well under a kilobyte per frame.
    for i, what in enumerate(("export", "import")):
        assert peaks[240][i] - peaks[60][i] < 12 * frame_bytes, (what, peaks)


def test_sigkill_leaves_no_file_and_rerun_cleans_up(fixture_store, tmp_path):
    out = tmp_path / "k.h5"
    proc = subprocess.Popen([VO_DATA, "export", fixture_store, str(out), "--compression", "gzip-9"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    killed = sigkill_when(proc, lambda: bool(list(tmp_path.glob(".k.*.tmp.h5"))))
    if killed:
        assert not out.exists() and list(tmp_path.glob(".k.*.tmp.h5"))  # only the temporary file
    else:
        assert out.exists()  # it finished first: then it is whole
    res = subprocess.run([VO_DATA, "export", fixture_store, str(out), "--compression", "gzip-9"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert not list(tmp_path.glob(".k.*.tmp.h5"))
    for key in store.list_trajectories(store.open_store(fixture_store)):
        assert_same_arrays(zarr_arrays(fixture_store, key), h5_arrays(out, key))


@pytest.mark.parametrize("chunk_frames, compression", [(3, "auto"), (64, "shuffle+gzip-4"), (2, "none")])
def test_partial_last_chunk_and_thread_count_do_not_change_bytes(chunk_frames, compression, fixture_store,
                                                                 tmp_path):
    key = "Fixture/Data_easy/P000"  # T = 40: chunks of 3 leave a last chunk of 1; 64 > T gives one chunk
    cfg = ExportConfig(compression=compression, chunk_frames=chunk_frames)
    one, two = tmp_path / "one.h5", tmp_path / "two.h5"
    export(fixture_store, one, cfg, trajectories=[key], threads=1, show_progress=False)
    export(fixture_store, two, cfg, trajectories=[key], threads=2, show_progress=False)
    assert one.read_bytes() == two.read_bytes()
    assert_same_arrays(zarr_arrays(fixture_store, key), h5_arrays(one, key))
    with h5py.File(one, "r") as f:
        assert f[key]["rgb"].chunks[0] == min(chunk_frames, 40)


def test_docs_recipes_run(fixture_store, tmp_path, monkeypatch):
    """The plain-h5py and plain-zarr reading recipes of docs/hdf5.md run as written."""
    import re
    import shutil

    text = (Path(__file__).resolve().parents[2] / "docs" / "hdf5.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) == 2 and "h5py" in blocks[0] and "zarr" in blocks[1]
    assert all(len(b.strip().splitlines()) <= 5 for b in blocks)
    shutil.copytree(fixture_store, tmp_path / "store.zarr")
    export(fixture_store, tmp_path / "out.h5", show_progress=False)
    monkeypatch.chdir(tmp_path)
    grp = zarr.open_group(fixture_store, mode="r")["Fixture/Data_easy/P000"]
    for block in blocks:
        env: dict = {}
        exec(compile(block, "docs/hdf5.md", "exec"), env)
        np.testing.assert_array_equal(env["rgb"], grp["rgb"][10])
        assert np.asarray(env["K"]).tolist() == grp.attrs["K"]
    assert env["blur"].shape[0] == 8
