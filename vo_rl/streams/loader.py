"""The regime-switching frame stream over a split (paper, "Appearance-Regime Switching").

Each parallel environment owns one :class:`RegimeStream`: an endless sequence of
:class:`LoaderFrame` over the trajectories of a split (:mod:`vo_rl.streams.splits`), from one or more
stores at any rate.

* Order: the trajectories are played whole, frame 0 to T-1, in a seeded random order that is
  reshuffled after every pass (``shuffle: false`` keeps split order). Reaching the end of a
  trajectory starts a new sequence (``new_sequence`` is set on its first frame).
* Regimes: each sequence gets its own schedule from :mod:`vo_rl.streams.schedule` (first regime ~ p,
  holds L ~ U{16..64} loader steps, switches to a different regime). A switch changes only the
  image read: frame index, flow and everything downstream carry on.
* Reads are chunk-aware: every array is read one whole zarr chunk along time at a time, the
  current chunk is kept, and the next chunk is read in a background thread before it is needed
  (for a regime stream only if the schedule shows that regime in it; near a sequence's end the
  next sequence's first chunks). A trajectory is never loaded whole.

Randomness: ``seed`` (an int or a sequence of ints, e.g. ``(base_seed, env_index)``) seeds a
``numpy.random.SeedSequence`` spawning two generators, one for the trajectory order and one for
the schedules, so the same seed gives the same frames, regimes and order.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from vo_data import store as vstore
from vo_data.errors import UserError
from vo_data.regimes import Regime
from vo_data.store import ChunkReader
from vo_rl.streams.schedule import ScheduleConfig, Segment, regime_per_frame, sample_segments
from vo_rl.streams.splits import TrajRef

EMBED_GROUP = "embed"


@dataclass(frozen=True)
class LoaderConfig:
    """Stream settings.

    Attributes:
        schedule: regime switching.
        shuffle: seeded random trajectory order per pass (else split order every pass).
        prefetch: read the next chunk in a background thread.
    """

    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    shuffle: bool = True
    prefetch: bool = True


@dataclass(frozen=True)
class LoaderFrame:
    """One loader step.

    Attributes:
        ref: the trajectory.
        frame: index in the trajectory.
        regime: the regime whose image this is.
        gray: (H, W) uint8 image of ``regime``.
        flow_px: (H, W, 2) float32 ground-truth flow from frame-1 to frame at frame-1's pixels;
            None on frame 0 or when the stream was built without flow.
        flow_mask: (H, W) uint8 TartanAir codes (0 valid) for ``flow_px``; None likewise.
        embedding: (128,) float32 cached embedding of ``gray`` or None when not cached.
        new_sequence: first frame of a sequence.
    """

    ref: TrajRef
    frame: int
    regime: Regime
    gray: np.ndarray
    flow_px: np.ndarray | None
    flow_mask: np.ndarray | None
    embedding: np.ndarray | None
    new_sequence: bool

    @property
    def split_index(self) -> int:
        """Index of this frame in the split (the privileged frame index)."""
        return self.ref.offset + self.frame


# --- store access (read only) ---------------------------------------------------------------


def embed_path(encoder_id: str, regime: Regime) -> str:
    """Path of the embedding cache of one regime inside a trajectory group."""
    return f"{EMBED_GROUP}/{encoder_id}/{regime.value}"


def embedding_is_current(group: Any, encoder_id: str, regime: Regime) -> bool:
    """Whether ``group`` holds a complete embedding cache of ``regime`` by ``encoder_id`` computed
    from the stream as it is now (a stream rebuilt with other parameters makes it stale)."""
    path = embed_path(encoder_id, regime)
    if not vstore.is_array_complete(group, path):
        return False
    return group[path].attrs.get("source_fingerprint") == vstore.array_fingerprint(group, regime.array_path)


@dataclass
class _Sequence:
    """One planned pass over a trajectory: its schedule and its readers (opened lazily)."""

    ref: TrajRef
    segments: list[Segment]
    regime_index: np.ndarray  # (T,) int8 into schedule.regimes
    readers: dict[str, ChunkReader] = field(default_factory=dict)


class RegimeStream:
    """Endless stream of :class:`LoaderFrame` over a split for one environment.

    Args:
        refs: the split's trajectories (:func:`vo_rl.streams.splits.resolve_split`).
        cfg: loader settings.
        seed: int or sequence of ints (e.g. ``(seed, env_index)``).
        with_flow: read ``flow_px``/``flow_mask`` (the env's reward needs them).
        encoder_id: read cached embeddings ``embed/<encoder_id>/<regime>`` where present.
    """

    def __init__(self, refs: Sequence[TrajRef], cfg: LoaderConfig = LoaderConfig(),
                 seed: int | Sequence[int] = 0, *, with_flow: bool = True,
                 encoder_id: str | None = None) -> None:
        if not refs:
            raise UserError("the split has no trajectories; expected at least one")
        self.refs = list(refs)
        self.cfg = cfg
        self.with_flow = with_flow
        self.encoder_id = encoder_id
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="vo-rl-prefetch") if cfg.prefetch else None
        self._groups: dict[tuple[str, str], Any] = {}
        self._roots: dict[str, Any] = {}
        self._arrays: dict[tuple[str, str, str], Any] = {}
        self.reseed(seed)

    # -- planning ------------------------------------------------------------------------------
    def reseed(self, seed: int | Sequence[int]) -> None:
        """Restart the stream from the beginning of a freshly seeded order and schedule."""
        entropy = [int(seed)] if np.isscalar(seed) else [int(s) for s in seed]
        order_ss, sched_ss = np.random.SeedSequence(entropy).spawn(2)
        self._order_rng = np.random.default_rng(order_ss)
        self._sched_rng = np.random.default_rng(sched_ss)
        self._order: list[int] = []
        self._current = self._plan_next()
        self._next = self._plan_next()
        self._t = 0
        self.sequences_started = 1
        if self._executor is not None:
            self._prefetch_start(self._current)

    def _plan_next(self) -> _Sequence:
        if not self._order:
            n = len(self.refs)
            self._order = list(self._order_rng.permutation(n) if self.cfg.shuffle else range(n))
        ref = self.refs[int(self._order.pop(0))]
        segments = sample_segments(ref.n_frames, self.cfg.schedule, self._sched_rng)
        return _Sequence(ref, segments, regime_per_frame(segments, self.cfg.schedule))

    @property
    def current_segments(self) -> list[Segment]:
        """The schedule of the sequence being played."""
        return self._current.segments

    # -- reading -------------------------------------------------------------------------------
    def _group(self, ref: TrajRef) -> Any:
        gk = (ref.store, ref.key)
        if gk not in self._groups:
            if ref.store not in self._roots:
                self._roots[ref.store] = vstore.open_store(ref.store, mode="r")
            self._groups[gk] = self._roots[ref.store][ref.key]
        return self._groups[gk]

    def _array(self, ref: TrajRef, path: str) -> Any:
        """The array ``path`` of ``ref``'s trajectory, or None if it is absent, incomplete or (an
        embedding cache) stale; opened and checked once per stream, since a trajectory is
        played many times and opening an array reads its metadata."""
        ak = (ref.store, ref.key, path)
        if ak not in self._arrays:
            group = self._group(ref)
            if path.startswith(EMBED_GROUP + "/"):   # a stale embedding cache is no cache
                ok = embedding_is_current(group, self.encoder_id, Regime(path.rsplit("/", 1)[1]))
            else:
                ok = vstore.is_array_complete(group, path)
            self._arrays[ak] = group[path] if ok else None
        return self._arrays[ak]

    def _reader(self, seq: _Sequence, path: str) -> ChunkReader | None:
        """The reader of ``path`` in ``seq``'s trajectory (None, remembered, if it is absent)."""
        if path not in seq.readers:
            array = self._array(seq.ref, path)
            seq.readers[path] = None if array is None else ChunkReader(array, self._executor)
        return seq.readers[path]

    def _image_readers(self, seq: _Sequence, regime: Regime) -> list[ChunkReader]:
        readers = [self._reader(seq, regime.array_path)]
        if self.encoder_id is not None:
            readers.append(self._reader(seq, embed_path(self.encoder_id, regime)))
        return [r for r in readers if r is not None]

    def _prefetch(self, seq: _Sequence, t: int) -> None:
        """On the first row of a chunk, request the next chunk of every array that will need it."""
        for i, regime in enumerate(self.cfg.schedule.regimes):
            for reader in self._image_readers(seq, regime):
                if t % reader.chunk_len == 0:
                    k = reader.chunk_of(t) + 1
                    upcoming = seq.regime_index[k * reader.chunk_len:(k + 1) * reader.chunk_len]
                    if np.any(upcoming == i):
                        reader.request(k)
        if self.with_flow and t >= 1:
            for path in ("flow_px", "flow_mask"):
                reader = self._reader(seq, path)
                if (t - 1) % reader.chunk_len == 0:
                    reader.request(reader.chunk_of(t - 1) + 1)

    def _prefetch_start(self, seq: _Sequence) -> None:
        """Request the first chunks of a sequence that is about to start."""
        regime = self.cfg.schedule.regimes[int(seq.regime_index[0])]
        for reader in self._image_readers(seq, regime):
            reader.request(0)
        if self.with_flow and seq.ref.n_frames > 1:
            for path in ("flow_px", "flow_mask"):
                self._reader(seq, path).request(0)

    def next(self) -> LoaderFrame:
        """The next loader step (advances the stream by one frame)."""
        if self._t >= self._current.ref.n_frames:
            self._current, self._next = self._next, self._plan_next()
            self._t = 0
            self.sequences_started += 1
        seq, t = self._current, self._t
        regime = self.cfg.schedule.regimes[int(seq.regime_index[t])]
        img_reader = self._reader(seq, regime.array_path)
        if self._executor is not None:
            self._prefetch(seq, t)
            if t == max(0, seq.ref.n_frames - img_reader.chunk_len):
                self._prefetch_start(self._next)
        gray = img_reader.row(t)
        flow = mask = None
        if self.with_flow and t >= 1:
            flow = self._reader(seq, "flow_px").row(t - 1)
            mask = self._reader(seq, "flow_mask").row(t - 1)
        embedding = None
        if self.encoder_id is not None:
            emb_reader = self._reader(seq, embed_path(self.encoder_id, regime))
            if emb_reader is not None:
                embedding = emb_reader.row(t)
        self._t += 1
        return LoaderFrame(ref=seq.ref, frame=t, regime=regime, gray=gray, flow_px=flow,
                           flow_mask=mask, embedding=embedding, new_sequence=(t == 0))

    @property
    def frames_left(self) -> int:
        """Frames of the current sequence not yet returned."""
        return self._current.ref.n_frames - self._t

    def close(self) -> None:
        """Stop the prefetch thread."""
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None

    def __del__(self) -> None:  # best effort; streams live as long as their env
        try:
            self.close()
        except Exception:
            pass
