"""The fault corpus (issue 16, vo_data side): every case ends in ONE clear line and a non-zero exit,
or in a correct result, never in exit 0 with a wrong one.

Cases: two writers on one output (one refused, naming the holder; the output equals a single
run's), a crashed writer never leaves its lock held, parameters checked against what a store
holds (incomplete arrays included) before any write, a deleted and a bit-flipped chunk (detected on
every read path and by ``validate``), schema 1 stores still read, output paths refused before any
compute, undecodable / duplicate-key / empty configs, and seeds whose first scene had no loop.

Concurrency is made deterministic: a writer is held at a known point (it prints ``ready`` and waits
for a line on stdin) while the second one runs; nothing here depends on timing.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import zarr

from conftest import run_vo_data, tree_bytes
from factories.raw_tree import write_raw
from vo_data import lock, store
from vo_data.config import read_yaml_mapping
from vo_data.errors import UserError
from vo_data.stages.augment import AugmentConfig, augment
from vo_data.stages.convert import ConvertConfig, convert
from vo_data.regimes import Regime

KEY = "Fixture/Data_easy/P000"


def _one_line(err: str, *needles: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    for n in needles:
        assert n in lines[0], (n, lines[0])
    assert "Traceback" not in err
    return lines[0]


def _store(tmp_path: Path, name: str = "s.zarr", frames: int = 6, augmented: bool = False) -> Path:
    raw = tmp_path / f"raw_{name}"
    if not raw.exists():
        write_raw(raw, frames=frames, height=8, width=10, seed=3)
    url = tmp_path / name
    convert(raw, url, ConvertConfig(chunk_frames=2), show_progress=False)
    if augmented:
        augment(url, AugmentConfig(), show_progress=False)
    return url


def _python(code: str, *args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).parents[1]),
                                                        os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *args], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


HOLDER = """
    import sys
    from vo_data.lock import writer_lock
    with writer_lock(sys.argv[1], command="holder-under-test"):
        print("ready", flush=True)
        sys.stdin.readline()
"""


class _Holder:
    """A process holding the writer lock of ``path`` until released (or killed)."""

    def __init__(self, path: Path) -> None:
        self.proc = _python(HOLDER, str(path))
        assert self.proc.stdout.readline().strip() == "ready", self.proc.stderr.read()

    def release(self) -> None:
        self.proc.stdin.write("\n")
        self.proc.stdin.flush()
        assert self.proc.wait() == 0

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()


# ----------------------------------------------------------------------------- one writer
def test_two_augments_one_refused_output_equals_a_single_run(tmp_path, monkeypatch, capsys):
    """Writer A (seed 0) is held inside its second chunk write; writer B (seed 1) is refused with
    A's pid and command; A then finishes and its streams equal a lone seed-0 run's."""
    url = _store(tmp_path, "s.zarr")
    ref = _store(tmp_path, "ref.zarr")
    augment(ref, AugmentConfig(seed=0), show_progress=False)
    a = _python("""
        import sys
        from vo_data import store
        from vo_data.cli import main
        real, n = store.write_frames, [0]
        def gated(arr, start, data):
            n[0] += 1
            if n[0] == 2:
                print("ready", flush=True)
                sys.stdin.readline()
            real(arr, start, data)
        store.write_frames = gated
        sys.argv = ["vo-data", "augment", sys.argv[1], "--seed", "0"]
        main()
    """, str(url))
    assert a.stdout.readline().strip() == "ready", a.stderr.read()
    code, _, err = run_vo_data(monkeypatch, capsys, "augment", url, "--seed", "1")
    assert code == 2
    _one_line(err, str(url), "in use by another writer", f"pid {a.pid}", "vo-data augment", "--seed 0",
              "since")
    a.stdin.write("\n")
    a.stdin.flush()
    out, a_err = a.communicate()
    assert a.returncode == 0, a_err
    got, want = store.open_store(url)[KEY], store.open_store(ref)[KEY]
    for r in Regime:
        assert np.array_equal(store.read_frames(got[r.array_path]), store.read_frames(want[r.array_path]))
        assert got[r.array_path].attrs.asdict() == want[r.array_path].attrs.asdict()


@pytest.mark.parametrize("command", ["convert", "upsample", "augment", "synth"])
def test_second_writer_refused_naming_the_holder_and_nothing_written(tmp_path, monkeypatch, capsys, command):
    raw = tmp_path / "raw"
    write_raw(raw, frames=4, height=8, width=8)
    src = tmp_path / "src.zarr"
    convert(raw, src, ConvertConfig(chunk_frames=2), show_progress=False)
    target = {"convert": tmp_path / "new.zarr", "upsample": tmp_path / "out.zarr", "augment": src,
              "synth": tmp_path / "synth_raw"}[command]
    locked = target / ".vo-synth" if command == "synth" else target
    holder = _Holder(locked)
    before = tree_bytes(target)
    args = {"convert": ("convert", raw, target), "upsample": ("upsample", src, target, "--rate-hz", "20"),
            "augment": ("augment", target), "synth": ("synth", target, "--frames", "2", "--size", "8",
                                                     "--trajectories", "1", "--quiet")}[command]
    try:
        code, _, err = run_vo_data(monkeypatch, capsys, *args)
        assert code == 2
        _one_line(err, "in use by another writer", f"pid {holder.proc.pid}", "holder-under-test")
        assert tree_bytes(target) == before  # refused before any write
    finally:
        holder.release()
    code, _, err = run_vo_data(monkeypatch, capsys, *args)  # the holder is gone: it runs
    assert code == 0, err


def test_sigkilled_writer_leaves_no_lock(tmp_path, monkeypatch, capsys):
    url = _store(tmp_path)
    holder = _Holder(url)
    assert run_vo_data(monkeypatch, capsys, "augment", url)[0] == 2
    holder.kill()
    assert lock.read_holder(url).pid == holder.proc.pid  # the dead holder's line stays ...
    code, out, err = run_vo_data(monkeypatch, capsys, "augment", url)  # ... but the OS released the lock
    assert code == 0, err and "1 augmented" in out


def test_lock_api(tmp_path):
    d = tmp_path / "run"
    with lock.writer_lock(d, "run directory", command="me") as h:
        assert h.locked and h.pid == os.getpid() and lock.read_holder(d) == h
        with lock.writer_lock(d):  # re-entrant in one process
            pass
        probe = _python("""
            import sys
            from vo_data.lock import writer_lock, LockedError
            try:
                with writer_lock(sys.argv[1], "run directory"):
                    print("got it")
            except LockedError as e:
                print(e)
        """, str(d))
        out, _ = probe.communicate()
        assert f"{d}: run directory in use by another writer (pid {os.getpid()}" in out and "`me`" in out
    assert (d / lock.LOCK_NAME).read_text() == ""  # released cleanly: no holder recorded
    with lock.writer_lock("memory://x") as h:  # URLs cannot be locked: said, not pretended
        assert not h.locked


def test_interrupted_augment_of_other_parameters_refused_then_forced(tmp_path, monkeypatch, capsys):
    url = _store(tmp_path)
    real, calls = store.write_frames, []

    def crash_on_second(arr, start, data):
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("simulated crash")
        real(arr, start, data)

    monkeypatch.setattr(store, "write_frames", crash_on_second)
    with pytest.raises(RuntimeError):
        augment(url, AugmentConfig(seed=0, regimes=(Regime.BLUR_NOISE,)), show_progress=False)
    monkeypatch.setattr(store, "write_frames", real)
    before = tree_bytes(url)
    code, _, err = run_vo_data(monkeypatch, capsys, "augment", url, "--regime", "blur_noise", "--seed", "1")
    assert code == 2
    _one_line(err, "images/blur_noise: partly built (an interrupted run)", "'seed': 0", "'seed': 1", "--force")
    assert tree_bytes(url) == before
    code, _, err = run_vo_data(monkeypatch, capsys, "augment", url, "--regime", "blur_noise", "--seed", "1",
                               "--force")
    assert code == 0, err
    ref = _store(tmp_path, "ref.zarr")
    augment(ref, AugmentConfig(seed=1, regimes=(Regime.BLUR_NOISE,)), show_progress=False)
    path = Regime.BLUR_NOISE.array_path
    assert np.array_equal(store.read_frames(store.open_store(url)[KEY][path]),
                          store.read_frames(store.open_store(ref)[KEY][path]))


def test_complete_group_with_lost_arrays_is_one_line(tmp_path, monkeypatch, capsys):
    """What two crashing upsamples used to leave: a group marked complete with arrays gone."""
    src = _store(tmp_path)
    out = tmp_path / "out.zarr"
    assert run_vo_data(monkeypatch, capsys, "upsample", src, out, "--rate-hz", "20")[0] == 0
    for name in ("rgb", "stamp_s"):
        shutil.rmtree(out / KEY / name)
    code, _, err = run_vo_data(monkeypatch, capsys, "upsample", src, out, "--rate-hz", "20")
    assert code == 2
    _one_line(err, f"{KEY}: marked complete but its arrays ['rgb', 'stamp_s'] are gone")


# ----------------------------------------------------------------------------- integrity
def _chunk_file(url: Path, array: str, k: int) -> Path:
    arr = store.open_store(url)[f"{KEY}/{array}"]
    return url / store.chunk_key(arr, k)


def _delete_chunk(url: Path) -> str:
    _chunk_file(url, "rgb", 1).unlink()
    return "chunk 1 (Fixture/Data_easy/P000/rgb/c/1/0/0/0) is missing"


def _flip_bytes(url: Path) -> str:
    f = _chunk_file(url, "rgb", 1)
    data = bytearray(f.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 3] = bytes(b ^ 0x5A for b in data[mid:mid + 3])
    f.write_bytes(bytes(data))
    return "chunk 1 (Fixture/Data_easy/P000/rgb/c/1/0/0/0) cannot be decoded (ValueError: crc32c checksum mismatch)"


@pytest.mark.parametrize("damage", [_delete_chunk, _flip_bytes], ids=["deleted", "bit-flipped"])
def test_damaged_chunk_is_one_line_on_every_read_path(tmp_path, monkeypatch, capsys, damage):
    url = _store(tmp_path)
    detail = damage(url)
    arr = store.open_store(url)[f"{KEY}/rgb"]
    where = f"{arr.store}: array {KEY}/rgb: {detail}"
    reader = store.ChunkReader(arr)
    assert reader.row(0).shape == (8, 10, 3)  # chunk 0 is intact
    with pytest.raises(store.IntegrityError) as e:
        reader.row(2)
    assert str(e.value).startswith(where)
    with pytest.raises(store.IntegrityError, match="chunk 1"):  # the same through a prefetch thread
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(1) as ex:
            r = store.ChunkReader(arr, ex)
            r.request(1)
            r.row(3)
    with pytest.raises(store.IntegrityError, match="chunk 1"):
        store.read_frames(arr)
    # validate (full) and validate --quick (presence only: a flipped chunk is still present)
    code, out, _ = run_vo_data(monkeypatch, capsys, "validate", url)
    faults = [ln for ln in out.splitlines() if detail in ln]
    assert code == 1 and len(faults) == 1 and faults[0].startswith(f"fault: {url}/{KEY}/rgb: {detail}")
    code, out, _ = run_vo_data(monkeypatch, capsys, "validate", url, "--quick")
    assert ((code == 1 and detail in out) if "missing" in detail else (code == 0 and "valid" in out)), out
    # the stages: augment reads rgb (one line per failed trajectory, exit 2)
    code, _, err = run_vo_data(monkeypatch, capsys, "augment", url)
    assert code == 2
    assert err.strip().splitlines()[0].startswith(f"vo-data: error: {where}") and "Traceback" not in err
    # upsample reads rgb through its own reader
    code, _, err = run_vo_data(monkeypatch, capsys, "upsample", url, tmp_path / "up.zarr", "--rate-hz", "20")
    assert code == 2 and detail in err and "Traceback" not in err


def test_damaged_chunk_through_the_training_loader(tmp_path):
    from vo_rl.streams.loader import LoaderConfig, RegimeStream
    from vo_rl.streams.splits import SplitConfig, resolve_split

    url = _store(tmp_path, augmented=True)
    _chunk_file(url, "images/nominal", 1).unlink()
    _chunk_file(url, "images/blur", 1).unlink()
    _chunk_file(url, "images/blur_noise", 1).unlink()
    refs = resolve_split([str(url)], SplitConfig(), "train")
    stream = RegimeStream(refs, LoaderConfig(shuffle=False), seed=0)
    with pytest.raises(store.IntegrityError, match=r"images/\w+: chunk 1 .* is missing"):
        for _ in range(6):
            stream.next()
    stream.close()


def test_schema_1_store_without_checksums_still_reads(tmp_path, monkeypatch, capsys):
    url = tmp_path / "old.zarr"
    monkeypatch.setattr(store, "CHECKSUM", None)
    monkeypatch.setattr(store, "codecs_for", lambda name, dtype, overrides=None: (zarr.codecs.ZstdCodec(level=1),))
    raw = tmp_path / "raw"
    contents = write_raw(raw, frames=4, height=8, width=8)
    convert(raw, url, ConvertConfig(chunk_frames=2), show_progress=False)
    monkeypatch.undo()
    zarr.open_group(str(url), mode="r+").update_attributes({"schema_version": 1})
    arr = store.open_store(url)[f"{KEY}/rgb"]
    assert not store.has_checksum(arr)
    assert np.array_equal(store.read_frames(arr), contents.rgb)
    code, out, _ = run_vo_data(monkeypatch, capsys, "validate", url)
    assert code == 0 and "schema_version 1: chunks carry no checksums" in out
    _chunk_file(url, "rgb", 1).unlink()  # a lost chunk is still found without checksums
    code, out, _ = run_vo_data(monkeypatch, capsys, "validate", url)
    assert code == 1 and "chunk 1 (Fixture/Data_easy/P000/rgb/c/1/0/0/0) is missing" in out


def test_new_stores_are_schema_2_with_a_checksum_on_every_array(tmp_path):
    url = _store(tmp_path, augmented=True)
    root = store.open_store(url)
    assert store.schema_version(root) == 2
    arrays = [a for _, a in root[KEY].members(max_depth=None) if isinstance(a, zarr.Array)]
    assert len(arrays) == 9 and all(store.has_checksum(a) for a in arrays)


# ----------------------------------------------------------------------------- fail fast
def _bad_outputs(tmp_path: Path) -> list[tuple[str, str]]:
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    cases = [
        ("file://relative.zarr", "a file:// URL needs an absolute path"),
        ("foo://bucket/s.zarr", "unknown URL scheme 'foo'"),
        (str(a_file), "is a file; expected a folder for the store"),
        (str(a_file / "s.zarr"), f"{a_file} is a file; expected a folder for the store"),
        ("/proc/no/such.zarr", "cannot create the store folder"),
    ]
    nonempty = tmp_path / "nonempty"
    nonempty.mkdir()
    (nonempty / "notes.txt").write_text("x")
    cases.append((str(nonempty), "folder exists, is not empty and is not a zarr store"))
    if os.geteuid() != 0:  # root writes anywhere: the permission case needs another user
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        cases.append((str(ro / "s.zarr"), "not writable"))
    return cases


@pytest.mark.parametrize("command", ["convert", "upsample"])
def test_bad_output_refused_before_any_compute(tmp_path, monkeypatch, capsys, command):
    from vo_data import parallel

    raw = tmp_path / "raw"
    write_raw(raw, frames=4, height=8, width=8)
    src = tmp_path / "src.zarr"
    convert(raw, src, ConvertConfig(chunk_frames=2), show_progress=False)
    ran = []
    monkeypatch.setattr(parallel, "run_tasks", lambda *a, **k: ran.append(1))
    for out, expected in _bad_outputs(tmp_path):
        args = ("convert", raw, out) if command == "convert" else ("upsample", src, out, "--rate-hz", "20")
        code, _, err = run_vo_data(monkeypatch, capsys, *args)
        assert code == 2, (out, err)
        _one_line(err, expected)
    assert ran == []  # no task started for any of them


def test_file_url_store_round_trip(tmp_path, monkeypatch, capsys):
    raw = tmp_path / "raw"
    contents = write_raw(raw, frames=4, height=8, width=8)
    url = f"file://{tmp_path}/s.zarr"
    code, _, err = run_vo_data(monkeypatch, capsys, "convert", raw, url)
    assert code == 0, err
    assert np.array_equal(store.read_frames(store.open_store(url)[f"{KEY}/rgb"]), contents.rgb)
    assert run_vo_data(monkeypatch, capsys, "validate", url)[0] == 0


def test_bad_store_inputs_are_one_line(tmp_path, monkeypatch, capsys):
    for args, expected in [
        (("augment", tmp_path / "none.zarr"), "store not found"),
        (("validate", "foo://x"), "unknown URL scheme"),
        (("info", "file://x.zarr"), "a file:// URL needs an absolute path"),
        (("synth", tmp_path / "f" / "sub", "--quiet"), "is a file"),
    ]:
        (tmp_path / "f").write_text("x")
        code, _, err = run_vo_data(monkeypatch, capsys, *args)
        assert code == 2, (args, err)
        _one_line(err, expected)
    assert not (tmp_path / "none.zarr").exists()  # no lock folder created for a store that is not there


# ----------------------------------------------------------------------------- configs
@pytest.mark.parametrize("content, expected", [
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", "not a text file (byte 0 is not UTF-8)"),
    (b"a: 1\nb: 2\na: 3\n", "duplicate key 'a' (first on line 1, again on line 3)"),
    (b"train:\n  seed: 0\n  env:\n    n: 1\n    n: 2\n", "duplicate key 'n' (first on line 4, again on line 5)"),
    (b"", "empty config"),
    (b"# only a comment\n", "empty config"),
    (b"null\n", "empty config"),
    (b"a: [1, 2\n", "not valid YAML at line 2"),
    (b"- 1\n- 2\n", "expected a mapping at the top level, got list"),
    (b"a: \x00\n", "not valid YAML"),
], ids=["binary", "duplicate", "nested-duplicate", "empty", "comment-only", "null", "unclosed", "list", "nul"])
def test_bad_config_files_are_one_line(tmp_path, content, expected):
    f = tmp_path / "c.yaml"
    f.write_bytes(content)
    with pytest.raises(UserError) as e:
        read_yaml_mapping(f)
    assert str(e.value).startswith(f"{f}: ") and expected in str(e.value) and "\n" not in str(e.value)


def test_empty_config_allowed_only_when_asked(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("# nothing\n")
    assert read_yaml_mapping(f, allow_empty=True) == {}
    f.write_text("base: &b {x: 1}\nderived:\n  <<: *b\n  y: 2\n")  # merge keys are not duplicates
    assert read_yaml_mapping(f) == {"base": {"x": 1}, "derived": {"x": 1, "y": 2}}


# ----------------------------------------------------------------------------- every seed works
def test_synth_of_a_seed_that_used_to_crash(tmp_path, monkeypatch, capsys):
    out = tmp_path / "raw"
    code, stdout, err = run_vo_data(monkeypatch, capsys, "synth", out, "--env", "HardCheck", "--seed", "2",
                                    "--frames", "2", "--size", "8", "--trajectories", "1", "--quiet")
    assert code == 0, err
    assert "1 trajectories written" in stdout
    assert (out / "HardCheck/Data_easy/P000/pose_lcam_front.txt").is_file()
