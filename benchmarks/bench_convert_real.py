"""Real-dataset ingest: `vo-data convert` of EuRoC / TUM-VI / UZH-FPV layouts against merely
decoding the same PNGs, in the same run.

Per format (fixture sequences rendered once with `vo-data synth --format` into data/bench/real/):
- floor: cv2.imdecode(IMREAD_UNCHANGED) of every image, wall s;
- the whole command a user runs (`vo-data convert SEQ STORE` in a subprocess: text parsing,
  checks, decoding, grey conversion, compression, writes) and the in-process kernel
  (vo_data.stages.convert_real.convert_real), frames/s and the ratio to the floor;
- the text files alone (readers.read_sequence: CSV/space parsing of IMU and ground truth);
- peak memory: tracemalloc peak of the in-process run and max RSS.

Run: .venv/bin/python benchmarks/bench_convert_real.py [--duration-s 4]
Timings on a shared machine are noisy: compare ratios within one run.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
FORMATS = ("euroc", "tumvi", "uzhfpv")


def ensure_raw(root: Path, fmt: str, duration_s: float) -> Path:
    from vo_data.synth.datasets import DatasetSynthConfig, sequence_name, write_dataset_synth

    write_dataset_synth(root / fmt, DatasetSynthConfig(fmt, duration_s=duration_s), progress=False)
    return root / fmt / sequence_name(fmt, 0)


def images(seq: Path, fmt: str) -> list[Path]:
    return sorted((seq / "img").glob("*.png")) if fmt == "uzhfpv" else sorted((seq / "mav0/cam0/data").glob("*.png"))


def floor_s(paths: list[Path]) -> float:
    t = time.perf_counter()
    for p in paths:
        cv2.imdecode(np.fromfile(p, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=4.0)
    args = ap.parse_args()
    from vo_data.datasets.readers import read_sequence
    from vo_data.stages.convert_real import convert_real

    root = REPO / "data" / "bench" / "real"
    print(f"{'format':8s} {'frames':>6s} {'floor fr/s':>10s} {'command fr/s':>12s} {'ratio':>6s} "
          f"{'kernel fr/s':>11s} {'ratio':>6s} {'texts ms':>8s} {'peak MB':>8s}")
    for fmt in FORMATS:
        seq = ensure_raw(root, fmt, args.duration_s)
        files = images(seq, fmt)
        floor_s(files)  # warm the page cache
        fl = floor_s(files)
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            subprocess.run([str(REPO / ".venv/bin/vo-data"), "convert", str(seq), f"{tmp}/cmd.zarr"], check=True,
                           stdout=subprocess.DEVNULL)
            cmd = time.perf_counter() - t
            t = time.perf_counter()
            rep = convert_real(seq, f"{tmp}/k.zarr", show_progress=False)
            kern = time.perf_counter() - t
            assert not rep.failures, rep.failures
            t = time.perf_counter()
            read_sequence(seq, fmt)
            texts = time.perf_counter() - t
            tracemalloc.start()
            convert_real(seq, f"{tmp}/m.zarr", show_progress=False)
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
        n = len(files)
        print(f"{fmt:8s} {n:6d} {n / fl:10.1f} {n / cmd:12.1f} {cmd / fl:6.2f} {n / kern:11.1f} {kern / fl:6.2f} "
              f"{texts * 1e3:8.1f} {peak / 1e6:8.1f}")
    print(f"max RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB; "
          "the command includes interpreter start-up and imports (~1-2 s)")


if __name__ == "__main__":
    sys.exit(main())
