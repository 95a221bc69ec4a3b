"""Track-overlay video: every frontend update drawn on its frame (OpenCV ``VideoWriter``).

Per update: the grey frame (upscaled by a whole factor to at least ``min_height`` px, nearest
neighbour, so pixels stay pixels), the FAST extraction grid, the tracks kept (green, with a tail of
their last positions), the new detections (yellow), the points RANSAC rejected (red crosses), and a
text strip: frame, time, regime, the parameters applied, feature counts, EPE, and the modelled
runtime against the budget (red when over it). One video frame per update at the sequence's frame
rate, so it plays in real time.

Containers and codecs the ``opencv-python-headless`` wheel writes and reads back here
(:data:`CODECS`): ``.mp4`` MPEG-4 Part 2 (``mp4v``; the wheel has no H.264 encoder), ``.avi``
Motion JPEG, ``.mkv`` / ``.webm`` VP8. The file is written under a temporary name and renamed
when closed (:mod:`vo_data.atomic`).
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vo_data import atomic
from vo_data.errors import UserError

#: Suffix -> FOURCC of the codec written (each checked to round-trip through cv2.VideoCapture).
CODECS = {".mp4": "mp4v", ".avi": "MJPG", ".mkv": "VP80", ".webm": "VP80"}
KEPT_BGR = (60, 200, 60)
TAIL_BGR = (40, 140, 40)
NEW_BGR = (0, 220, 255)
REJECTED_BGR = (40, 40, 255)
GRID_BGR = (110, 110, 110)
TEXT_BGR = (235, 235, 235)
OVER_BGR = (60, 60, 255)
LINE_PX = 18
STRIP_LINES = 4
_SHIFT = 4  # sub-pixel drawing: coordinates in 1/16 px


def fourcc_for(path: str | Path) -> str:
    """The FOURCC :class:`TrackVideo` writes for ``path``'s suffix.

    Raises:
        UserError: a suffix without a codec here.
    """
    suffix = Path(path).suffix.lower()
    if suffix not in CODECS:
        raise UserError(f"{path}: video suffix {suffix or '(none)'!r}; expected one of {sorted(CODECS)} "
                        "(mp4 = MPEG-4 Part 2, avi = Motion JPEG, mkv/webm = VP8)")
    return CODECS[suffix]


def _fmt(v: Any, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


class TrackVideo:
    """Writes one video frame per frontend update; use as a context manager.

    Args:
        path: output file (``.mp4``, ``.avi``, ``.mkv``, ``.webm``).
        width, height: size of the tracked frames, px.
        fps: frames per second (the sequence's rate: real time).
        grid: (grid_x, grid_y) of the FAST extraction grid.
        budget_ms: runtime budget on the runtime model's platform (None: not shown).
        title: shown on the first text line (trajectory, method).
        tail: positions kept per track for its tail.
        min_height, min_width: the frame is upscaled by the smallest whole factor reaching both.
    """

    def __init__(self, path: str | Path, width: int, height: int, fps: float, grid: tuple[int, int],
                 budget_ms: float | None = None, title: str = "", tail: int = 10,
                 min_height: int = 480, min_width: int = 640) -> None:
        fourcc = fourcc_for(path)
        if not fps > 0:
            raise UserError(f"{path}: frame rate {fps!r}; expected a positive rate (the store's rate_hz)")
        self.path = Path(path)
        self.scale = max(1, -(-int(min_height) // int(height)), -(-int(min_width) // int(width)))
        self.image_wh = (int(width) * self.scale, int(height) * self.scale)
        w = self.image_wh[0] + self.image_wh[0] % 2  # even sizes: what the encoders want
        h = self.image_wh[1] + STRIP_LINES * LINE_PX + 8
        self.size = (w, h + h % 2)
        self.fps, self.grid, self.budget_ms, self.title, self.tail = float(fps), grid, budget_ms, title, int(tail)
        self.frames_written = 0
        self._history: dict[int, list[tuple[float, float]]] = {}
        self._stack = contextlib.ExitStack()
        tmp = self._stack.enter_context(atomic.atomic_path(self.path))
        self._writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*fourcc), self.fps, self.size)
        if not self._writer.isOpened():
            self._stack.close()
            raise UserError(f"{path}: OpenCV cannot write {fourcc} video here; expected one of "
                            f"{sorted(CODECS)}")

    # -- drawing -------------------------------------------------------------------------------
    def _pt(self, xy) -> tuple[int, int]:
        s = self.scale
        return (int(round((xy[0] * s + (s - 1) / 2) * (1 << _SHIFT))),
                int(round((xy[1] * s + (s - 1) / 2) * (1 << _SHIFT))))

    def _draw_grid(self, img: np.ndarray) -> None:
        w, h = self.image_wh
        gx, gy = self.grid
        sx, sy = (w // self.scale) / gx, (h // self.scale) / gy  # fast_grid's cell size
        for i in range(1, gx):
            x = int(round(i * sx * self.scale))
            cv2.line(img, (x, 0), (x, h - 1), GRID_BGR, 1)
        for j in range(1, gy):
            y = int(round(j * sy * self.scale))
            cv2.line(img, (0, y), (w - 1, y), GRID_BGR, 1)

    def render(self, gray: np.ndarray, update: Any, record: dict[str, Any], regime: str = "",
               stamp_s: float | None = None) -> np.ndarray:
        """The (H', W', 3) uint8 BGR video frame of one update (also advances the track tails).

        Args:
            gray: (H, W) uint8 frame the update processed.
            update: the frontend's ``UpdateResult``.
            record: its :func:`vo_rl.scoring.record.frame_record`.
            regime: the regime the frame came from.
            stamp_s: its time stamp (None: not shown).
        """
        w, h = self.size
        out = np.zeros((h, w, 3), np.uint8)
        big = cv2.resize(gray, self.image_wh, interpolation=cv2.INTER_NEAREST)
        out[:self.image_wh[1], :self.image_wh[0]] = cv2.cvtColor(big, cv2.COLOR_GRAY2BGR)
        img = out[:self.image_wh[1], :self.image_wh[0]]
        self._draw_grid(img)
        ids = np.asarray(update.ids).reshape(-1)
        pts = np.asarray(update.pts, np.float64).reshape(-1, 2)
        ages = np.asarray(update.ages).reshape(-1)
        live = set(ids.tolist())
        self._history = {i: p for i, p in self._history.items() if i in live}
        r = max(3, self.scale // 2 + 2) << _SHIFT
        n_new = 0
        for tid, p, age in zip(ids.tolist(), pts, ages.tolist()):
            hist = self._history.setdefault(tid, [])
            hist.append((float(p[0]), float(p[1])))
            del hist[:-self.tail]
            if age <= 1:  # detected on this or the previous frame
                n_new += 1
                cv2.circle(img, self._pt(p), r, NEW_BGR, 1, cv2.LINE_AA, _SHIFT)
                continue
            if len(hist) > 1:
                poly = np.array([self._pt(q) for q in hist], np.int32).reshape(-1, 1, 2)
                cv2.polylines(img, [poly], False, TAIL_BGR, 1, cv2.LINE_AA, _SHIFT)
            cv2.circle(img, self._pt(p), r, KEPT_BGR, -1, cv2.LINE_AA, _SHIFT)
        rejected = np.asarray(getattr(update, "rejected_pts", np.zeros((0, 2))), np.float64).reshape(-1, 2)
        for p in rejected:
            cv2.drawMarker(img, tuple(int(round(c * self.scale + (self.scale - 1) / 2)) for c in p),
                           REJECTED_BGR, cv2.MARKER_TILTED_CROSS, 2 * max(3, self.scale // 2 + 2), 1, cv2.LINE_AA)

        t = "" if stamp_s is None else f"  t = {stamp_s:.3f} s"
        over = bool(record.get("over_budget"))
        lost = getattr(update, "n_lost_klt", None)
        lines = [
            [(f"frame {record.get('frame')}{t}  regime {regime or '-'}  {self.title}", TEXT_BGR)],
            [(f"FAST threshold {record.get('fast_threshold')}  KLT patch {record.get('patch_size')} px  "
              f"RANSAC {_fmt(record.get('ransac_px'), 'g')} px", TEXT_BGR)],
            [(f"features {record.get('n_features')}:  ", TEXT_BGR), (f"kept {len(ids) - n_new}", KEPT_BGR),
             ("  ", TEXT_BGR), (f"new {n_new}", NEW_BGR), ("  ", TEXT_BGR),
             (f"RANSAC-rejected {len(rejected)}", REJECTED_BGR), (f"  KLT-lost {_fmt(lost, 'd')}", TEXT_BGR)],
            [(f"EPE mean {_fmt(record.get('epe_px_mean'))} px   runtime (model) "
              f"{_fmt(record.get('runtime_model_ms'))} ms / budget {_fmt(self.budget_ms)} ms"
              + ("  OVER BUDGET" if over else ""), OVER_BGR if over else TEXT_BGR)],
        ]
        y = self.image_wh[1] + LINE_PX
        for segments in lines:
            x = 6
            for text, colour in segments:
                cv2.putText(out, text, (x, y - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
                x += cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0]
            y += LINE_PX
        return out

    def add(self, gray: np.ndarray, update: Any, record: dict[str, Any], regime: str = "",
            stamp_s: float | None = None) -> None:
        """Draw one update (see :meth:`render`) and append it to the video."""
        self._writer.write(self.render(gray, update, record, regime, stamp_s))
        self.frames_written += 1

    def close(self) -> Path:
        """Finish the file and move it to ``path``."""
        self._writer.release()
        self._stack.close()
        return self.path

    def abort(self) -> None:
        """Drop the unfinished file."""
        self._writer.release()
        self._stack.__exit__(RuntimeError, RuntimeError("aborted"), None)

    def __enter__(self) -> "TrackVideo":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class TrajectoryVideos:
    """One :class:`TrackVideo` per trajectory of a played split (``folder/<env>_<diff>_<traj>.mp4``),
    fed by :func:`vo_rl.rl.rollout.play`'s ``on_update``; use as a context manager.

    Args:
        folder: output folder (created).
        grid: (grid_x, grid_y) of the FAST grid.
        budget_ms: runtime budget on the model's platform.
        title: method label shown on every frame.
        suffix: container (:data:`CODECS`).
    """

    def __init__(self, folder: str | Path, grid: tuple[int, int], budget_ms: float | None, title: str,
                 suffix: str = ".mp4") -> None:
        fourcc_for(f"x{suffix}")
        self.folder, self.grid, self.budget_ms, self.title, self.suffix = Path(folder), grid, budget_ms, title, suffix
        self.paths: list[Path] = []
        self._key: str | None = None
        self._video: TrackVideo | None = None

    def __call__(self, frame: Any, update: Any, record: dict[str, Any]) -> None:
        ref = frame.ref
        if ref.key != self._key:
            if self._video is not None:
                self.paths.append(self._video.close())
            self._key = ref.key
            self._video = TrackVideo(self.folder / f"{ref.key.replace('/', '_')}{self.suffix}", ref.width,
                                     ref.height, ref.rate_hz, self.grid, self.budget_ms,
                                     title=f"{self.title} {ref.key}")
        self._video.add(frame.gray, update, record, record.get("regime", frame.regime.value))

    def __enter__(self) -> "TrajectoryVideos":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._video is None:
            return
        if exc_type is None:
            self.paths.append(self._video.close())
        else:
            self._video.abort()
        self._video = None
