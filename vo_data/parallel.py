"""The one place vo-adapt talks to dask: run independent tasks serially, on a local cluster, or on
an existing dask distributed cluster.

Stages hand :func:`run_tasks` a module-level function and a list of picklable task records (one
per trajectory). Semantics are the same on every path:

- each task runs exactly once, on one worker thread (``threads_per_worker=1``: a task's memory is
  bounded by what the task itself holds, and several processes give real parallelism);
- results come back in task order;
- a task that raises does not stop the others: every task runs to the end, then the first
  exception is re-raised (stages catch their expected, per-trajectory errors inside the task and
  return them as results);
- ``on_done(index, result)`` is called in the driver as each task finishes (progress bars).

``workers=1`` without a scheduler runs in this process with no dask at all (no start-up cost,
plain tracebacks, and the task gets a live ``progress`` callback). With ``workers > 1`` a
``LocalCluster`` of that many single-threaded worker processes is started and closed around the
run; with ``scheduler`` an existing cluster is used (its workers must see the same paths/URLs).
"""

from __future__ import annotations

import logging
from typing import Any, Callable, Sequence

from vo_data.errors import UserError

OnDone = Callable[[int, Any], None]
Progress = Callable[[int], None]


def _run_serial(fn: Callable[..., Any], tasks: Sequence[Any], on_done: OnDone | None,
                progress: Progress | None) -> list[Any]:
    results: list[Any] = []
    error: BaseException | None = None
    for i, task in enumerate(tasks):
        try:
            r = fn(task, progress=progress)
        except Exception as e:  # run the rest, re-raise the first at the end (same as the dask path)
            error = error or e
            r = None
        results.append(r)
        if on_done is not None and r is not None:
            on_done(i, r)
    if error is not None:
        raise error
    return results


def _run_client(client: Any, fn: Callable[..., Any], tasks: Sequence[Any],
                on_done: OnDone | None) -> list[Any]:
    from distributed import as_completed

    futures = [client.submit(fn, t, progress=None, pure=False, key=f"{fn.__name__}-{i}")
               for i, t in enumerate(tasks)]
    index = {f.key: i for i, f in enumerate(futures)}
    results: list[Any] = [None] * len(tasks)
    error: BaseException | None = None
    for fut in as_completed(futures):
        i = index[fut.key]
        if fut.status == "error":
            error = error or fut.exception()
            continue
        results[i] = fut.result()
        if on_done is not None:
            on_done(i, results[i])
    if error is not None:
        raise error
    return results


def runs_serially(workers: int, scheduler: str | None, n_tasks: int) -> bool:
    """Whether :func:`run_tasks` runs the tasks in this process (no dask, live progress)."""
    return scheduler is None and (workers == 1 or n_tasks <= 1)


def run_tasks(
    fn: Callable[..., Any],
    tasks: Sequence[Any],
    *,
    workers: int = 1,
    scheduler: str | None = None,
    on_done: OnDone | None = None,
    progress: Progress | None = None,
) -> list[Any]:
    """Run ``fn(task, progress=...)`` for every task; return the results in task order.

    Args:
        fn: a module-level (picklable) function taking a task and a ``progress`` keyword, which is
            a callable ``progress(n_frames)`` on the serial path and None on a cluster.
        tasks: picklable task records.
        workers: worker processes of the local cluster (1: run serially in this process).
        scheduler: address of an existing dask scheduler (``tcp://host:8786``); overrides workers.
        on_done: called in this process as ``on_done(index, result)`` when a task finishes.
        progress: passed to ``fn`` on the serial path.
    Raises:
        UserError: bad ``workers`` or an unreachable scheduler.
    """
    if workers < 1:
        raise UserError(f"--workers = {workers}: expected at least 1")
    if runs_serially(workers, scheduler, len(tasks)):
        return _run_serial(fn, tasks, on_done, progress)

    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="5s")
        except (OSError, TimeoutError) as e:
            raise UserError(f"--scheduler {scheduler}: cannot connect ({type(e).__name__}: {e}); "
                            "expected the address of a running dask scheduler, e.g. tcp://host:8786") from None
        with client:
            return _run_client(client, fn, tasks, on_done)
    n = min(workers, len(tasks))
    # ":0": the scheduler's HTTP server on a free port (the default 8787 may be taken, and distributed
    # then warns on stderr). Logs at CRITICAL only: task failures come back through the futures,
    # and a loaded machine otherwise prints heartbeat tracebacks while the cluster shuts down.
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=logging.CRITICAL) as cluster, Client(cluster) as client:
        return _run_client(client, fn, tasks, on_done)
