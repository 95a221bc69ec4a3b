"""The raw TartanAirV2 layout on disk: discovery, and the PNG/npz/pose codecs (read and write).

One trajectory folder (``ROOT/<Env>/Data_easy/P000``) holds, for a camera such as ``lcam_front``::

    image_lcam_front/000000_lcam_front.png            RGB, 8-bit
    depth_lcam_front/000000_lcam_front_depth.png      float32 depth packed in 4 uint8 channels
    flow_lcam_front/000000_000001_flow.png            forward flow i -> i+1 (uint16 x3), or
    flow_lcam_front/000000_000001_lcam_front_flow.png (same, other name), or
    flow_lcam_front/000000_000001_lcam_front_flow.npz (newer toolkit output)
    pose_lcam_front.txt                               ``tx ty tz qx qy qz qw`` per frame

Encodings (every writer here is the exact inverse of its reader, through OpenCV's channel order):

- depth PNG: a (H,W,4) uint8 PNG whose 4 bytes per pixel are the little-endian float32 z-depth in
  metres, read with ``cv2.IMREAD_UNCHANGED`` and viewed as ``<f4``.
- flow PNG: a (H,W,3) uint16 PNG as read by ``cv2.imread(..., IMREAD_UNCHANGED)``;
  ``flow_px = (png[..., 0:2] - 32768) / 64`` (channel 0 = u along columns, 1 = v along rows) and
  ``flow_mask = png[..., 2]`` with codes 0 valid, 1 cross-occluded, 10 occluded, 100 out of view,
  200 over threshold. Encoding: ``round(flow * 64 + 32768)`` clipped to 0..65535.
- flow npz: ``flow_fwd`` (1,2,H,W) float32 and bool ``fov_mask_fwd`` / ``covisible_mask_fwd``
  (their exact shapes are unverified against a real download, so any shape with H*W elements is
  accepted). Masks map to codes: outside the field of view -> 100, in view but not covisible -> 10.
- pose file: camera-to-world poses of the NED body (x forward, y right, z down) in an NED world,
  scalar-last quaternions. Converting to OpenCV camera axes is :func:`vo_data.geometry.ned_body_to_opencv`.

Every reader validates what it decodes and raises :class:`UserError` naming the file and the
problem. The PNG codecs go through ``cv2.imdecode``/``cv2.imencode`` on bytes (not imread/imwrite)
so a failed decode or write is never silent.
"""

from __future__ import annotations

import math
import re
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vo_data.errors import UserError
from vo_data.geometry import FlowMask, pose_from_xyz_quat, xyz_quat_from_pose

DEFAULT_CAMERA = "lcam_front"
FLOW_OFFSET = 32768.0
FLOW_SCALE = 64.0
QUAT_NORM_TOL = 1e-3
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"IEND\xaeB`\x82"
PNG_COMPRESSION = 3


# ----------------------------------------------------------------------------- file names
def image_dir(camera: str = DEFAULT_CAMERA) -> str:
    """Folder name of a camera's RGB frames, e.g. ``image_lcam_front``."""
    return f"image_{camera}"


def depth_dir(camera: str = DEFAULT_CAMERA) -> str:
    """Folder name of a camera's depth frames, e.g. ``depth_lcam_front``."""
    return f"depth_{camera}"


def flow_dir(camera: str = DEFAULT_CAMERA) -> str:
    """Folder name of a camera's forward flow, e.g. ``flow_lcam_front``."""
    return f"flow_{camera}"


def pose_file(camera: str = DEFAULT_CAMERA) -> str:
    """File name of a camera's pose list, e.g. ``pose_lcam_front.txt``."""
    return f"pose_{camera}.txt"


def rgb_name(index: int, camera: str = DEFAULT_CAMERA) -> str:
    """``000000_lcam_front.png`` for frame ``index``."""
    return f"{index:06d}_{camera}.png"


def depth_name(index: int, camera: str = DEFAULT_CAMERA) -> str:
    """``000000_lcam_front_depth.png`` for frame ``index``."""
    return f"{index:06d}_{camera}_depth.png"


def flow_name(index: int, camera: str = DEFAULT_CAMERA, style: str = "png") -> str:
    """Flow file name from frame ``index`` to ``index + 1``.

    Styles: ``"png"`` -> ``000000_000001_flow.png`` (official loader's name), ``"png_camera"`` ->
    ``000000_000001_lcam_front_flow.png``, ``"npz"`` -> ``000000_000001_lcam_front_flow.npz``.
    """
    pair = f"{index:06d}_{index + 1:06d}"
    if style == "png":
        return f"{pair}_flow.png"
    if style == "png_camera":
        return f"{pair}_{camera}_flow.png"
    if style == "npz":
        return f"{pair}_{camera}_flow.npz"
    raise ValueError(f"unknown flow file style {style!r}; expected png, png_camera or npz")


# ----------------------------------------------------------------------------- trajectories
@dataclass(frozen=True)
class RawTrajectory:
    """One raw trajectory folder of one camera.

    Attributes:
        env: environment folder name, e.g. ``AbandonedFactory``.
        difficulty: ``Data_easy`` / ``Data_hard`` (the parent folder's name).
        name: trajectory folder name, e.g. ``P000``.
        path: the trajectory folder.
        camera: camera id, ``lcam_front`` by default (the only one with flow).
    """

    env: str
    difficulty: str
    name: str
    path: Path
    camera: str = DEFAULT_CAMERA

    @property
    def key(self) -> str:
        """``env/difficulty/name``: the trajectory's group path in a store."""
        return f"{self.env}/{self.difficulty}/{self.name}"

    def _frames(self, folder: str, pattern: re.Pattern[str], what: str) -> list[Path]:
        d = self.path / folder
        if not d.is_dir():
            raise UserError(f"{d}: missing {what} folder; expected {folder}/ inside trajectory {self.path}")
        found: dict[int, Path] = {}
        for p in d.iterdir():
            m = pattern.fullmatch(p.name)
            if m:
                found[int(m.group(1))] = p
        return _contiguous(found, d, what)

    def rgb_paths(self) -> list[Path]:
        """RGB PNGs of frames 0..T-1, in order."""
        pat = re.compile(rf"(\d{{6}})_{re.escape(self.camera)}\.png")
        return self._frames(image_dir(self.camera), pat, "RGB image")

    def depth_paths(self) -> list[Path]:
        """Depth PNGs of frames 0..T-1, in order."""
        pat = re.compile(rf"(\d{{6}})_{re.escape(self.camera)}_depth\.png")
        return self._frames(depth_dir(self.camera), pat, "depth")

    def flow_paths(self) -> list[Path]:
        """Forward-flow files of the pairs (0,1)..(T-2,T-1), in order (png or npz, either name)."""
        d = self.path / flow_dir(self.camera)
        if not d.is_dir():
            raise UserError(f"{d}: missing flow folder; expected {flow_dir(self.camera)}/ "
                            f"inside trajectory {self.path}")
        pat = re.compile(rf"(\d{{6}})_(\d{{6}})(?:_{re.escape(self.camera)})?_flow\.(png|npz)")
        found: dict[int, Path] = {}
        for p in sorted(d.iterdir()):
            m = pat.fullmatch(p.name)
            if not m:
                continue
            i, j = int(m.group(1)), int(m.group(2))
            if j != i + 1:
                raise UserError(f"{p}: flow file pairs frames {i} and {j}; expected consecutive frames")
            if i in found:
                raise UserError(f"{p}: a second flow file for frame {i} (also {found[i].name}); "
                                "expected exactly one per frame pair")
            found[i] = p
        return _contiguous(found, d, "flow")

    def pose_path(self) -> Path:
        """The trajectory's pose file (checked to exist)."""
        p = self.path / pose_file(self.camera)
        if not p.is_file():
            raise UserError(f"{p}: missing pose file; expected {pose_file(self.camera)} inside "
                            f"trajectory {self.path}")
        return p

    def frame_count(self) -> int:
        """Number of frames T (the number of RGB images)."""
        return len(self.rgb_paths())

    def image_size(self) -> tuple[int, int]:
        """(H, W) of frame 0's RGB image, read from its PNG header."""
        paths = self.rgb_paths()
        if not paths:
            raise UserError(f"{self.path / image_dir(self.camera)}: no RGB images; expected "
                            f"{rgb_name(0, self.camera)} ...")
        return png_size(paths[0])

    def validate(self) -> int:
        """Check that every modality is present with consistent counts; returns T.

        Raises UserError for a missing folder or pose file, no frames, a depth count that is not
        T, or a flow count that is not T-1. Pixel contents are checked by the readers.
        """
        missing = [f for f in (image_dir(self.camera), depth_dir(self.camera), flow_dir(self.camera))
                   if not (self.path / f).is_dir()]
        if not (self.path / pose_file(self.camera)).is_file():
            missing.append(pose_file(self.camera))
        if missing:
            raise UserError(f"{self.path}: missing {', '.join(missing)}; expected "
                            f"{image_dir(self.camera)}/, {depth_dir(self.camera)}/, "
                            f"{flow_dir(self.camera)}/ and {pose_file(self.camera)}")
        t = self.frame_count()
        if t == 0:
            raise UserError(f"{self.path / image_dir(self.camera)}: no RGB images; expected "
                            f"{rgb_name(0, self.camera)} ...")
        nd = len(self.depth_paths())
        if nd != t:
            raise UserError(f"{self.path / depth_dir(self.camera)}: {nd} depth files for {t} frames; "
                            f"expected {t}")
        nf = len(self.flow_paths())
        if nf != t - 1:
            raise UserError(f"{self.path / flow_dir(self.camera)}: {nf} flow files for {t} frames; "
                            f"expected {t - 1} (one per consecutive pair)")
        return t


def _contiguous(found: dict[int, Path], folder: Path, what: str) -> list[Path]:
    if not found:
        return []
    idx = sorted(found)
    if idx[0] != 0 or idx[-1] != len(idx) - 1:
        have = set(idx)
        gap = next(i for i in range(idx[-1] + 1) if i not in have)
        raise UserError(f"{folder}: {what} frame {gap:06d} is missing (found {len(idx)} files up to "
                        f"{idx[-1]:06d}); expected frames numbered 000000 onwards without gaps")
    return [found[i] for i in idx]


def _is_trajectory(p: Path, camera: str) -> bool:
    return (p / image_dir(camera)).is_dir() or (p / pose_file(camera)).is_file()


def _subdirs(p: Path) -> list[Path]:
    return sorted(c for c in p.iterdir() if c.is_dir() and not c.name.startswith("."))


def _trajectories_in_difficulty(d: Path, env: str, camera: str) -> list[RawTrajectory]:
    return [RawTrajectory(env, d.name, t.name, t, camera) for t in _subdirs(d) if _is_trajectory(t, camera)]


def _trajectories_in_env(e: Path, camera: str) -> list[RawTrajectory]:
    out: list[RawTrajectory] = []
    for d in _subdirs(e):
        if d.name.startswith("Data_"):
            out += _trajectories_in_difficulty(d, e.name, camera)
    return out


def discover_trajectories(root: Path, camera: str = DEFAULT_CAMERA,
                          validate: bool = True) -> list[RawTrajectory]:
    """Every raw trajectory under ``root``, sorted by key.

    ``root`` may be a root of environment folders, one environment (holding ``Data_*`` folders),
    one ``Data_*`` folder, or one trajectory folder (holding ``image_<camera>/`` or
    ``pose_<camera>.txt``). A trajectory given directly takes its difficulty and environment from
    its parent and grandparent folder names (``Data_unknown`` / ``unknown`` when those do not look
    like a TartanAir layout).

    Raises:
        UserError: ``root`` does not exist, holds no trajectory, or (with ``validate``) a
            trajectory lacks a modality folder or has inconsistent file counts.
    """
    root = Path(root)
    if not root.exists():
        raise UserError(f"{root}: raw root not found; expected a folder of TartanAirV2 trajectories")
    if not root.is_dir():
        raise UserError(f"{root}: not a folder; expected a folder of TartanAirV2 trajectories")
    if _is_trajectory(root, camera):
        parent = root.resolve().parent
        if parent.name.startswith("Data_"):
            trajs = [RawTrajectory(parent.parent.name or "unknown", parent.name, root.name, root, camera)]
        else:
            trajs = [RawTrajectory(parent.name or "unknown", "Data_unknown", root.name, root, camera)]
    elif root.name.startswith("Data_"):
        trajs = _trajectories_in_difficulty(root, root.resolve().parent.name or "unknown", camera)
    elif any(d.name.startswith("Data_") for d in _subdirs(root)):
        trajs = _trajectories_in_env(root, camera)
    else:
        trajs = []
        for e in _subdirs(root):
            trajs += _trajectories_in_env(e, camera)
    if not trajs:
        raise UserError(f"{root}: no TartanAirV2 trajectories found; expected <Env>/Data_easy/P000/ "
                        f"folders holding {image_dir(camera)}/, {depth_dir(camera)}/, "
                        f"{flow_dir(camera)}/ and {pose_file(camera)}")
    trajs.sort(key=lambda t: t.key)
    if validate:
        for t in trajs:
            t.validate()
    return trajs


# ----------------------------------------------------------------------------- PNG codec
def _read_bytes(path: Path) -> bytes:
    path = Path(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise UserError(f"{path}: file not found") from None
    except OSError as e:
        raise UserError(f"{path}: cannot read ({e.strerror})") from None


def _check_png_bytes(data: bytes, path: Path) -> None:
    if not data.startswith(PNG_SIGNATURE):
        raise UserError(f"{path}: not a PNG file (bad signature); expected a PNG image")
    if len(data) < 45 or PNG_IEND not in data[-16:]:
        raise UserError(f"{path}: truncated PNG (no IEND chunk at the end); expected a complete PNG")
    _check_png_crc(data, path)


def _check_png_crc(data: bytes, path: Path) -> None:
    """Every chunk's CRC-32 matches (a few % of a decode). libpng prints its own stderr line
    before OpenCV gives up on a corrupt file; checking first turns bit rot into one clear error."""
    view = memoryview(data)
    i, n = 8, len(data)
    while i + 12 <= n:
        end = i + 8 + int.from_bytes(view[i:i + 4], "big")
        if end + 4 > n:
            raise UserError(f"{path}: truncated PNG (chunk at byte {i} runs past the end); expected a "
                            "complete PNG")
        if zlib.crc32(view[i + 4:end]) != int.from_bytes(view[end:end + 4], "big"):
            kind = bytes(view[i + 4:i + 8]).decode("ascii", "replace")
            kind = kind if kind.isalpha() else "unnamed"
            raise UserError(f"{path}: corrupt PNG (CRC mismatch in its {kind} chunk at byte {i}); "
                            "expected an intact PNG")
        i = end + 4


def png_size(path: Path) -> tuple[int, int]:
    """(H, W) from a PNG's IHDR header without decoding the pixels."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(24)
    if not head.startswith(PNG_SIGNATURE) or head[12:16] != b"IHDR":
        raise UserError(f"{path}: not a PNG file (bad signature); expected a PNG image")
    return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")


def read_png_raw(path: Path) -> np.ndarray:
    """Decode a PNG exactly as stored (``cv2.IMREAD_UNCHANGED``: OpenCV channel order, any depth)."""
    path = Path(path)
    data = _read_bytes(path)
    _check_png_bytes(data, path)
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise UserError(f"{path}: corrupt PNG (OpenCV could not decode it); expected a valid PNG")
    return img


def write_png_raw(path: Path, img: np.ndarray) -> None:
    """Encode ``img`` (OpenCV channel order) as PNG and write it; raises on failure."""
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    if not ok:
        raise RuntimeError(f"{path}: OpenCV could not encode a {img.shape} {img.dtype} PNG")
    Path(path).write_bytes(buf.tobytes())


def _check_size(img: np.ndarray, path: Path, expected_hw: tuple[int, int] | None, what: str) -> None:
    if expected_hw is not None and tuple(img.shape[:2]) != tuple(expected_hw):
        h, w = img.shape[:2]
        raise UserError(f"{path}: {what} is {w}x{h} pixels; expected {expected_hw[1]}x{expected_hw[0]} "
                        "like the trajectory's other frames")


def _channels(img: np.ndarray) -> int:
    return 1 if img.ndim == 2 else img.shape[2]


def read_rgb(path: Path, expected_hw: tuple[int, int] | None = None,
             out: np.ndarray | None = None) -> np.ndarray:
    """An RGB frame: (H,W,3) uint8 in RGB order. A 4-channel PNG loses its alpha channel.

    ``out``: an (H,W,3) uint8 array to decode into (e.g. a frame of a block), returned.
    """
    img = read_png_raw(path)
    if img.dtype != np.uint8 or _channels(img) not in (3, 4):
        raise UserError(f"{path}: RGB image has {_channels(img)} channel(s) of {img.dtype}; "
                        "expected 3 channels of uint8")
    _check_size(img, Path(path), expected_hw, "RGB image")
    code = cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return cv2.cvtColor(img, code, dst=out)


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    """Write an (H,W,3) uint8 RGB frame (inverse of :func:`read_rgb`)."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be (H,W,3) uint8, got {rgb.shape} {rgb.dtype}")
    write_png_raw(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def read_depth(path: Path, expected_hw: tuple[int, int] | None = None, out: np.ndarray | None = None,
               finite: bool = False) -> np.ndarray:
    """A depth frame: (H,W) float32 z-depth in metres, from 4 uint8 channels as little-endian float32.

    Args:
        out: an (H,W) float32 array to copy the depths into (e.g. a frame of a block), returned;
            without it the result is a view of the decoded bytes (no copy).
        finite: also reject infinite depths (``+inf`` sky); NaN and negative depths are always
            rejected.
    """
    img = read_png_raw(path)
    if img.dtype != np.uint8 or _channels(img) != 4:
        raise UserError(f"{path}: depth PNG has {_channels(img)} channel(s) of {img.dtype}; expected 4 "
                        "channels of uint8 holding little-endian float32 depth")
    _check_size(img, Path(path), expected_hw, "depth image")
    # imdecode returns a fresh contiguous (H,W,4) buffer: reinterpret its bytes in place
    depth = np.ascontiguousarray(img).view("<f4").reshape(img.shape[:2]).astype(np.float32, copy=False)
    # two vectorised reductions instead of a boolean mask per check: min is NaN when any value is
    # NaN and negative when any is negative (-inf included), max is +inf when any is
    lo = depth.min()
    if not lo >= 0:
        if np.isnan(lo):
            raise UserError(f"{path}: depth holds {int(np.isnan(depth).sum())} NaN value(s); expected "
                            "finite depths in metres")
        raise UserError(f"{path}: depth holds negative values (min {float(lo):.4g}); expected "
                        "z-depths >= 0 in metres")
    if finite and depth.max() == np.inf:
        raise UserError(f"{path}: depth holds {int(np.isinf(depth).sum())} non-finite value(s); "
                        "expected finite depths in metres")
    if out is None:
        return depth
    np.copyto(out, depth)
    return out


def write_depth(path: Path, depth_m: np.ndarray) -> None:
    """Write an (H,W) float32 depth frame bit-exactly (inverse of :func:`read_depth`)."""
    depth_m = np.asarray(depth_m)
    if depth_m.ndim != 2 or depth_m.dtype != np.float32:
        raise ValueError(f"depth_m must be (H,W) float32, got {depth_m.shape} {depth_m.dtype}")
    packed = np.ascontiguousarray(depth_m.astype("<f4")).view(np.uint8).reshape(*depth_m.shape, 4)
    write_png_raw(path, packed)


def encode_flow_png(flow_px: np.ndarray, flow_mask: np.ndarray) -> np.ndarray:
    """(H,W,2) flow + (H,W) mask -> the (H,W,3) uint16 array a flow PNG stores (pure)."""
    flow_px = np.asarray(flow_px)
    flow_mask = np.asarray(flow_mask)
    if flow_px.ndim != 3 or flow_px.shape[2] != 2 or flow_mask.shape != flow_px.shape[:2]:
        raise ValueError(f"flow must be (H,W,2) with an (H,W) mask, got {flow_px.shape} and {flow_mask.shape}")
    out = np.empty(flow_px.shape[:2] + (3,), dtype=np.uint16)
    enc = np.rint(flow_px.astype(np.float64) * FLOW_SCALE + FLOW_OFFSET)
    out[..., 0:2] = np.clip(np.nan_to_num(enc, nan=FLOW_OFFSET), 0, 65535)
    out[..., 2] = flow_mask
    return out


def decode_flow_png(png: np.ndarray, out: tuple[np.ndarray, np.ndarray] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`encode_flow_png`: ((H,W,2) float32 flow_px, (H,W) uint8 flow_mask).

    ``out``: (flow, mask) arrays of those shapes to decode into, returned. ``png / 64 - 512``
    equals ``(png - 32768) / 64`` bit for bit in float32 (every step is exact for 16-bit
    integers); done as one converting copy and two in-place passes, no temporaries.
    """
    h, w = png.shape[:2]
    flow, mask = out if out is not None else (np.empty((h, w, 2), np.float32), np.empty((h, w), np.uint8))
    flow[...] = png[..., 0:2]
    np.multiply(flow, np.float32(1.0 / FLOW_SCALE), out=flow)
    np.subtract(flow, np.float32(FLOW_OFFSET / FLOW_SCALE), out=flow)
    np.minimum(png[..., 2], 255, out=mask, casting="unsafe")
    return flow, mask


def write_flow_png(path: Path, flow_px: np.ndarray, flow_mask: np.ndarray) -> None:
    """Write forward flow (H,W,2) px and its (H,W) uint8 mask codes as a uint16 flow PNG."""
    write_png_raw(path, encode_flow_png(flow_px, flow_mask))


def write_flow_npz(path: Path, flow_px: np.ndarray, flow_mask: np.ndarray) -> None:
    """Write flow in the newer npz format (masks become booleans: code 1 reads back as 10)."""
    flow = np.asarray(flow_px, dtype=np.float32).transpose(2, 0, 1)[None]
    fov = np.asarray(flow_mask) != FlowMask.OUT_OF_VIEW
    covisible = np.asarray(flow_mask) == FlowMask.VALID
    with open(path, "wb") as f:
        np.savez(f, flow_fwd=flow, fov_mask_fwd=fov[None], covisible_mask_fwd=covisible[None])


def _read_flow_npz(path: Path) -> tuple[np.ndarray, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise UserError(f"{path}: file not found") from None
    except Exception as e:  # zipfile/pickle/format errors all mean the same to the user
        raise UserError(f"{path}: not a readable npz file ({type(e).__name__}); expected the "
                        "TartanAirV2 flow npz with flow_fwd") from None
    if "flow_fwd" not in arrays:
        raise UserError(f"{path}: npz has keys {sorted(arrays)}; expected flow_fwd (1,2,H,W)")
    f = np.asarray(arrays["flow_fwd"])
    if f.ndim == 4 and f.shape[0] == 1:
        f = f[0]
    if f.ndim != 3 or f.shape[0] != 2:
        raise UserError(f"{path}: flow_fwd has shape {f.shape}; expected (1,2,H,W) with 2 flow channels")
    flow = np.ascontiguousarray(f.transpose(1, 2, 0), dtype=np.float32)
    h, w = flow.shape[:2]

    def bool_mask(key: str) -> np.ndarray:
        if key not in arrays:
            return np.ones((h, w), dtype=bool)
        m = np.asarray(arrays[key])
        if m.size != h * w:
            raise UserError(f"{path}: {key} has shape {m.shape}; expected H*W = {h}x{w} elements")
        return m.reshape(h, w).astype(bool)

    fov, covisible = bool_mask("fov_mask_fwd"), bool_mask("covisible_mask_fwd")
    mask = np.full((h, w), FlowMask.VALID, dtype=np.uint8)
    mask[~covisible] = FlowMask.OCCLUDED
    mask[~fov] = FlowMask.OUT_OF_VIEW
    return flow, mask


def read_flow(path: Path, expected_hw: tuple[int, int] | None = None,
              out: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Forward flow of one frame pair: ((H,W,2) float32 flow_px, (H,W) uint8 flow_mask codes).

    ``out``: (flow, mask) arrays of those shapes to decode into (e.g. frames of a block), returned.
    """
    path = Path(path)
    if path.suffix == ".npz":
        flow, mask = _read_flow_npz(path)
        _check_size(flow, path, expected_hw, "flow image")
        if not np.isfinite(flow).all():
            raise UserError(f"{path}: flow holds non-finite values; expected finite pixel displacements")
        if out is None:
            return flow, mask
        np.copyto(out[0], flow)
        np.copyto(out[1], mask)
        return out
    png = read_png_raw(path)
    if png.dtype != np.uint16 or _channels(png) != 3:
        raise UserError(f"{path}: flow PNG has {_channels(png)} channel(s) of {png.dtype}; expected "
                        "3 channels of uint16 (u, v, mask)")
    _check_size(png, path, expected_hw, "flow image")
    return decode_flow_png(png, out)  # finite by construction: 16-bit integers / 64


# ----------------------------------------------------------------------------- poses
def read_poses(path: Path, expected_frames: int | None = None) -> np.ndarray:
    """Camera-to-world poses of the NED body: (N,4,4) float64 ``T_world_body``.

    Each non-blank line is ``tx ty tz qx qy qz qw`` (whitespace or comma separated). Quaternions
    must be within 1e-3 of unit norm; they are normalised before use.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise UserError(f"{path}: pose file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: cannot read the pose file as text ({type(e).__name__}); expected "
                        "lines 'tx ty tz qx qy qz qw'") from None
    rows = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.replace(",", " ").split()
        if not fields:
            continue
        if len(fields) != 7:
            raise UserError(f"{path}:{lineno}: pose row has {len(fields)} column(s); expected 7 "
                            "(tx ty tz qx qy qz qw)")
        try:
            vals = [float(x) for x in fields]
        except ValueError:
            raise UserError(f"{path}:{lineno}: pose row holds a non-number; expected 7 numbers "
                            "(tx ty tz qx qy qz qw)") from None
        if not all(math.isfinite(v) for v in vals):
            raise UserError(f"{path}:{lineno}: pose row holds NaN or infinity; expected finite numbers")
        qn = math.sqrt(sum(v * v for v in vals[3:]))
        if abs(1.0 - qn) > QUAT_NORM_TOL:
            raise UserError(f"{path}:{lineno}: quaternion norm is {qn:.6g}; expected a unit quaternion "
                            f"(|1 - norm| <= {QUAT_NORM_TOL:g})")
        rows.append(vals)
    if not rows:
        raise UserError(f"{path}: pose file is empty; expected one line 'tx ty tz qx qy qz qw' per frame")
    if expected_frames is not None and len(rows) != expected_frames:
        raise UserError(f"{path}: {len(rows)} pose rows for {expected_frames} frames; expected one "
                        "row per frame")
    a = np.array(rows, dtype=np.float64)
    q = a[:, 3:] / np.linalg.norm(a[:, 3:], axis=1, keepdims=True)
    return pose_from_xyz_quat(a[:, :3], q)


def format_pose_rows(T_world_body: np.ndarray) -> str:
    """Pose-file text of (N,4,4) poses: ``tx ty tz qx qy qz qw`` lines, shortest exact float repr."""
    T = np.asarray(T_world_body, dtype=np.float64).reshape(-1, 4, 4)
    xyz, q = xyz_quat_from_pose(T)
    q = q.reshape(-1, 4)
    lines = [" ".join(repr(float(v)) for v in (*p, *qq)) for p, qq in zip(xyz.reshape(-1, 3), q)]
    return "\n".join(lines) + "\n"


def write_poses(path: Path, T_world_body: np.ndarray) -> None:
    """Write (N,4,4) NED-body camera-to-world poses (inverse of :func:`read_poses` to ~1e-15)."""
    Path(path).write_text(format_pose_rows(T_world_body))
