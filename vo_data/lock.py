"""One writer per output: an exclusive, OS-released lock on a folder (a store, a run directory, a
results directory, a raw root).

API::

    from vo_data.lock import writer_lock

    with writer_lock(path, what="store"):      # path: a folder, a file:// URL or any other URL
        ...                                    # write into path

- :func:`writer_lock` ``(path, what="output", command=None)`` is a context manager. For a local
  path (or a ``file://`` URL) it creates the folder if needed (checking on the way that it is
  creatable and writable and not a file: :func:`check_output_dir`), opens ``PATH/.vo-adapt.lock``
  and takes an exclusive ``fcntl.flock`` on it, non-blocking. It yields a :class:`Holder` describing
  this process, which it writes into the lock file (one JSON line: pid, host, command, since).
- A second writer, in another process (or on another open of the same folder in this process,
  from another thread), gets :class:`LockedError`, a :class:`~vo_data.errors.UserError` (one line,
  exit 2) naming the holder: ``PATH: in use by another writer (pid 4711 on host h, `vo-data augment
  ...`, since 2025-01-01T12:00:00+00:00); expected one writer at a time: wait for it to end or
  stop it``. It never waits: two writers never run at once, and none hangs.
- The lock is re-entrant within one process: a nested ``writer_lock`` on the same folder from the
  same process (a stage called by another that already holds it) is a no-op.
- The OS releases the lock when the holding process ends, however it ends (exit, exception,
  SIGKILL, power loss), so a crash never leaves a folder locked. The lock file itself stays,
  emptied on a clean release (after a crash it keeps the dead holder's line, which means nothing
  without the flock). Child processes started with
  ``fork`` share the open lock (they are part of the same writer); exec'd programs do not inherit
  it (the descriptor is close-on-exec).
- URLs other than ``file://`` (``s3://``, ``gs://``, ``memory://`` ...) cannot be locked this way:
  the context manager then yields a holder with ``locked = False`` and does nothing; every command
  that writes a URL says so in its ``--help`` (one writer per URL store is the user's job).
  ``memory://`` stores live in one process, where nothing else can reach them.
- ``flock`` works on local file systems; on network file systems it depends on the server (NFSv4
  and recent Lustre/GPFS honour it across hosts, some SMB/old NFS mounts do not).

:func:`check_output_dir` alone checks an output folder up front (before any compute) without
locking it, and :func:`check_output_file` does the same for an output file.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import threading
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

from vo_data.errors import UserError

LOCK_NAME = ".vo-adapt.lock"

_held: dict[str, int] = {}  # real path of a locked folder -> nesting depth, in this process
_held_guard = threading.Lock()


class LockedError(UserError):
    """Another writer holds the folder's lock."""


@dataclass(frozen=True)
class Holder:
    """Who holds (or would hold) a lock.

    Attributes:
        pid: process id.
        host: host name.
        command: the command line (``vo-data augment STORE --seed 1``).
        since: ISO 8601 time the lock was taken (UTC).
        locked: False for a URL that cannot be locked (nothing was locked).
    """

    pid: int
    host: str
    command: str
    since: str
    locked: bool = True

    def describe(self) -> str:
        return f"pid {self.pid} on host {self.host}, `{self.command}`, since {self.since}"


def local_path(url: str | Path) -> Path | None:
    """The filesystem path of a plain path or ``file://`` URL; None for other URLs."""
    s = str(url)
    if s.startswith("file://"):
        return Path(s[len("file://"):])
    return None if "://" in s else Path(s)


def _command_line() -> str:
    argv = [Path(sys.argv[0]).name if sys.argv else "python"] + sys.argv[1:]
    return " ".join(argv)[:300]


def check_output_dir(path: str | Path, what: str = "output", create: bool = True) -> Path:
    """Check that ``path`` can be an output folder: not a file, creatable, writable.

    With ``create`` the folder (and its parents) is created. Returns the path.

    Raises:
        UserError: ``path`` (or one of its parents) is a file, or a folder on the way cannot be
            created or written.
    """
    p = Path(path)
    for parent in [p, *p.parents]:
        if parent.exists():
            if not parent.is_dir():
                which = "is a file" if parent == p else f"{parent} is a file"
                raise UserError(f"{p}: {which}; expected a folder for the {what}")
            break
    if create:
        try:
            p.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserError(f"{p}: cannot create the {what} folder ({e.strerror or type(e).__name__}); "
                            "expected a writable location") from None
        target = p
    else:
        target = next((q for q in [p, *p.parents] if q.exists()), Path("."))
    if not os.access(target, os.W_OK | os.X_OK):
        raise UserError(f"{target}: not writable; expected a writable folder for the {what} {p}")
    return p


def check_output_file(path: str | Path, what: str = "output") -> Path:
    """Check, before any compute, that the file ``path`` can be written: not a folder, its folder
    creatable and writable (the folder is created). Returns the path.

    Raises:
        UserError: naming the path and the problem.
    """
    p = Path(path)
    if p.is_dir():
        raise UserError(f"{p}: is a folder; expected a file path for the {what}")
    check_output_dir(p.parent if str(p.parent) else Path("."), what)
    if p.exists() and not os.access(p, os.W_OK):
        raise UserError(f"{p}: not writable; expected a writable file for the {what}")
    return p


def read_holder(path: str | Path) -> Holder | None:
    """The holder line recorded in ``path``'s lock file (the last one to lock it), or None."""
    try:
        text = (Path(path) / LOCK_NAME).read_text().strip()
        return Holder(**json.loads(text))
    except (OSError, ValueError, TypeError):
        return None


def _key(p: Path) -> str:
    return os.path.realpath(p)


@contextlib.contextmanager
def writer_lock(path: str | Path, what: str = "output", command: str | None = None) -> Iterator[Holder]:
    """Hold the exclusive writer lock of folder ``path`` for the ``with`` block (module docstring).

    Args:
        path: the folder (created if needed), a ``file://`` URL, or another URL (not locked).
        what: what the folder is, for messages (``store``, ``run directory`` ...).
        command: the holder's command line (default: this process's ``sys.argv``).
    Raises:
        LockedError: another writer holds it (the message names the holder).
        UserError: the folder cannot be created or written, or is a file.
    """
    me = Holder(pid=os.getpid(), host=socket.gethostname(), command=command or _command_line(),
                since=datetime.now(timezone.utc).isoformat(timespec="seconds"))
    local = local_path(path)
    if local is None:
        yield Holder(me.pid, me.host, me.command, me.since, locked=False)
        return
    check_output_dir(local, what)
    key = _key(local)
    with _held_guard:
        if key in _held:  # re-entrant within this process
            _held[key] += 1
            nested = True
        else:
            nested = False
    if nested:
        try:
            yield me
        finally:
            with _held_guard:
                _held[key] -= 1
        return
    lock_file = local / LOCK_NAME
    try:
        fd = os.open(lock_file, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as e:
        raise UserError(f"{lock_file}: cannot open the lock file ({e.strerror}); expected a writable "
                        f"{what} folder") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise UserError(f"{lock_file}: cannot lock ({e.strerror}); expected a file system "
                                "with flock support") from None
            other = read_holder(local)
            who = other.describe() if other is not None else "holder not yet recorded"
            raise LockedError(f"{local}: {what} in use by another writer ({who}); expected one writer "
                              "at a time: wait for it to end or stop it") from None
        line = (json.dumps(asdict(me)) + "\n").encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, line, 0)
        with _held_guard:
            _held[key] = 1
        try:
            yield me
        finally:
            with _held_guard:
                _held.pop(key, None)
            os.ftruncate(fd, 0)  # released: no holder (a crash leaves the line, without the flock)
    finally:
        os.close(fd)  # releases the flock
