"""Contact sheet of a trajectory (`vo-data preview`): one PNG, one row per chosen frame.

Columns, for whatever the trajectory holds: RGB; depth (one colour map for the sheet, metre scale
below); forward flow to the next frame (the HSV colour wheel: hue = direction, brightness =
magnitude up to the sheet's scale, wheel legend below); flow mask codes (legend below); ``valid``
(re-rendered stores: holes filled by the renderer in red); each regime stream ``images/<regime>``.
Each row is labelled with frame index, time stamp and whether the frame is a source frame or a
re-rendered one (from ``source_index``).

The colour cores (:func:`flow_to_rgb`, :func:`flow_wheel`, :func:`mask_to_rgb`) are pure numpy
/ OpenCV; :func:`preview` reads only the chosen frames and draws with matplotlib's Agg canvas on a
layout computed here in pixels, so every panel's place in the PNG is known (:class:`Sheet`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vo_data import store
from vo_data.atomic import atomic_path
from vo_data.errors import UserError
from vo_data.geometry import FlowMask
from vo_data.regimes import IMAGES_GROUP, Regime

#: Mask code -> (RGB colour, label).
MASK_STYLE = {
    FlowMask.VALID: ((40, 40, 40), "valid"),
    FlowMask.CROSS_OCCLUDED: ((230, 159, 0), "cross-occluded"),
    FlowMask.OCCLUDED: ((213, 94, 0), "occluded"),
    FlowMask.OUT_OF_VIEW: ((86, 180, 233), "out of view"),
    FlowMask.OVER_THRESHOLD: ((204, 121, 167), "over threshold"),
}
UNKNOWN_CODE_RGB = (255, 0, 255)
HOLE_RGB = (255, 0, 0)
DEFAULT_FRAMES = 4
DPI = 100
# layout, in pixels
LEFT_PX, TOP_PX, GAP_PX, LEGEND_PX = 190, 56, 6, 150


def flow_to_rgb(flow_px: np.ndarray, max_px: float) -> np.ndarray:
    """Colour (H,W,2) float flow (u right, v down, pixels) on the HSV wheel.

    Hue = direction (OpenCV's convention: 0 = +u, a quarter turn = +v, i.e. image down),
    saturation 1, value = |flow| / ``max_px`` clipped to 1. Returns (H,W,3) uint8 RGB.
    """
    import cv2

    u = np.ascontiguousarray(flow_px[..., 0], dtype=np.float32)
    v = np.ascontiguousarray(flow_px[..., 1], dtype=np.float32)
    mag, ang = cv2.cartToPolar(u, v, angleInDegrees=True)
    hsv = np.empty(flow_px.shape[:2] + (3,), np.float32)  # float HSV: hue in degrees, no 2-degree steps
    hsv[..., 0] = ang
    hsv[..., 1] = 1.0
    hsv[..., 2] = np.clip(mag / max(float(max_px), 1e-12), 0.0, 1.0)
    return np.round(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * 255).astype(np.uint8)


def flow_wheel(size: int, max_px: float) -> np.ndarray:
    """The legend of :func:`flow_to_rgb`: (size,size,3) uint8, the flow of each pixel being its
    offset from the centre scaled so the rim is ``max_px``; white outside the disk."""
    r = (size - 1) / 2.0
    y, x = np.mgrid[:size, :size].astype(np.float32)
    flow = np.stack([(x - r) / r * max_px, (y - r) / r * max_px], axis=-1)
    rgb = flow_to_rgb(flow, max_px)
    rgb[np.hypot(x - r, y - r) > r] = 255
    return rgb


def mask_to_rgb(mask: np.ndarray) -> np.ndarray:
    """Colour (H,W) uint8 flow mask codes by :data:`MASK_STYLE` (magenta: a code not in it)."""
    lut = np.tile(np.array(UNKNOWN_CODE_RGB, np.uint8), (256, 1))
    for code, (rgb, _) in MASK_STYLE.items():
        lut[int(code)] = rgb
    return lut[mask]


def parse_frames(spec: str | None, t: int, where: str) -> list[int]:
    """Frame indices from ``0,10,-1`` (negative counts from the end); default: evenly spaced."""
    if spec is None or not spec.strip():
        return sorted({int(round(x)) for x in np.linspace(0, t - 1, min(DEFAULT_FRAMES, t))})
    out = []
    for part in spec.split(","):
        try:
            i = int(part)
        except ValueError:
            raise UserError(f"--frames {spec!r}: {part!r} is not an integer; expected indices like 0,10,20") from None
        if not -t <= i < t:
            raise UserError(f"--frames {spec!r}: frame {i} is outside {where}, which has T = {t} frames; "
                            f"expected 0 .. {t - 1} (or -1 .. -{t})")
        out.append(i % t)
    return list(dict.fromkeys(out))


def frame_label(i: int, stamp_s: float, source_index: float | None) -> str:
    """``frame 12\\nt = 1.200 s\\nsource frame 3`` (or re-rendered between two source frames)."""
    if source_index is None:
        kind = "source frame"
    elif abs(source_index - round(source_index)) < 1e-9:
        kind = f"source frame {int(round(source_index))}"
    else:
        kind = f"re-rendered at source\n{source_index:.3f} ({int(np.floor(source_index))}..{int(np.ceil(source_index))})"
    return f"frame {i}\nt = {stamp_s:.3f} s\n{kind}"


@dataclass
class Sheet:
    """What :func:`preview` drew: the PNG, its size, and each panel's pixel box.

    ``boxes[(row, column)] = (x0, y0, x1, y1)`` in PNG pixels (x right, y down, end exclusive);
    ``columns`` are the column titles in order; ``frames`` the frame of each row.
    """

    path: Path
    width: int
    height: int
    frames: list[int]
    columns: list[str]
    boxes: dict[tuple[int, str], tuple[int, int, int, int]] = field(default_factory=dict)
    depth_range_m: tuple[float, float] = (0.0, 1.0)
    flow_max_px: float = 1.0


def _columns(group) -> list[tuple[str, str]]:
    """(title, array) of the columns the trajectory has data for."""
    have = {n for n, _ in store.arrays(group)}
    cols = [(t, a) for t, a in (("RGB", "rgb"), ("depth [m]", "depth_m"), ("flow t -> t+1", "flow_px"),
                                ("flow mask", "flow_mask"), ("valid (holes red)", "valid")) if a in have]
    order = {r.array_path: i for i, r in enumerate(Regime)}  # nominal, blur, blur_noise, then others
    streams = sorted((n for n in have if n.startswith(IMAGES_GROUP + "/")), key=lambda n: (order.get(n, len(order)), n))
    cols += [(n.split("/", 1)[1], n) for n in streams]
    return cols


def _robust_range(values: list[np.ndarray], lo_pct: float, hi_pct: float) -> tuple[float, float]:
    finite = np.concatenate([v[np.isfinite(v)].ravel() for v in values]) if values else np.zeros(0)
    if finite.size == 0:
        return 0.0, 1.0
    lo, hi = np.percentile(finite, [lo_pct, hi_pct])
    return float(lo), float(hi if hi > lo else lo + 1e-6)


def preview(url: str, key: str | None, out: str | Path, frames: str | None = None,
            panel_px: int = 240) -> Sheet:
    """Draw the contact sheet of trajectory ``key`` (default: the first complete one) to ``out``.

    Raises:
        UserError: not a store, no such (complete) trajectory, bad frame indices, bad ``out``.
    """
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    group, key, out = _checked_inputs(url, key, out, panel_px)
    where = f"{url}/{key}"

    t = int(group["stamp_s"].shape[0])
    rows = parse_frames(frames, t, where)
    cols = [(title, a) for title, a in _columns(group) if store.is_array_complete(group, a)]
    if not cols:
        raise UserError(f"{where}: no image arrays; expected rgb, depth_m, flow or images/<regime>")
    h_img, w_img = int(group.attrs["height"]), int(group.attrs["width"])
    stamps = np.asarray(store.read_frames(group["stamp_s"]), np.float64)
    src_idx = np.asarray(store.read_frames(group["source_index"]), np.float64) if "source_index" in group else None

    data: dict[tuple[int, str], np.ndarray] = {}
    for r, i in enumerate(rows):
        for _, a in cols:
            arr = group[a]
            if i < arr.shape[0]:
                data[(r, a)] = store.read_frames(arr, i, i + 1)[0]
    depth_lo, depth_hi = _robust_range([v for (_, a), v in data.items() if a == "depth_m"], 1, 99)
    mags = [np.hypot(*np.moveaxis(v, -1, 0))[data[(r, "flow_mask")] == FlowMask.VALID]
            if (r, "flow_mask") in data else np.hypot(*np.moveaxis(v, -1, 0))
            for (r, a), v in data.items() if a == "flow_px"]
    flow_max = max(_robust_range(mags, 0, 99)[1], 1e-3) if mags else 1.0

    pw = int(panel_px)
    ph = max(1, int(round(pw * h_img / w_img)))
    width = LEFT_PX + len(cols) * (pw + GAP_PX)
    height = TOP_PX + len(rows) * (ph + GAP_PX) + LEGEND_PX
    fig = Figure(figsize=(width / DPI, height / DPI), dpi=DPI, facecolor="white")
    FigureCanvasAgg(fig)

    def axes_at(x0: float, y0: float, w: float, h: float):
        return fig.add_axes((x0 / width, 1 - (y0 + h) / height, w / width, h / height))

    depth_cmap = colormaps["turbo"]
    depth_norm = Normalize(depth_lo, depth_hi, clip=True)
    attrs = group.attrs
    fig.text(6 / width, 1 - 8 / height, f"{url}  {key}   {w_img}x{h_img} px, {attrs.get('rate_hz')} Hz, T = {t}",
             ha="left", va="top", fontsize=10, weight="bold")
    sheet = Sheet(out, width, height, rows, [c for c, _ in cols], depth_range_m=(depth_lo, depth_hi),
                  flow_max_px=flow_max)
    for c, (title, _) in enumerate(cols):
        fig.text((LEFT_PX + c * (pw + GAP_PX) + pw / 2) / width, 1 - (TOP_PX - 6) / height, title,
                 ha="center", va="bottom", fontsize=9)
    for r, i in enumerate(rows):
        y0 = TOP_PX + r * (ph + GAP_PX)
        fig.text(8 / width, 1 - (y0 + ph / 2) / height,
                 frame_label(i, stamps[i], None if src_idx is None else float(src_idx[i])),
                 ha="left", va="center", fontsize=8.5, family="monospace")
        for c, (_, a) in enumerate(cols):
            x0 = LEFT_PX + c * (pw + GAP_PX)
            ax = axes_at(x0, y0, pw, ph)
            ax.set_axis_off()
            sheet.boxes[(r, sheet.columns[c])] = (x0, y0, x0 + pw, y0 + ph)
            v = data.get((r, a))
            if v is None:
                _no_flow_panel(ax)
                continue
            img = _panel_rgb(a, v, data.get((r, "rgb")), lambda d: depth_cmap(depth_norm(d)), flow_max)
            ax.imshow(img, interpolation="nearest", aspect="auto", extent=(0, 1, 0, 1))
            ax.set_xlim(0, 1)
            ax.set_ylim(0, 1)

    _draw_legends(fig, axes_at, width, height, TOP_PX + len(rows) * (ph + GAP_PX) + 18, depth_norm,
                  depth_cmap, flow_max)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=DPI, facecolor="white")
    return sheet


def _checked_inputs(url: str, key: str | None, out: str | Path, panel_px: int) -> tuple[Any, str, Path]:
    """(complete trajectory group, its key, the .png path); UserError naming what is wrong."""
    root = store.open_store(url)
    if key is None:
        keys = store.list_trajectories(root)
        if not keys:
            raise UserError(f"{url}: no complete trajectory; expected a store written by `vo-data convert`")
        key = keys[0]
    group = store.trajectory_group(root, key)
    if not store.is_complete(group):
        raise UserError(f"{url}/{key}: trajectory is incomplete; expected a complete one (rerun the stage "
                        "that writes it)")
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise UserError(f"{out}: expected a .png path for the contact sheet")
    if panel_px < 32:
        raise UserError(f"--panel-px {panel_px}: expected at least 32")
    return group, key, out


def _no_flow_panel(ax: Any) -> None:
    """A grey, labelled panel where an array has no frame (flow of the last frame)."""
    ax.set_facecolor("#eeeeee")
    ax.set_axis_on()
    ax.set_xticks([])
    ax.set_yticks([])
    ax.text(0.5, 0.5, "no flow\n(last frame)", ha="center", va="center", fontsize=8, transform=ax.transAxes)


def _panel_rgb(array: str, v: np.ndarray, rgb: np.ndarray | None, depth_rgba: Any,
               flow_max: float) -> np.ndarray:
    """The (H, W, 3) uint8 picture of one panel: array ``array``'s frame ``v`` (``rgb``: the same
    frame's colour image, under the ``valid`` holes)."""
    if array == "depth_m":
        return (depth_rgba(v)[..., :3] * 255).astype(np.uint8)
    if array == "flow_px":
        return flow_to_rgb(v, flow_max)
    if array == "flow_mask":
        return mask_to_rgb(v)
    if array == "valid":
        gray = (rgb.mean(axis=-1) if rgb is not None else np.full(v.shape, 128.0)).astype(np.uint8)
        img = np.repeat(gray[..., None], 3, axis=-1)
        img[~v] = HOLE_RGB
        return img
    return np.repeat(v[..., None], 3, axis=-1) if v.ndim == 2 else v


def _draw_legends(fig: Any, axes_at: Any, width: float, height: float, ly: float, depth_norm: Any,
                  depth_cmap: Any, flow_max: float) -> None:
    """Depth scale, flow colour wheel and mask codes below the panels (``ly``: their top, px)."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.patches import Patch

    cax = axes_at(LEFT_PX, ly + 20, min(360, width - LEFT_PX - 20), 16)
    fig.colorbar(ScalarMappable(depth_norm, depth_cmap), cax=cax, orientation="horizontal")
    cax.set_title("depth [m] (1st-99th percentile of the shown frames; beyond: clipped)", fontsize=8, loc="left")
    cax.tick_params(labelsize=8)
    wheel_px = LEGEND_PX - 36
    wx = LEFT_PX + min(360, width - LEFT_PX - 20) + 40
    wax = axes_at(wx, ly, wheel_px, wheel_px)
    wax.imshow(flow_wheel(wheel_px, flow_max), interpolation="nearest")
    wax.set_axis_off()
    fig.text((wx + wheel_px + 8) / width, 1 - (ly + 10) / height,
             f"flow: hue = direction\n(right red, down yellow-\ngreen, left cyan, up violet)\n"
             f"brightness = |flow|, full\nat {flow_max:.2f} px (99th pct.\nof valid pixels shown)", ha="left", va="top", fontsize=8)
    handles = [Patch(facecolor=np.array(rgb) / 255, edgecolor="k", label=f"{int(code)} {label}")
               for code, (rgb, label) in MASK_STYLE.items()]
    fig.legend(handles=handles, loc="upper left", fontsize=8, title="flow mask", title_fontsize=8,
               bbox_to_anchor=(6 / width, 1 - (ly - 10) / height), frameon=False)
