"""The store contract: round trips, completion markers, schema checks, consolidated metadata."""

from __future__ import annotations

import json
import uuid

import numpy as np
import pytest
import zarr

from vo_data import store
from vo_data.errors import UserError

KEY = "Env/Data_easy/P000"


def _attrs(w=8, h=6):
    return dict(rate_hz=10.0, width=w, height=h, K=[[4.0, 0, 3.5], [0, 4.0, 2.5], [0, 0, 1.0]],
                camera="lcam_front", world_frame="ned", camera_axes="opencv", source="/raw/P000")


def _data(t=5, h=6, w=8, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "rgb": rng.integers(0, 256, (t, h, w, 3), dtype=np.uint8),
        "depth_m": rng.uniform(0, 50, (t, h, w)).astype(np.float32),
        "flow_px": rng.normal(0, 5, (t - 1, h, w, 2)).astype(np.float32),
        "flow_mask": rng.choice(np.array([0, 1, 10, 100], np.uint8), (t - 1, h, w)),
        "T_world_cam": np.tile(np.eye(4), (t, 1, 1)) + np.pad(rng.normal(size=(t, 3, 4)), ((0, 0), (0, 1), (0, 0))),
        "stamp_s": np.arange(t) / 10.0,
    }


def _write_all(g, data, chunk):
    for name, arr in data.items():
        c = g[name].chunks[0]
        for s in range(0, len(arr), c):
            store.write_frames(g[name], s, arr[s:s + c])


def test_round_trip_local(tmp_path):
    url = str(tmp_path / "s.zarr")
    root = store.create_store(url)
    data = _data()
    g = store.begin_trajectory(root, KEY, _attrs(), store.base_arrays(5, 6, 8), chunk_frames=2)
    _write_all(g, data, 2)
    store.append_stage(g, "convert", {"rate_hz": 10.0, "intrinsics": (1, 2, 3, 4)}, "9.9")
    store.mark_complete(g)
    store.consolidate(url)

    back = store.open_store(url)
    assert back.attrs["schema_version"] == store.SCHEMA_VERSION
    assert back.attrs["producer"].startswith("vo-adapt ")
    assert store.list_trajectories(back) == [KEY]
    tg = store.trajectory_group(back, KEY)
    for name, arr in data.items():
        a = tg[name]
        assert a.dtype == arr.dtype and a.shape == arr.shape
        np.testing.assert_array_equal(a[:], arr)
        assert a.chunks[1:] == arr.shape[1:]  # chunked along time only, whole frames
    assert tg["rgb"].chunks[0] == 2 and tg["flow_px"].chunks[0] == 2
    assert tg["T_world_cam"].chunks[0] == 5 and tg["stamp_s"].chunks[0] == 5  # records: one chunk
    attrs = tg.attrs.asdict()
    assert attrs["complete"] is True and attrs["K"] == _attrs()["K"]
    assert attrs["stages"] == [{"name": "convert", "config": {"rate_hz": 10.0, "intrinsics": [1, 2, 3, 4]},
                                "version": "9.9"}]


def test_round_trip_memory_url():
    url = f"memory://store-{uuid.uuid4().hex}"
    root = store.create_store(url)
    data = _data(t=3, h=4, w=4)
    g = store.begin_trajectory(root, KEY, _attrs(4, 4), store.base_arrays(3, 4, 4), chunk_frames=8)
    _write_all(g, data, 8)
    store.mark_complete(g)
    store.consolidate(url)
    back = store.open_store(url)
    np.testing.assert_array_equal(back[KEY]["depth_m"][:], data["depth_m"])
    assert store.list_trajectories(back) == [KEY]


def test_incomplete_groups_are_hidden_and_recreated(tmp_path):
    url = str(tmp_path / "s.zarr")
    root = store.create_store(url)
    g = store.begin_trajectory(root, KEY, _attrs(), store.base_arrays(5, 6, 8), chunk_frames=2)
    store.write_frames(g["rgb"], 0, np.full((2, 6, 8, 3), 7, np.uint8))
    store.add_array(g, "leftover", (5,), np.float64)
    assert store.list_trajectories(root) == []
    assert store.list_trajectories(root, complete_only=False) == [KEY]
    # an interrupted run's leftovers disappear when the group is begun again
    g = store.begin_trajectory(root, KEY, _attrs(), store.base_arrays(5, 6, 8), chunk_frames=2)
    assert "leftover" not in g
    assert not (tmp_path / "s.zarr" / KEY / "rgb" / "c" / "0").exists()
    np.testing.assert_array_equal(g["rgb"][:2], 0)
    store.mark_complete(g)
    assert store.list_trajectories(root) == [KEY]
    with pytest.raises(ValueError, match="complete"):
        store.begin_trajectory(root, KEY, _attrs(), store.base_arrays(5, 6, 8))


def test_write_frames_whole_chunks_and_exact_dtype(tmp_path):
    root = store.create_store(str(tmp_path / "s.zarr"))
    g = store.begin_trajectory(root, KEY, _attrs(), store.base_arrays(5, 6, 8), chunk_frames=2)
    with pytest.raises(ValueError, match="whole chunks"):
        store.write_frames(g["rgb"], 1, np.zeros((2, 6, 8, 3), np.uint8))
    with pytest.raises(ValueError, match="whole chunks"):
        store.write_frames(g["rgb"], 0, np.zeros((3, 6, 8, 3), np.uint8))
    with pytest.raises(TypeError):
        store.write_frames(g["depth_m"], 0, np.zeros((2, 6, 8), np.float64))
    with pytest.raises(ValueError, match="frame shape"):
        store.write_frames(g["depth_m"], 0, np.zeros((2, 6, 7), np.float32))
    store.write_frames(g["rgb"], 4, np.ones((1, 6, 8, 3), np.uint8))  # the short last chunk
    assert g["rgb"][4].min() == 1
    # an all-zero chunk is stored too (reopened array: zarr's runtime config is not persisted)
    store.write_frames(store.open_store(str(tmp_path / "s.zarr"), "r+")[KEY]["flow_mask"], 0,
                       np.zeros((2, 6, 8), np.uint8))
    assert (tmp_path / "s.zarr" / KEY / "flow_mask" / "c" / "0" / "0" / "0").is_file()


def test_missing_attrs_rejected(tmp_path):
    root = store.create_store(str(tmp_path / "s.zarr"))
    bad = _attrs()
    del bad["K"]
    with pytest.raises(ValueError, match="K"):
        store.begin_trajectory(root, KEY, bad, store.base_arrays(2, 6, 8))


def test_added_arrays_have_their_own_completion(tmp_path):
    root = store.create_store(str(tmp_path / "s.zarr"))
    g = store.begin_trajectory(root, KEY, _attrs(), store.base_arrays(5, 6, 8), chunk_frames=2)
    store.mark_complete(g)
    a = store.add_array(g, "images/blur", (5, 6, 8), np.uint8, attrs={"regime": "blur"}, chunk_frames=2)
    assert a.path == f"{KEY}/images/blur" and a.chunks == (2, 6, 8)
    assert a.attrs["regime"] == "blur"
    assert not store.is_array_complete(g, "images/blur")
    assert store.is_array_complete(g, "rgb")  # base arrays follow the group's marker
    assert not store.is_array_complete(g, "images/nominal")
    e = store.add_array(g, "embed/cnn0/blur", (5, 128), np.float32)
    assert e.chunks == (5, 128)  # per-frame records get one long chunk
    store.mark_array_complete(a)
    assert store.is_array_complete(store.open_store(str(tmp_path / "s.zarr"))[KEY], "images/blur")


def test_stages_append_in_order(tmp_path):
    root = store.create_store(str(tmp_path / "s.zarr"))
    g = store.begin_trajectory(root, KEY, _attrs(), store.base_arrays(2, 6, 8))
    store.append_stage(g, "convert", {"a": 1}, "1")
    store.append_stage(g, "augment", {"b": [1, 2]}, "2")
    names = [s["name"] for s in store.open_store(str(tmp_path / "s.zarr"))[KEY].attrs["stages"]]
    assert names == ["convert", "augment"]
    assert store.stage_record(g, "augment")["config"] == {"b": [1, 2]}
    assert store.stage_record(g, "upsample") is None


def test_consolidated_metadata_never_stale(tmp_path):
    url = str(tmp_path / "s.zarr")
    root = store.create_store(url)
    g = store.begin_trajectory(root, KEY, _attrs(), store.base_arrays(2, 6, 8))
    store.consolidate(url)
    meta = json.loads((tmp_path / "s.zarr" / "zarr.json").read_text())
    assert KEY in meta["consolidated_metadata"]["metadata"]
    assert store.open_store(url).metadata.consolidated_metadata is not None
    # opening for writing drops the cache before anything can change
    w = store.open_store(url, "r+")
    assert "consolidated_metadata" not in json.loads((tmp_path / "s.zarr" / "zarr.json").read_text())
    store.mark_complete(w[KEY])
    assert store.list_trajectories(store.open_store(url)) == [KEY]
    assert g.attrs["complete"] is False  # the old handle is simply old; a fresh open sees the truth


def test_create_store_reopens_existing(tmp_path):
    url = str(tmp_path / "s.zarr")
    root = store.create_store(url)
    g = store.begin_trajectory(root, KEY, _attrs(), store.base_arrays(2, 6, 8))
    store.mark_complete(g)
    again = store.create_store(url)
    assert store.list_trajectories(again) == [KEY]


def test_open_errors_name_the_store(tmp_path):
    missing = tmp_path / "nope.zarr"
    with pytest.raises(UserError, match=f"{missing}: store not found"):
        store.open_store(str(missing))
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "x.txt").write_text("hi")
    with pytest.raises(UserError, match=f"{plain}: not a zarr group"):
        store.open_store(str(plain))
    with pytest.raises(UserError, match="not empty and is not a zarr store"):
        store.create_store(str(plain))
    (tmp_path / "file").write_text("x")
    with pytest.raises(UserError, match="is a file"):
        store.create_store(str(tmp_path / "file"))
    foreign = tmp_path / "foreign.zarr"
    zarr.open_group(str(foreign), mode="w").attrs["hello"] = 1
    with pytest.raises(UserError, match="not a vo-adapt store"):
        store.open_store(str(foreign))
    with pytest.raises(UserError, match="not a vo-adapt store"):
        store.create_store(str(foreign))


def test_other_schema_version_refused(tmp_path):
    url = str(tmp_path / "s.zarr")
    store.create_store(url)
    zarr.open_group(url, mode="r+").attrs["schema_version"] = 3
    for fn in (lambda: store.open_store(url), lambda: store.open_store(url, "r+"), lambda: store.create_store(url)):
        with pytest.raises(UserError, match=rf"{url}: store has schema_version 3 .*expected schema_version 1 or 2"):
            fn()


def test_trajectory_group_unknown_key(tmp_path):
    root = store.create_store(str(tmp_path / "s.zarr"))
    store.begin_trajectory(root, KEY, _attrs(), store.base_arrays(2, 6, 8))
    with pytest.raises(UserError, match="no trajectory 'Env/Data_easy/P009'.*Env/Data_easy/P000"):
        store.trajectory_group(root, "Env/Data_easy/P009")


def test_codecs_are_named_per_array():
    assert store.codecs_for("rgb", np.uint8) == store.CODECS["rgb"] + (store.CHECKSUM,)
    assert store.codecs_for("images/blur", np.uint8) == store.CODECS["images"] + (store.CHECKSUM,)
    assert store.codecs_for("embed/x/nominal", np.float32) == store.CODECS["embed"] + (store.CHECKSUM,)
    assert store.codecs_for("valid", np.bool_)  # falls back by dtype


def test_read_chunk_equals_zarrs_own_read_for_every_array(fixture_store):
    """``read_chunk`` reads a local store's chunks itself (file, crc32c, one decode); zarr's own
    read of the same frames is the reference: every array of the fixture store (uint8 zstd
    images, float32 blosc flow, float64 records, bool masks), every chunk, the partial last
    chunks included (39 flow rows in chunks of 8, 40 stamps in one chunk of 4096)."""
    root = store.open_store(fixture_store)
    arrays = [a for key in store.list_trajectories(root)
              for _, a in root[key].members(max_depth=None) if isinstance(a, zarr.Array)]
    assert len(arrays) >= 18
    assert all(store._local_chunk_file(a) is not None for a in arrays)  # the path under test
    partial = 0
    for a in arrays:
        c, n = int(a.chunks[0]), int(a.shape[0])
        for k in range(-(-n // c)):
            got, ref = store.read_chunk(a, k), np.asarray(a[k * c:min((k + 1) * c, n)])
            assert got.dtype == ref.dtype and got.shape == ref.shape, (a.path, k)
            np.testing.assert_array_equal(got, ref, err_msg=f"{a.path} chunk {k}")
        partial += n % c != 0
    assert partial >= 4


def _raw_flow_group(tmp_path, t=19, h=6, w=8, chunk=4):
    """A trajectory whose ``flow_px`` is stored uncompressed (:data:`store.RERENDERED_CODECS`,
    as `vo-data upsample` writes it), every chunk written; 18 flow rows in chunks of 4."""
    root = store.create_store(tmp_path / "raw.zarr")
    g = store.begin_trajectory(root, KEY, _attrs(w, h), store.base_arrays(t, h, w), chunk,
                               codecs=store.RERENDERED_CODECS)
    data = _data(t, h, w, seed=3)
    _write_all(g, data, chunk)
    return g, data


def test_rerendered_flow_is_stored_uncompressed_with_its_checksum(tmp_path):
    g, _ = _raw_flow_group(tmp_path)
    chain = tuple(g["flow_px"].metadata.codecs)
    assert [type(c) for c in chain] == [zarr.codecs.BytesCodec, zarr.codecs.Crc32cCodec]
    assert store._local_chunk_file(g["flow_px"])[1] is None  # read by mapping, not decoding
    for name in ("flow_mask", "depth_m", "rgb"):  # the others keep CODECS
        got = [type(c) for c in g[name].compressors]
        assert got == [type(c) for c in store.codecs_for(name, g[name].dtype)], name
    assert store.codecs_for("flow_px", np.float32) == store.CODECS["flow_px"] + (store.CHECKSUM,)


def test_an_uncompressed_chunk_reads_as_zarr_reads_it_and_is_read_only(tmp_path):
    """Every chunk, the partial last one included, against zarr's own read; the values are the
    written ones; the view is read-only (it maps the file)."""
    g, data = _raw_flow_group(tmp_path)
    arr = g["flow_px"]
    c, n = int(arr.chunks[0]), int(arr.shape[0])
    assert n % c != 0
    for k in range(-(-n // c)):
        got = store.read_chunk(arr, k)
        ref = np.asarray(arr[k * c:min((k + 1) * c, n)])
        assert got.dtype == ref.dtype and got.shape == ref.shape, k
        np.testing.assert_array_equal(got, ref, err_msg=f"chunk {k}")
        np.testing.assert_array_equal(got, data["flow_px"][k * c:(k + 1) * c])
        assert not got.flags.writeable
        with pytest.raises(ValueError):
            got[0, 0, 0, 0] = 1.0


def test_a_damaged_uncompressed_chunk_is_refused(tmp_path):
    g, _ = _raw_flow_group(tmp_path)
    arr = g["flow_px"]
    path = tmp_path / "raw.zarr" / store.chunk_key(arr, 1)
    good = path.read_bytes()
    assert len(good) == int(np.prod(arr.chunks)) * 4 + 4
    flipped = bytearray(good)
    flipped[17] ^= 0x01
    path.write_bytes(bytes(flipped))
    with pytest.raises(store.IntegrityError, match=r"chunk 1 .*checksum mismatch"):
        store.read_chunk(arr, 1)
    path.write_bytes(good[:-9])
    with pytest.raises(store.IntegrityError, match=rf"chunk 1 .*has {len(good) - 9} bytes; expected {len(good)}"):
        store.read_chunk(arr, 1)
    path.write_bytes(b"")
    with pytest.raises(store.IntegrityError, match="chunk 1"):
        store.read_chunk(arr, 1)
    path.unlink()
    with pytest.raises(store.IntegrityError, match="chunk 1 .*is missing"):
        store.read_chunk(arr, 1)
    path.write_bytes(good)
    np.testing.assert_array_equal(store.read_chunk(arr, 1), np.asarray(arr[4:8]))


def test_a_mapped_chunk_keeps_its_values_when_the_chunk_is_rewritten(tmp_path):
    """zarr writes a chunk to a new file and renames it over the old one, so a view a reader
    holds is of the old file: it keeps the old values, and the next read sees the new ones."""
    g, data = _raw_flow_group(tmp_path)
    arr = g["flow_px"]
    held = store.read_chunk(arr, 0)
    before = held.copy()
    store.write_frames(arr, 0, -data["flow_px"][:4] - 1.0)
    np.testing.assert_array_equal(held, before)
    np.testing.assert_array_equal(store.read_chunk(arr, 0), -data["flow_px"][:4] - 1.0)


def test_read_chunk_of_a_foreign_layout_goes_through_zarr(tmp_path):
    """An array outside this module's layout (two chunks across a frame, no checksum) is read by
    zarr, with the same values."""
    group = zarr.open_group(str(tmp_path / "a.zarr"), mode="w")
    arr = group.create_array("x", shape=(10, 4, 6), chunks=(4, 2, 6), dtype="f4", fill_value=0)
    arr[:] = np.arange(240, dtype="f4").reshape(10, 4, 6)
    assert store._local_chunk_file(arr) is None
    np.testing.assert_array_equal(store.read_chunk(arr, 2), np.arange(240, dtype="f4").reshape(10, 4, 6)[8:])
