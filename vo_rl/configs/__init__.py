"""The default configs and frontend presets, shipped inside the package.

The repository's ``configs/`` folder stays the place users read and copy from; the files here are
links to it (``vo_rl/configs/train.yaml -> ../../configs/train.yaml``), which a wheel build
turns into copies, so an installed vo-adapt carries the same files and no second copy can drift
(a test compares them). Read them through :func:`resolve_config` and :func:`resolve_preset`:

* a path that exists (relative to the current directory, or absolute) is used as given;
* else a path ``configs/REST`` (what the docs and the defaults say) is the packaged ``REST``, so
  ``--config configs/train.yaml`` works from any directory;
* a preset may also be named: ``--preset euroc`` is the packaged ``frontend/euroc.yaml``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from vo_data.errors import UserError

REPO_PREFIX = "configs/"
PRESETS = "frontend"


def packaged_dir() -> Path:
    """The folder of the packaged configs (a real folder: vo-adapt is not run from a zip)."""
    return Path(str(resources.files(__name__)))


def packaged(rel: str) -> Path | None:
    """The packaged file ``rel`` (e.g. ``train.yaml``, ``frontend/euroc.yaml``), or None."""
    p = packaged_dir() / rel
    return p if p.is_file() else None


def preset_dir() -> Path:
    """The folder of the packaged frontend presets."""
    return packaged_dir() / PRESETS


def preset_names() -> list[str]:
    """Names of the packaged frontend presets (``euroc``, ``tum_vi``, ...)."""
    return sorted(p.stem for p in preset_dir().glob("*.yaml"))


def resolve_config(given: str | Path | None, default: str) -> Path:
    """The YAML file to read for a ``--config``-like option.

    Args:
        given: what the user passed (None: the packaged ``default``).
        default: packaged file name, e.g. ``train.yaml``.
    Raises:
        UserError: neither a file at ``given`` nor a packaged file of that name.
    """
    if given is None:
        found = packaged(default)
        if found is None:  # a broken install: say so rather than a bare "not found"
            raise UserError(f"{REPO_PREFIX}{default}: config file not found in the installed package "
                            f"({packaged_dir()}); expected it shipped with vo-adapt (reinstall)")
        return found
    path = Path(given)
    if path.is_file():
        return path
    text = str(given).replace("\\", "/")
    rel = text[len(REPO_PREFIX):] if text.startswith(REPO_PREFIX) else None
    if rel is not None and packaged(rel) is not None:
        return packaged(rel)
    shipped = sorted(str(p.relative_to(packaged_dir())) for p in packaged_dir().rglob("*.yaml"))
    raise UserError(f"{given}: config file not found (relative to {Path.cwd()}); expected a YAML file, "
                    f"or one shipped with vo-adapt as {REPO_PREFIX}NAME: {shipped}")


def resolve_preset(spec: str) -> Path:
    """The preset YAML of ``--preset SPEC``: a name (``euroc``), or a path (``configs/frontend/euroc.yaml``).

    Raises:
        UserError: an unknown name, or no such file.
    """
    if "/" not in spec and "\\" not in spec and not spec.endswith((".yaml", ".yml")):
        found = packaged(f"{PRESETS}/{spec}.yaml")
        if found is None:
            raise UserError(f"--preset {spec}: no such preset; expected one of {preset_names()} or a "
                            "path to a preset YAML")
        return found
    return resolve_config(spec, f"{PRESETS}/openvins_default.yaml")
