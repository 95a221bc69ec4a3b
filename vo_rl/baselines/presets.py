"""Static frontend presets, one parameter set for a whole run.

Static presets (``static:NAME`` in ``vo-rl evaluate``):

* ``static:openvins`` -- the OpenVINS defaults, FAST 20, patch 15 px, RANSAC 2.0 px;
* ``static:euroc``, ``static:tum_vi``, ``static:uzhfpv...`` -- the fast thresholds of the dataset
  presets in ``configs/frontend/NAME.yaml`` (patch 15 and RANSAC 2.0 px unless the file says
  otherwise);
* ``static:FAST,PATCH,RANSAC`` -- explicit values, e.g. ``static:30,21,1.5``;
* ``static:PATH.yaml`` -- a preset file of one's own.

Preset values are applied exactly as given (OpenVINS's 2.0 px is not on the paper's RANSAC grid,
whose nearest values are 1.959 and 2.008 px): they are what OpenVINS runs.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Any

from vo_data.config import read_yaml_mapping
from vo_data.errors import UserError
from vo_rl import configs
from vo_rl.frontend.config import FrontendParams, load_frontend_preset

#: OpenVINS library defaults (TrackKLT: fast 20, 15x15 window, 2.0 px pixel RANSAC threshold).
OPENVINS_DEFAULTS = dataclasses.asdict(FrontendParams())
#: Where the dataset presets live: shipped with the package (``configs/frontend/NAME.yaml`` of the
#: repository, :mod:`vo_rl.configs`).
PRESET_DIR = configs.preset_dir()
_EXPLICIT = re.compile(r"^\s*(\d+)\s*,\s*(\d+)\s*,\s*([0-9.eE+-]+)\s*$")


def preset_names(preset_dir: Path = PRESET_DIR) -> list[str]:
    """Names usable as ``static:NAME``: ``openvins`` plus every ``configs/frontend/*.yaml``."""
    names = {"openvins"}
    if preset_dir.is_dir():
        names.update(p.stem for p in preset_dir.glob("*.yaml"))
    return sorted(names)


def static_params(spec: str, preset_dir: Path = PRESET_DIR):
    """The frontend parameters of a static method spec (without the ``static:`` prefix).

    Args:
        spec: ``openvins``, a preset name under ``configs/frontend/``, ``FAST,PATCH,RANSAC``,
            or a path to a preset YAML file.

    Returns:
        ``FrontendParams`` with the preset's values (not snapped to the action grid).
    """
    m = _EXPLICIT.match(spec)
    if m:
        values = {"fast_threshold": int(m[1]), "patch_size": int(m[2]), "ransac_px": float(m[3])}
    elif spec == "openvins":
        values = dict(OPENVINS_DEFAULTS)
    else:
        path = preset_dir / f"{spec}.yaml"
        if spec.endswith((".yaml", ".yml")):  # a file, or configs/frontend/NAME.yaml from anywhere
            try:
                path = configs.resolve_config(spec, "")
            except UserError:
                path = Path(spec)
        if not path.is_file():
            raise UserError(f"static:{spec}: no such preset; expected one of "
                            f"{preset_names(preset_dir)}, FAST,PATCH,RANSAC or a preset .yaml path")
        return load_frontend_preset(path, require_params=True)[1]
    try:
        return FrontendParams(fast_threshold=int(values["fast_threshold"]),
                              patch_size=int(values["patch_size"]),
                              ransac_px=float(values["ransac_px"]))
    except UserError as e:
        raise UserError(f"static:{spec}: {e}") from None


def load_pso_result(path: str | Path) -> dict[str, Any]:
    """A ``vo-rl pso`` result YAML, with ``frontend_params`` (``FrontendParams``) added."""

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: file not found; expected a result of `vo-rl pso`")
    data = read_yaml_mapping(path)
    if not isinstance(data.get("params"), dict) or "s" not in data:
        raise UserError(f"{path}: no params/s; expected a result of `vo-rl pso`")
    pr = data["params"]
    try:
        params = FrontendParams(fast_threshold=pr["fast_threshold"], patch_size=pr["patch_size"],
                                ransac_px=pr["ransac_px"])
    except KeyError as e:
        raise UserError(f"{path}: params has no {e}; expected fast_threshold, patch_size, ransac_px") from None
    except UserError as e:
        raise UserError(f"{path}: params: {e}") from None
    return dict(data, frontend_params=params)
