"""Local process pools whose workers never outlive the process that started them.

``vo-rl pso`` and ``vo-rl evaluate`` run their jobs in a :class:`~concurrent.futures.ProcessPoolExecutor`
(spawned workers, each a few hundred MB with numba and torch loaded). Python's pool stops its
workers on a normal exit or an exception, but when the parent is SIGKILLed (out-of-memory killer,
``kill -9``, a cluster scheduler's preemption) nobody tells them and they sit idle forever.

Every worker of :func:`process_pool` therefore watches its parent two ways:

- on Linux, ``prctl(PR_SET_PDEATHSIG, SIGKILL)``: the kernel kills the worker the moment the
  parent dies (the standard library has no wrapper; ctypes calls libc's ``prctl`` directly);
- everywhere, a daemon thread that checks once per ``poll_s`` whether the parent's pid is still
  the worker's parent, and exits the worker if not (covers systems without ``prctl`` and the
  window before ``prctl`` took effect).
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Callable, Sequence

from vo_data.progress import progress_bar

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _watch_parent(parent_pid: int, poll_s: float) -> None:
    while True:
        if os.getppid() != parent_pid:
            os._exit(1)
        time.sleep(poll_s)


def _worker_init(parent_pid: int, poll_s: float, init: Callable[..., Any] | None,
                 initargs: tuple[Any, ...]) -> None:
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):  # no libc prctl: the watcher thread alone
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid, poll_s), daemon=True,
                     name="vo-adapt-parent-watch").start()
    if init is not None:
        init(*initargs)


def process_pool(max_workers: int, initializer: Callable[..., Any] | None = None,
                 initargs: tuple[Any, ...] = (), poll_s: float = 1.0) -> ProcessPoolExecutor:
    """A spawn-context :class:`ProcessPoolExecutor` whose workers die with this process.

    Args:
        max_workers: worker processes.
        initializer, initargs: run in each worker after the parent watch is set up.
        poll_s: period of the portable parent check, seconds.
    """
    return ProcessPoolExecutor(max_workers=max_workers, mp_context=mp.get_context("spawn"),
                               initializer=_worker_init,
                               initargs=(os.getpid(), float(poll_s), initializer, tuple(initargs)))


def run_jobs(fn: Callable[..., Any], jobs: Sequence[Any], weight: Callable[[Any], int], *, workers: int,
             label: str, unit: str = "updates", progress: bool = True) -> None:
    """Run ``fn(job, advance)`` for every job under one progress bar, here or in a :func:`process_pool`.

    With ``workers <= 1`` (or one job) the jobs run in this process and ``advance(n)`` moves the
    bar as they go; otherwise they run as ``fn(job)`` in a pool of ``min(workers, len(jobs))``
    processes and the bar moves by ``weight(job)`` as each ends. The first job error is raised.
    """
    if not jobs:
        return
    bar_ctx = progress_bar(label, unit=unit) if progress else contextlib.nullcontext(None)
    with bar_ctx as bar:
        task = bar.add_task(label, total=sum(weight(j) for j in jobs)) if bar else None
        if workers <= 1 or len(jobs) == 1:
            for j in jobs:
                fn(j, (lambda n: bar.advance(task, n)) if bar else None)
            return
        with process_pool(min(workers, len(jobs))) as pool:
            futs = {pool.submit(fn, j): j for j in jobs}
            for f in as_completed(futs):
                f.result()
                if bar:
                    bar.advance(task, weight(futs[f]))
