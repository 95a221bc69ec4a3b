"""`vo-data synth`: write fixture trajectories to disk in the exact TartanAirV2 layout.

``OUT_ROOT/<env>/Data_easy/P000/`` (``Data_hard`` for the hard scenes) gets ``image_lcam_front/``, ``depth_lcam_front/``,
``flow_lcam_front/`` (``000000_000001_flow.png`` ...) and ``pose_lcam_front.txt``, encoded by
:mod:`vo_data.tartanair`, and nothing else: a real download looks the same. Frame i is rendered at
``t = i / rate_hz`` seconds along the trajectory.

The parameters of each trajectory are recorded outside it, in
``OUT_ROOT/.vo-synth/<env>/<difficulty>/P000.json`` (hidden: readers skip dot-folders). Rerunning
skips a trajectory whose record matches the requested parameters (same seed, same bytes, so nothing
to redo) and refuses to touch any other existing trajectory unless ``overwrite`` is set; a
trajectory folder without a record is someone else's and refused too.

Each trajectory is written into a hidden ``.P000.partial`` folder next to it and committed in an
order that a crash at any point cannot turn into a wrong skip: an existing folder is moved aside
first, then the record is replaced (atomically), then the new folder is renamed into place, then
the old one removed. At every point either the folder is absent (a rerun writes it) or it is
present with the record of exactly its contents.
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vo_data import atomic
from vo_data import tartanair as ta
from vo_data.config import check_range
from vo_data.errors import UserError
from vo_data.geometry import FlowMask
from vo_data.lock import writer_lock
from vo_data.progress import progress_bar
from vo_data.synth.fixture import DIFFICULTIES, EASY, SYNTH_VERSION, Fixture, fixture
from vo_data.synth.hard import HARD_VERSION

#: Hidden folder of OUT_ROOT holding the parameter records, ``<env>/<difficulty>/<traj>.json``.
RECORD_DIR = ".vo-synth"
#: Where versions before the records moved out kept them: inside the trajectory (read to migrate).
LEGACY_RECORD = "synth.json"
FLOW_MIN_PX = -ta.FLOW_OFFSET / ta.FLOW_SCALE  # the range a uint16 flow PNG can hold
FLOW_MAX_PX = (65535 - ta.FLOW_OFFSET) / ta.FLOW_SCALE
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


@dataclass(frozen=True)
class SynthConfig:
    """Parameters of `vo-data synth`.

    Attributes:
        env: environment folder name (letters, digits, ``_ . -``).
        trajectories: number of trajectories P000 .. P<N-1>.
        frames: frames per trajectory (>= 2, so there is at least one flow pair).
        size: square image size in pixels (intrinsics scale with it).
        rate_hz: frame rate; frame i is rendered at i / rate_hz seconds.
        seed: base seed; trajectory i of env is drawn from (seed, env, i).
        difficulty: ``easy`` or ``hard`` (or their folder names ``Data_easy``, ``Data_hard``,
            which it is normalised to): the easy scenes or the hard ones
            (:mod:`vo_data.synth.hard`).
        overwrite: replace existing trajectories written with other parameters (or not by synth).
    """

    env: str = "Fixture"
    trajectories: int = 2
    frames: int = 40
    size: int = 128
    rate_hz: float = 10.0
    seed: int = 0
    difficulty: str = EASY
    overwrite: bool = False

    def __post_init__(self) -> None:
        if not _NAME.fullmatch(self.env):
            raise UserError(f"env = {self.env!r} is not a valid folder name; expected letters, digits, "
                            "'_', '.' or '-'")
        folder = self.difficulty if self.difficulty in DIFFICULTIES else f"Data_{self.difficulty}"
        if folder not in DIFFICULTIES:
            raise UserError(f"difficulty = {self.difficulty!r}; expected easy or hard (folders "
                            f"{', '.join(DIFFICULTIES)})")
        object.__setattr__(self, "difficulty", folder)
        check_range("trajectories", self.trajectories, 1, 1000)
        check_range("frames", self.frames, 2, 999_999)
        check_range("size", self.size, 8, 4096)
        check_range("rate_hz", self.rate_hz, 0.0, 1000.0, lo_open=True)
        check_range("seed", self.seed, 0, 2**63 - 1)


@dataclass
class SynthReport:
    """What a run did: trajectory folders written and skipped (already complete, same parameters)."""

    written: list[Path] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)


def trajectory_name(index: int) -> str:
    """``P000`` for index 0."""
    return f"P{index:03d}"


def synth_record(cfg: SynthConfig, index: int) -> dict:
    """The parameters recorded for trajectory ``index`` (everything its bytes depend on; an easy
    trajectory's record is what it was before hard scenes existed)."""
    rec = {"generator": "vo_data.synth", "synth_version": SYNTH_VERSION, "seed": cfg.seed,
           "env": cfg.env, "index": index, "frames": cfg.frames, "size": cfg.size,
           "rate_hz": cfg.rate_hz, "camera": ta.DEFAULT_CAMERA}
    if cfg.difficulty != EASY:
        rec.update(difficulty=cfg.difficulty, hard_version=HARD_VERSION)
    return rec


def encodable_flow_mask(flow_px: np.ndarray, flow_mask: np.ndarray) -> np.ndarray:
    """Mask codes with valid pixels whose flow a uint16 PNG cannot hold marked 200 (over threshold)."""
    out = flow_mask.copy()
    too_big = ((flow_px < FLOW_MIN_PX) | (flow_px > FLOW_MAX_PX)).any(axis=-1)
    out[too_big & (flow_mask == FlowMask.VALID)] = FlowMask.OVER_THRESHOLD
    return out


def write_trajectory(fx: Fixture, frames: int, rate_hz: float, folder: Path, on_frame=None) -> None:
    """Render ``frames`` frames of ``fx`` at ``rate_hz`` and write them into ``folder`` (TartanAir layout).

    ``on_frame()`` is called after each frame (for progress).
    """
    cam = ta.DEFAULT_CAMERA
    for sub in (ta.image_dir(cam), ta.depth_dir(cam), ta.flow_dir(cam)):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    stamps_s = np.arange(frames, dtype=np.float64) / rate_hz
    ta.write_poses(folder / ta.pose_file(cam), fx.body_pose_at(stamps_s))
    prev = None
    for i, t in enumerate(stamps_s):
        T_world_cam = fx.pose_at(t)
        rgb, depth_m = fx.render(T_world_cam)
        ta.write_rgb(folder / ta.image_dir(cam) / ta.rgb_name(i, cam), rgb)
        ta.write_depth(folder / ta.depth_dir(cam) / ta.depth_name(i, cam), depth_m)
        if prev is not None:
            flow_px, flow_mask = fx.flow(prev[0], T_world_cam, prev[1], depth_m)
            ta.write_flow_png(folder / ta.flow_dir(cam) / ta.flow_name(i - 1, cam), flow_px,
                              encodable_flow_mask(flow_px, flow_mask))
        prev = (T_world_cam, depth_m)
        if on_frame is not None:
            on_frame()


def record_path(out_root: Path, env: str, difficulty: str, name: str) -> Path:
    """``OUT_ROOT/.vo-synth/<env>/<difficulty>/<name>.json``: the parameter record of one trajectory."""
    return Path(out_root) / RECORD_DIR / env / difficulty / f"{name}.json"


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _write_record(path: Path, record: dict) -> None:
    """Replace the record at ``path`` atomically (a crash leaves the old one or the new one)."""
    atomic.write_text(path, json.dumps(record, indent=1) + "\n")


def _existing_record(final: Path, record: Path) -> dict | None:
    """The record of an existing trajectory folder: its file under RECORD_DIR, else the
    ``synth.json`` an older version left inside the folder, else None (not written by synth)."""
    found = _read_json(record)
    return found if found is not None else _read_json(final / LEGACY_RECORD)


def already_written(final: Path, record: Path, want: dict, overwrite: bool) -> bool:
    """True when ``final`` exists with the record ``want`` (skip it); False when it is absent or
    may be replaced (``overwrite``).

    Raises:
        UserError: it exists with another record (or none) and ``overwrite`` is false.
    """
    if not final.exists():
        return False
    have = _existing_record(final, record)
    if have == want:
        if (final / LEGACY_RECORD).exists():  # an older version's output: move the record out
            _write_record(record, have)
            (final / LEGACY_RECORD).unlink()
        return True
    if not overwrite:
        why = "written with other parameters" if have else "not written by vo-data synth"
        raise UserError(f"{final}: trajectory exists ({why}); expected a new folder, or pass "
                        "--overwrite to replace it")
    return False


def drop_leftovers(final: Path) -> None:
    """Remove the hidden ``.NAME.partial`` / ``.NAME.old`` folders an interrupted run left next to
    ``final`` (never a committed state)."""
    for stale in (final.with_name(f".{final.name}.partial"), final.with_name(f".{final.name}.old")):
        if stale.exists():
            shutil.rmtree(stale)


def commit(partial: Path, final: Path, record: Path, value: dict) -> None:
    """Move the finished ``partial`` folder to ``final`` with its record, in an order that keeps
    "folder present => its record describes it" true at every step (see the module doc)."""
    old = final.with_name(f".{final.name}.old")
    if final.exists():  # --overwrite: move the old copy aside first
        final.rename(old)
    _write_record(record, value)
    partial.rename(final)
    if old.exists():
        shutil.rmtree(old)


def write_synth(out_root: Path, cfg: SynthConfig, progress: bool = True) -> SynthReport:
    """Write ``cfg.trajectories`` fixture trajectories under ``out_root/<env>/<difficulty>/``.

    Raises:
        UserError: a trajectory folder exists with other parameters (or without a record, so not
            from synth) and ``cfg.overwrite`` is false; ``out_root`` is a file.
        LockedError: another `vo-data synth` writes into ``out_root``.
    """
    out_root = Path(out_root)
    if out_root.exists() and not out_root.is_dir():
        raise UserError(f"{out_root}: exists and is not a folder; expected an output folder")
    # one writer per OUT_ROOT; the lock lives with the records, so OUT_ROOT holds what a download holds
    with writer_lock(out_root / RECORD_DIR, "raw root's record folder"):
        return _write_synth(out_root, cfg, progress)


def _write_synth(out_root: Path, cfg: SynthConfig, progress: bool) -> SynthReport:

    base = out_root / cfg.env / cfg.difficulty
    report = SynthReport()
    todo = []
    for i in range(cfg.trajectories):
        final = base / trajectory_name(i)
        record = record_path(out_root, cfg.env, cfg.difficulty, final.name)
        if already_written(final, record, synth_record(cfg, i), cfg.overwrite):
            report.skipped.append(final)
            continue
        todo.append(i)
    base.mkdir(parents=True, exist_ok=True)
    for i in range(cfg.trajectories):
        drop_leftovers(base / trajectory_name(i))
    with progress_bar("synth", unit="frames", fields=("{task.fields[fps]}",), enabled=progress,
                      transient=False) as bar:
        task = bar.add_task("synth", total=len(todo) * cfg.frames, fps="")
        for i in todo:
            final = base / trajectory_name(i)
            partial = base / f".{final.name}.partial"
            key = f"{cfg.env}/{cfg.difficulty}/{final.name}"
            bar.update(task, description=f"synth {key}")

            def tick() -> None:
                bar.advance(task)
                speed = bar.tasks[0].speed
                bar.update(task, fps=f"{speed:.1f} fr/s" if speed else "")

            write_trajectory(fixture(cfg.seed, cfg.env, i, cfg.size, cfg.difficulty), cfg.frames,
                             cfg.rate_hz, partial, tick)
            commit(partial, final, record_path(out_root, cfg.env, cfg.difficulty, final.name),
                   synth_record(cfg, i))
            report.written.append(final)
    return report
