"""Train/test splits: trajectory keys (or glob patterns) resolved against one or more stores.

A split is a list of trajectory keys ``ENV/DIFFICULTY/TRAJ`` or ``fnmatch`` patterns over them
(``*/Data_easy/P00[0-4]``). Every pattern is matched in every store given, so one split can name
the same trajectories at 10, 20 and 40 Hz when several stores are passed. Resolution order is
store order, then key order, which fixes each frame's *split index* (``offset + frame``), the
frame index the privileged critic sees.
"""

from __future__ import annotations

import fnmatch
from dataclasses import dataclass
from typing import Any, Sequence

from vo_data import store as vstore
from vo_data.config import json_digest
from vo_data.errors import UserError
from vo_data.regimes import Regime


@dataclass(frozen=True)
class SplitConfig:
    """Trajectory keys or patterns of the train and test splits.

    Attributes:
        train: keys/patterns of the training split; empty means every complete trajectory of the
            given stores that the test split does not name.
        test: keys/patterns of the test split (may be empty).
    """

    train: tuple[str, ...] = ()
    test: tuple[str, ...] = ()


@dataclass(frozen=True)
class TrajRef:
    """One trajectory of a resolved split.

    Attributes:
        store: the store path or URL as given.
        key: trajectory group key ``ENV/DIFFICULTY/TRAJ``.
        n_frames: frames T.
        rate_hz: frame rate of this store's trajectory.
        width, height: image size, px.
        K: (3, 3) intrinsics as nested tuples.
        offset: split index of frame 0 (frames of the trajectories before it in the split).
    """

    store: str
    key: str
    n_frames: int
    rate_hz: float
    width: int
    height: int
    K: tuple[tuple[float, ...], ...]
    offset: int

    @property
    def name(self) -> str:
        """``store::key`` for messages and records."""
        return f"{self.store}::{self.key}"


def _match(patterns: Sequence[str], keys: Sequence[str]) -> list[str]:
    return [k for k in keys if any(fnmatch.fnmatchcase(k, p) for p in patterns)]


def resolve_split(stores: Sequence[str], cfg: SplitConfig, split: str,
                  regimes: Sequence[Regime] = tuple(Regime), need_flow: bool = True) -> list[TrajRef]:
    """The trajectories of ``split`` ("train" or "test") in the given stores, in split order.

    Args:
        stores: store paths/URLs.
        cfg: the split patterns.
        split: "train" or "test".
        regimes: regime streams each trajectory must hold.
        need_flow: whether ``flow_px``/``flow_mask`` must be present.

    Raises:
        UserError: unknown split, a pattern that matches nothing in any store, an empty split, a
            trajectory in both splits, or a trajectory missing a needed array.
    """

    if split not in ("train", "test"):
        raise UserError(f"split = {split!r} is not allowed; expected one of ['train', 'test']")
    if not stores:
        raise UserError("no store given; expected at least one --data STORE")
    listed = {s: complete_trajectories(s) for s in stores}
    all_keys = sorted({k for keys in listed.values() for k in keys})
    for name, patterns in (("train", cfg.train), ("test", cfg.test)):
        for p in patterns:
            if not _match([p], all_keys):
                raise UserError(f"splits.{name}: {p!r} matches no complete trajectory in "
                                f"{list(stores)}; expected one of {all_keys}")
    test_keys = set(_match(cfg.test, all_keys))
    train_keys = set(_match(cfg.train, all_keys)) if cfg.train else set(all_keys) - test_keys
    both = sorted(train_keys & test_keys)
    if both:
        raise UserError(f"splits: {both} are in both train and test; expected disjoint splits")
    chosen = train_keys if split == "train" else test_keys
    refs: list[TrajRef] = []
    offset = 0
    for s in stores:
        for key in listed[s]:
            if key not in chosen:
                continue
            ref = describe_trajectory(s, key, offset, regimes, need_flow)
            refs.append(ref)
            offset += ref.n_frames
    if not refs:
        raise UserError(f"splits.{split}: no trajectories in {list(stores)}; expected at least one")
    return refs



def complete_trajectories(store: str) -> list[str]:
    """Sorted keys of the complete trajectories of ``store``."""
    return vstore.list_trajectories(vstore.open_store(store, mode="r"), complete_only=True)



def data_fingerprint(refs: Sequence[TrajRef], arrays: Sequence[str]) -> str:
    """SHA-256 identity of the data ``arrays`` of ``refs`` hold, for cache keys.

    Covers each store's schema version, each trajectory's stage records (``convert``,
    ``upsample``, ... with their parameters; embedding records excluded: an embedding of another
    encoder changes nothing read here) and each listed array's :func:`vo_data.store.array_fingerprint`.
    Any rebuild upstream changes it.
    """
    roots: dict[str, Any] = {}
    parts = []
    for r in refs:
        if r.store not in roots:
            roots[r.store] = vstore.open_store(r.store, mode="r")
        group = vstore.trajectory_group(roots[r.store], r.key)
        parts.append({"store": r.store, "key": r.key,
                      "schema_version": roots[r.store].attrs.get("schema_version"),
                      "stages": [s for s in group.attrs.get("stages", []) if s.get("name") != "embed"],
                      "arrays": {a: vstore.array_fingerprint(group, a) for a in arrays}})
    return json_digest(parts)


def describe_trajectory(store: str, key: str, offset: int, regimes: Sequence[Regime],
                        need_flow: bool) -> TrajRef:
    """A :class:`TrajRef` for ``store``/``key``, checking that the needed arrays exist."""
    group = vstore.trajectory_group(vstore.open_store(store, mode="r"), key)
    attrs = dict(group.attrs)
    need = [r.array_path for r in regimes] + (["flow_px", "flow_mask"] if need_flow else [])
    for path in need:
        if not vstore.is_array_complete(group, path):
            hint = "vo-data augment" if path.startswith("images/") else "vo-data convert"
            raise UserError(f"{store}: trajectory {key} has no {path}; expected it (run `{hint}`)")
    n = int(group[regimes[0].array_path].shape[0])
    return TrajRef(store=store, key=key, n_frames=n, rate_hz=float(attrs["rate_hz"]),
                   width=int(attrs["width"]), height=int(attrs["height"]),
                   K=tuple(tuple(float(v) for v in row) for row in attrs["K"]), offset=offset)
