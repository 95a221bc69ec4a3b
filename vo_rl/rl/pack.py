"""Finished PPO runs copied small, for committing and re-evaluating: ``policies/<run>/``.

A run directory of ``vo-rl train`` holds checkpoints and tensorboard logs besides the policy; what
evaluation and export read is ``model.zip``, ``env.json``, ``config.yaml`` (its training s and
settings), ``final.json`` (marks the run finished) and the encoder. :func:`pack_runs` copies those
(plus ``run.json`` and ``split.json``: the command, code version and training split) into
``OUT/<run name>/``. Runs whose encoders are byte-identical (the experiment's runs all copy one
pretrained encoder) share one copy, ``OUT/encoder/``, and their ``env.json`` says
``"encoder_dir": "../encoder"``; the only change made to any copied file. So
``vo-rl evaluate --policy OUT/<run>`` and ``vo-rl export OUT/<run>`` load the packed run as they load the
original, and give the same actions.

``OUT/policies.json`` lists the packed runs (name, source, s, seed, encoder id, sha256 of each file).
Idempotent: a file whose bytes are already right is not rewritten; a run packed earlier under the
same ``OUT`` but not given now is removed (only runs the manifest lists, nothing else).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any, Sequence

from vo_data import atomic
from vo_data.config import read_yaml_mapping
from vo_data.errors import UserError

#: Files of a run directory that a packed policy keeps.
RUN_FILES = ("model.zip", "env.json", "config.yaml", "final.json", "run.json", "split.json")
#: Files that must be there (the rest are provenance, copied when present).
REQUIRED = ("model.zip", "env.json", "config.yaml", "final.json")
ENCODER_FILES = ("encoder.pt", "encoder.json")
MANIFEST = "policies.json"
SHARED_ENCODER = "encoder"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _encoder_dir(run: Path) -> Path:
    env = json.loads((run / "env.json").read_text())
    return run / env.get("encoder_dir", "encoder")


def _encoder_digest(enc: Path) -> str:
    missing = [f for f in ENCODER_FILES if not (enc / f).is_file()]
    if missing:
        raise UserError(f"{enc}: {missing} missing; expected the encoder copy `vo-rl train` writes")
    return hashlib.sha256("".join(_sha256(enc / f) for f in ENCODER_FILES).encode()).hexdigest()


def _put_bytes(dst: Path, data: bytes) -> None:
    if not (dst.is_file() and dst.read_bytes() == data):
        atomic.write_bytes(dst, data)


def _put_file(src: Path, dst: Path) -> None:
    if dst.is_file() and dst.stat().st_size == src.stat().st_size and _sha256(dst) == _sha256(src):
        return
    dst.parent.mkdir(parents=True, exist_ok=True)
    with atomic.atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def check_run(run: Path) -> None:
    """A finished run of ``vo-rl train`` (UserError naming the missing file otherwise)."""
    if not run.is_dir():
        raise UserError(f"{run}: no such run directory; expected a directory written by `vo-rl train`")
    missing = [f for f in REQUIRED if not (run / f).is_file()]
    if missing:
        raise UserError(f"{run}: {missing} missing; expected a finished `vo-rl train` run "
                        "(model.zip and final.json are written at the end)")


def pack_runs(run_dirs: Sequence[str | Path], out_dir: str | Path) -> dict[str, Any]:
    """Copy the finished runs' policies into ``out_dir`` (module docstring); returns the manifest."""
    runs = [Path(r) for r in run_dirs]
    if not runs:
        raise UserError("no run given; expected at least one `vo-rl train` run directory")
    names = [r.resolve().name for r in runs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise UserError(f"runs {dup} given twice (by name); expected distinct run directories")
    for r in runs:
        check_run(r)
    digests = {r: _encoder_digest(_encoder_dir(r)) for r in runs}
    shared = len(set(digests.values())) == 1
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if shared:
        enc_src = _encoder_dir(runs[0])
        for f in ENCODER_FILES:
            _put_file(enc_src / f, out / SHARED_ENCODER / f)
    entries = []
    for run, name in zip(runs, names):
        dst = out / name
        for f in RUN_FILES:
            if not (run / f).is_file() or f == "env.json":
                continue
            _put_file(run / f, dst / f)
        env = json.loads((run / "env.json").read_text())
        if shared:
            env["encoder_dir"] = f"../{SHARED_ENCODER}"
        else:
            env["encoder_dir"] = "encoder"
            for f in ENCODER_FILES:
                _put_file(_encoder_dir(run) / f, dst / "encoder" / f)
        _put_bytes(dst / "env.json", (json.dumps(env, indent=2, sort_keys=True) + "\n").encode())
        cfg = read_yaml_mapping(run / "config.yaml")
        files = sorted(p.relative_to(dst).as_posix() for p in dst.rglob("*") if p.is_file())
        entries.append({"name": name, "source": str(run), "encoder_id": env.get("encoder_id"),
                        "encoder_dir": env["encoder_dir"],
                        "s": float(((cfg.get("env") or {}).get("reward") or {}).get("s", 1.0)),
                        "seed": cfg.get("seed"),
                        "files": {f: _sha256(dst / f) for f in files}})
    _remove_stale(out, set(names))
    manifest = {"runs": entries, "shared_encoder": SHARED_ENCODER if shared else None,
                "encoder_files": ({f: _sha256(out / SHARED_ENCODER / f) for f in ENCODER_FILES}
                                  if shared else None)}
    if not shared and (out / SHARED_ENCODER).is_dir():
        shutil.rmtree(out / SHARED_ENCODER)
    _put_bytes(out / MANIFEST, (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())
    return manifest


def _remove_stale(out: Path, keep: set[str]) -> None:
    """Remove run folders an earlier pack listed in the manifest that are not packed now."""
    path = out / MANIFEST
    if not path.is_file():
        return
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError:
        return
    for entry in old.get("runs", []):
        name = str(entry.get("name", ""))
        if name and name not in keep and "/" not in name and name != SHARED_ENCODER and (out / name).is_dir():
            shutil.rmtree(out / name)


def packed_runs(out_dir: str | Path) -> list[dict[str, Any]]:
    """The manifest entries of a packed ``policies/`` folder (UserError when it has none)."""
    path = Path(out_dir) / MANIFEST
    if not path.is_file():
        raise UserError(f"{out_dir}: no {MANIFEST}; expected a folder written by `vo-rl report`")
    return json.loads(path.read_text())["runs"]
