"""Atomic file writes: a reader sees the old file or the new one, never half of one.

Every small output the project writes (JSON and YAML records, tables, plots, checkpoints, exported
models) goes through here: the content is written to a temporary file in the same folder (so the
rename stays on one file system), flushed and fsynced, then renamed over the target with
:func:`os.replace`, and the folder is fsynced so the rename itself survives a power cut. A crash at
any point leaves at worst a stray ``.NAME.PID.tmpSUFFIX`` file, never a truncated ``NAME``.

The temporary name keeps the target's suffix, so writers that pick their format from the file
name (matplotlib's ``savefig``, ``torch.onnx.export``) work through :func:`atomic_path` unchanged.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any, Iterator

import yaml


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # some file systems do not open folders; the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically.

    The parent folder is created. On an exception the temporary file is removed and ``path`` is
    left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        yield tmp
        _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    _fsync_dir(path.parent)


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns ``path``."""
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: str | Path, obj: Any, **dumps_kwargs: Any) -> Path:
    """Write ``json.dumps(obj, **dumps_kwargs)`` to ``path`` atomically; returns ``path``."""
    return write_text(path, json.dumps(obj, **dumps_kwargs))


def write_yaml(path: str | Path, obj: Any, *, sort_keys: bool = False) -> Path:
    """Write ``yaml.safe_dump(obj)`` to ``path`` atomically; returns ``path``."""
    return write_text(path, yaml.safe_dump(obj, sort_keys=sort_keys))

