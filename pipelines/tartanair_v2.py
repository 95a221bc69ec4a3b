"""Recipe: a TartanAirV2 download -> 10/20/40 Hz stores with all three regime streams.

    python pipelines/tartanair_v2.py RAW_ROOT OUT_DIR [--scheduler tcp://host:8786] [--workers N]
        [--rates 10 20 40] [--dry-run]

RAW_ROOT is what `vo-data convert` accepts (a root of environments, one environment or one
trajectory). Every step is one `vo-data` command, resumable and idempotent, so the recipe can be
rerun after an interruption and picks up where it stopped. With `--scheduler` every stage runs on
an existing dask distributed cluster (STORE paths must then be visible to its workers, e.g. a
shared file system or an object-store URL that zarr accepts).

This is the same code path the fixtures go through in `make demo`; only the sizes differ.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def plan(raw_root: str, out_dir: str, rates: list[int], parallel: list[str]) -> list[list[str]]:
    """The commands of the recipe, in order."""
    out = out_dir.rstrip("/")
    s10 = f"{out}/store_10hz.zarr"
    cmds = [["vo-data", "convert", raw_root, s10, *parallel]]
    for r in rates:
        if r != 10:
            cmds.append(["vo-data", "upsample", s10, f"{out}/store_{r}hz.zarr", "--rate-hz", str(r), *parallel])
    for r in rates:
        cmds.append(["vo-data", "augment", f"{out}/store_{r}hz.zarr", "--regime", "all", *parallel])
    for r in rates:
        cmds.append(["vo-data", "validate", f"{out}/store_{r}hz.zarr"])
    return cmds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("raw_root")
    p.add_argument("out_dir")
    p.add_argument("--scheduler", default=None, help="address of an existing dask scheduler")
    p.add_argument("--workers", type=int, default=None, help="local dask workers (default: cores)")
    p.add_argument("--rates", type=int, nargs="+", default=[10, 20, 40])
    p.add_argument("--dry-run", action="store_true", help="print the commands only")
    a = p.parse_args(argv)
    if 10 not in a.rates:
        p.error("--rates must include the source rate 10")
    parallel: list[str] = []
    if a.scheduler:
        parallel += ["--scheduler", a.scheduler]
    if a.workers:
        parallel += ["--workers", str(a.workers)]
    for cmd in plan(a.raw_root, a.out_dir, a.rates, parallel):
        print("$", shlex.join(cmd), flush=True)
        if not a.dry_run:
            rc = subprocess.call([str(BIN / cmd[0]), *cmd[1:]])
            if rc != 0:
                return rc
    return 0


if __name__ == "__main__":
    sys.exit(main())
