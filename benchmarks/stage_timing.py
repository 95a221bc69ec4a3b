"""Whole-stage timing shared by bench_upsample.py and bench_augment.py (not a benchmark itself).

A stage is timed the way a user runs it: the ``vo-data`` command in a fresh process, on a store of
fixture trajectories (the ray-cast box room textured with scikit-image's photographs) converted
from raw TartanAirV2-layout files. Two trajectory lengths are run and the difference is divided
by the extra frames, so process start-up, imports, numba's cache load and the store's metadata
cancel. Each command's wall time and CPU time (user + system of the child, all its threads) are
measured; the best of ``repeat`` runs is kept (other jobs on a shared machine only ever add time).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

KEY = "Fixture/Data_easy/P000"


def fixture_store(folder: Path, frames: int, size: int, trajectories: int = 1) -> str:
    """A 10 Hz store of ``trajectories`` fixture trajectories of ``frames`` frames at ``size`` px
    (``vo-data synth`` then ``vo-data convert``, in this process)."""
    from vo_data.stages.convert import ConvertConfig, convert
    from vo_data.synth.writer import SynthConfig, write_synth

    raw, url = folder / f"raw_{frames}x{trajectories}", folder / f"store_{frames}x{trajectories}.zarr"
    if not url.exists():
        write_synth(raw, SynthConfig(env="Fixture", trajectories=trajectories, frames=frames, size=size,
                                     rate_hz=10.0, seed=0), progress=False)
        convert(raw, url, ConvertConfig(rate_hz=10.0), show_progress=False)
    return str(url)


@dataclass
class Run:
    """Best wall and CPU seconds of one command over the repeats."""

    wall_s: float
    cpu_s: float


def run_cli(args: list[str], fresh: list[tuple[str, str | None]], repeat: int,
            checkout: Path | None = None) -> Run:
    """Best of ``repeat`` runs of ``vo-data ARGS`` in a fresh process.

    ``fresh``: (path, template) pairs prepared before every run: the path is removed and, when a
    template is given, copied from it (a stage must not find its output already complete).
    ``checkout``: run the ``vo_data`` of another checkout of the project (a baseline, same
    environment), instead of this one.
    """
    env = None
    if checkout is not None:
        env = {**os.environ, "PYTHONPATH": str(Path(checkout).resolve())}
    walls, cpus = [], []
    for _ in range(repeat):
        for path, template in fresh:
            shutil.rmtree(path, ignore_errors=True)
            if template is not None:
                shutil.copytree(template, path)
        t0 = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "vo_data.cli", *args], stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True, env=env,
                                cwd=None if checkout is None else str(checkout))
        _, status, usage = os.wait4(proc.pid, 0)
        walls.append(time.perf_counter() - t0)
        cpus.append(usage.ru_utime + usage.ru_stime)
        proc.returncode = os.waitstatus_to_exitcode(status)
        err = proc.stderr.read()
        proc.stderr.close()
        if proc.returncode != 0:
            raise RuntimeError(f"vo-data {' '.join(args)} failed ({proc.returncode}): {err}")
    return Run(min(walls), min(cpus))


@dataclass
class PerItem:
    """Per-frame cost from a short and a long run: (long - short) / (extra frames), ms."""

    wall_ms: float
    cpu_ms: float
    short: Run
    long: Run
    extra: int


def per_item(short: Run, long: Run, extra: int) -> PerItem:
    return PerItem(1e3 * (long.wall_s - short.wall_s) / extra, 1e3 * (long.cpu_s - short.cpu_s) / extra,
                   short, long, extra)


def load() -> str:
    """The 1/5/15-minute load averages, for the printout."""
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def cpu_count() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def scaling(run: Callable[[int, int], Run], short: int, long: int, trajectories: int = 2,
            per_source: int = 1, unit: str = "frame") -> str:
    """The 1- and 2-worker per-frame figures of a stage over ``trajectories`` trajectories, as
    (long - short) differences so that the dask cluster's start-up cancels; ``run(frames,
    workers)`` times the stage on a store of ``trajectories`` x ``frames``; ``per_source`` output
    frames per extra source frame (4 for upsampling to 40 Hz). Returns the line."""
    extra = trajectories * (long - short) * per_source
    one = per_item(run(short, 1), run(long, 1), extra)
    two = per_item(run(short, 2), run(long, 2), extra)
    return (f"{trajectories} trajectories x {short} / {long} frames, per {unit} (long - short, dask start-up "
            f"cancels): 1 worker {one.wall_ms:.1f} ms wall ({one.cpu_ms:.1f} ms CPU), 2 workers "
            f"{two.wall_ms:.1f} ms wall ({two.cpu_ms:.1f} ms CPU): speed-up {one.wall_ms / two.wall_ms:.2f}x "
            f"= {one.wall_ms / two.wall_ms / 2:.2f} of ideal, {load()}")
