"""What the per-trajectory stages (convert, upsample, augment, export, import) share: running their tasks and
reporting the outcome.

A stage builds one picklable task record per trajectory and a module-level task function that
returns an :class:`Outcome` (a failed one, with its one-line message, for a UserError, so the other
trajectories carry on). :func:`run_stage` runs the tasks through :func:`vo_data.parallel.run_tasks`
under one rich progress bar counted in frames, collects the outcomes in task order and writes the
store's consolidated metadata; :meth:`StageReport.print_summary` is the CLI's closing output.
"""

from __future__ import annotations

import contextlib
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from vo_data import store
from vo_data.errors import UserError
from vo_data.progress import progress_bar

SKIPPED = "skipped"
FAILED = "failed"


@dataclass(frozen=True)
class Outcome:
    """What happened to one trajectory.

    Attributes:
        key: trajectory key ``env/difficulty/name``.
        status: the stage's done word (``converted``, ``upsampled``, ``augmented``), ``skipped``
            (already complete with the same config) or ``failed``.
        frames: T of the trajectory (0 when failed).
        error: the one-line message of a failure.
        built: the arrays a task built, where a stage builds only some (augment's streams).
    """

    key: str
    status: str
    frames: int = 0
    error: str = ""
    built: tuple[str, ...] = ()


@dataclass
class StageReport:
    """The outcomes of a whole run, in trajectory order; ``done`` is the stage's done word."""

    done: str
    outcomes: list[Outcome] = field(default_factory=list)

    @property
    def failures(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.status == FAILED]

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)

    def print_summary(self, where: str, detail: str = "") -> None:
        """Each failure's message as a ``vo-data: error:`` line on stderr, then one stdout line
        ``WHERE: N <done><detail>, M already complete, K failed``."""
        import sys

        for f in self.failures:
            print(f"vo-data: error: {f.error}", file=sys.stderr)
        print(f"{where}: {self.count(self.done)} {self.done}{detail}, {self.count(SKIPPED)} already "
              f"complete, {self.count(FAILED)} failed")


@contextlib.contextmanager
def single_threaded_libraries():
    """OpenCV's and Blosc's own thread pools off (one thread each) for the duration of a task.

    The per-trajectory stages get their parallelism from processes (one per worker) and from their
    own reader/writer threads; the libraries' pools on top only add synchronisation, which on two
    busy cores cost more than it gained: a 640 px upsampled flow chunk took 9.0 ms CPU per frame to
    write with Blosc's two threads and 4.2 ms with one, and `vo-data augment` ran at 70 ms CPU per
    frame with OpenCV's pool, 46 ms without. The previous settings are restored afterwards (the
    stages are also called in-process). Output bytes do not depend on either thread count.
    """
    import cv2
    import numcodecs.blosc

    cv_threads = cv2.getNumThreads()
    blosc_threads = numcodecs.blosc.set_nthreads(1)
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(cv_threads)
        numcodecs.blosc.set_nthreads(blosc_threads)


class BlockWriter:
    """One writer thread that writes (compresses) block k while the caller computes block k+1.

    ``submit(fn, *args)`` first waits for the previous block's write (re-raising its error and
    counting its frames on ``progress``), then hands ``fn(*args)`` (which returns the number of
    frames it wrote) to the thread. So at most one block is in flight: a caller that alternates
    two sets of buffers may refill the one submitted two blocks ago, and every write has ended
    when the ``with`` block exits (before a group or array is marked complete), so the bytes are
    those of a serial run. Zarr's codecs and OpenCV/numba kernels release the GIL, so the two
    overlap on two cores.
    """

    def __init__(self, name: str, progress: Callable[[int], None] | None = None) -> None:
        self.progress = progress
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)
        self._pending: Future | None = None

    def wait(self) -> None:
        """Wait for the block in flight (re-raising its error) and count its frames."""
        pending, self._pending = self._pending, None
        if pending is not None:
            n = pending.result()
            if self.progress is not None:
                self.progress(n)

    def submit(self, fn: Callable[..., int], *args: Any) -> None:
        self.wait()
        self._pending = self._pool.submit(fn, *args)

    def __enter__(self) -> "BlockWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                self.wait()
            elif self._pending is not None:
                self._pending.exception()  # let it end; the caller's error is the one reported
        finally:
            self._pool.shutdown(wait=True)


def resolve_url(url: str, workers: int, scheduler: str | None) -> str:
    """A store URL every worker can open: local paths made absolute (workers may run elsewhere).

    Raises:
        UserError: a ``memory://`` store with several workers or a scheduler (it lives in one process).
    """
    if url.startswith("memory://") and (workers > 1 or scheduler):
        raise UserError(f"{url}: a memory:// store lives in one process; expected --workers 1 "
                        "without --scheduler, or a path/URL every worker can reach")
    return store.canonical_url(url)


def complete_group(url: str, key: str, mode: str = "r", what: str = "trajectory"):
    """Trajectory group ``key`` of the store at ``url``, which a stage reads as its input.

    Raises:
        UserError: no store, no such trajectory, or the trajectory is incomplete.
    """
    group = store.trajectory_group(store.open_store(url, mode), key)
    if not store.is_complete(group):
        raise UserError(f"{url}/{key}: {what} is incomplete; expected a complete one (rerun the "
                        "stage that writes it)")
    return group


def finished_frames(root, key: str, stage: str, config: dict, where: str, done: str,
                    hint: str) -> int | None:
    """T of trajectory ``key`` of ``root`` when it is complete with this stage's ``config`` (skip
    it); None when it is missing or incomplete (write it from scratch).

    Raises:
        UserError: the trajectory is complete and ``stage`` recorded another config there (message
            ``WHERE: already <done> with ...; expected the same options as now (...); <hint>``).
    """
    if not store.has_trajectory(root, key):
        return None
    group = root[key]
    if not store.is_complete(group):
        return None
    record = store.stage_record(group, stage)
    if record is not None and record.get("config") != config:
        raise UserError(f"{where}: already {done} with {record.get('config')}; expected the same "
                        f"options as now ({config}); {hint}")
    base = store.camera_imu_arrays(0, 1, 1, 0, 0) if store.is_camera_imu(group) else store.base_arrays(0, 1, 1)
    lost = [name for name in base if name not in group]
    if lost:
        raise UserError(f"{where}: marked complete but its arrays {lost} are gone; expected every base "
                        "array (the store is damaged: run `vo-data validate`, delete this trajectory "
                        "group and rerun)")
    return int(group["stamp_s"].shape[0])


def stream_blocks(frames: int, chunk_frames: int, n_buffers: int, fill: Callable[[int, int, int], None],
                  write: Callable[[int, int, int], int], progress: Callable[[int], None] | None) -> None:
    """Decode block k+1 in this thread while a writer thread writes block k, chunk by chunk.

    ``fill(buf, start, stop)`` decodes frames start..stop into buffer set ``buf`` (0 or 1);
    ``write(buf, start, stop)`` writes that set and returns the frames written (counted into
    ``progress``). Memory holds ``min(2, n_buffers)`` blocks whatever ``frames`` is; each write ends
    before its buffers are refilled and before this returns, so the bytes equal a serial run's.
    """
    n_buf = max(1, min(2, n_buffers))
    with BlockWriter("stage-write", progress) as writer:
        for k, (start, stop) in enumerate(store.iter_chunk_ranges(frames, chunk_frames)):
            fill(k % n_buf, start, stop)
            writer.submit(write, k % n_buf, start, stop)


def run_stage(fn: Callable[..., Outcome], tasks: Sequence[Any], totals: Sequence[int], *, stage: str,
              done: str, store_url: str | None, workers: int = 1, scheduler: str | None = None,
              show_progress: bool = True) -> StageReport:
    """Run ``fn`` over ``tasks`` under a progress bar, then consolidate the store at ``store_url``
    (None: the stage writes no store, e.g. export).

    Args:
        fn: module-level task function ``fn(task, progress=...) -> Outcome`` (see
            :func:`vo_data.parallel.run_tasks`).
        tasks: picklable task records, one per trajectory.
        totals: frames each task writes when it does its work (the bar's total; 0 when unknown).
        stage: the stage's name (the bar's label).
        done: the status of a task that did its work. On the serial path such a task advanced the
            bar frame by frame itself; every other finished task advances it by its total.
        store_url: the store written to (its consolidated metadata is rewritten at the end), or None.
        workers, scheduler: as for :func:`vo_data.parallel.run_tasks`.
        show_progress: show the bar (on a terminal only).
    """
    from vo_data.parallel import run_tasks, runs_serially

    serial = runs_serially(workers, scheduler, len(tasks))
    with progress_bar(stage, unit="frames") as bar:
        bar_id = bar.add_task(stage, total=sum(totals) or None, visible=show_progress)

        def on_done(i: int, outcome: Outcome) -> None:
            if not serial or outcome.status != done:
                bar.advance(bar_id, totals[i])

        outcomes = run_tasks(fn, tasks, workers=workers, scheduler=scheduler, on_done=on_done,
                             progress=lambda n: bar.advance(bar_id, n))
    if store_url is not None:
        store.consolidate(store_url)
    return StageReport(done, list(outcomes))
