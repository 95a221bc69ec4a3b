"""Pool workers die with their parent, however it dies (SIGKILL included)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

from vo_data.pool import process_pool


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead, merely not yet reaped by its new parent
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(") ")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False
    return True


def _square(x: int) -> int:
    return x * x


def test_pool_runs_tasks():
    with process_pool(2) as pool:
        assert list(pool.map(_square, range(5))) == [0, 1, 4, 9, 16]


PARENT = textwrap.dedent("""
    import os, sys, time
    from vo_data.pool import process_pool

    def pid_then_sleep(_):
        return os.getpid()

    if __name__ == "__main__":
        pool = process_pool(2)
        pids = set(pool.map(pid_then_sleep, range(8)))
        pids |= {p.pid for p in pool._processes.values()}
        print(" ".join(map(str, sorted(pids))), flush=True)
        time.sleep(600)   # killed long before
""")


def test_sigkill_of_the_parent_leaves_no_worker(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        workers = [int(p) for p in parent.stdout.readline().split()]
        assert workers and all(_alive(p) for p in workers)
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        # PR_SET_PDEATHSIG kills them at once; the portable watcher within a second. Wait for the
        # condition itself (no fixed sleep), with a bound far above either path.
        deadline = time.monotonic() + 60
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [p for p in workers if _alive(p)]
    finally:
        if parent.poll() is None:
            parent.kill()
