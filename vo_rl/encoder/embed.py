"""The embedding cache: ``vo-rl embed STORE --encoder DIR``.

The encoder is frozen and the regime streams are fixed, so each frame's embedding in each regime
is computed once and stored in its trajectory at ``embed/<encoder id>/<regime>`` (T, 128) float32
(arrays added and completed through :mod:`vo_data.store`). The env reads the cache through its
loader when present and otherwise embeds live; both call :func:`vo_rl.encoder.model.embed_gray`, so
cached and live values are identical.

Resumable and idempotent: complete cache arrays are skipped, an interrupted one is rebuilt from
scratch (it stays ``complete = false`` until its last chunk is written), and a rerun writes the
same bytes. Images are read one zarr chunk at a time; embeddings are written in whole chunks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vo_data import store as vstore
from vo_data.errors import UserError
from vo_data.progress import progress_bar
from vo_data.regimes import Regime
from vo_rl.encoder.model import EMBED_DIM, embed_gray, load_encoder
from vo_rl.streams.loader import embed_path, embedding_is_current


@dataclass
class EmbedReport:
    """What :func:`embed_store` did: (trajectory, regime) pairs written and skipped."""

    encoder_id: str = ""
    written: list[tuple[str, str]] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    missing: list[tuple[str, str]] = field(default_factory=list)
    frames: int = 0


def embed_store(store_url: str | Path, encoder_dir: str | Path,
                regimes: Sequence[Regime] = tuple(Regime), *, force: bool = False,
                show_progress: bool = True) -> EmbedReport:
    """Cache the embeddings of every complete trajectory's regime streams.

    Args:
        store_url: the store (opened for writing).
        encoder_dir: saved encoder directory.
        regimes: streams to embed; a trajectory without a stream is listed in ``missing``.
        force: recompute complete caches too.
        show_progress: rich progress bar over frames.

    Raises:
        UserError: not a store, no complete trajectory, or a bad encoder directory.
    """


    encoder, enc_id = load_encoder(encoder_dir)
    url = str(store_url)
    with vstore.writer_lock(url):  # one writer per store: embed, augment, upsample, convert
        return _embed_store(url, encoder, enc_id, encoder_dir, regimes, force, show_progress)


def _embed_store(url: str, encoder: Any, enc_id: str, encoder_dir: str | Path, regimes: Sequence[Regime],
                 force: bool, show_progress: bool) -> EmbedReport:
    root = vstore.open_store(url, "r+")
    keys = vstore.list_trajectories(root)
    if not keys:
        raise UserError(f"{url}: no complete trajectory; expected a store written by `vo-data convert`")
    report = EmbedReport(encoder_id=enc_id)
    todo = []
    for key in keys:
        group = root[key]
        for regime in regimes:
            if not vstore.is_array_complete(group, regime.array_path):
                report.missing.append((key, regime.value))
            elif not force and embedding_is_current(group, enc_id, regime):
                report.skipped.append((key, regime.value))
            else:
                todo.append((key, regime))
    total = sum(int(root[k][r.array_path].shape[0]) for k, r in todo)
    with progress_bar("embed", unit="frames", enabled=show_progress) as bar:
        task = bar.add_task("embed", total=total or None)
        for key, regime in todo:
            group = root[key]
            images = group[regime.array_path]
            n = int(images.shape[0])
            arr = vstore.add_array(group, embed_path(enc_id, regime), (n, encoder_dim()), np.float32,
                                   attrs={"encoder_id": enc_id, "regime": regime.value,
                                          "source": regime.array_path,
                                          "source_fingerprint": vstore.array_fingerprint(group, regime.array_path),
                                          "encoder_dir": str(Path(encoder_dir).resolve())})
            out_chunk, in_chunk = int(arr.chunks[0]), int(images.chunks[0])
            for start, stop in vstore.iter_chunk_ranges(n, out_chunk):
                block = np.empty((stop - start, encoder_dim()), np.float32)
                # read whole image chunks (aligned to the image array's chunks) inside the block
                s = start
                while s < stop:
                    e = min(stop, (s // in_chunk + 1) * in_chunk)
                    block[s - start:e - start] = embed_gray(encoder, vstore.read_frames(images, s, e))
                    bar.advance(task, e - s)
                    s = e
                vstore.write_frames(arr, start, block)
            vstore.mark_array_complete(arr)
            vstore.append_stage(group, "embed", {"encoder_id": enc_id, "regime": regime.value})
            report.written.append((key, regime.value))
            report.frames += n
    vstore.consolidate(url)
    return report


def encoder_dim() -> int:
    return EMBED_DIM
