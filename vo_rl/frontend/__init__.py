"""OpenVINS-style monocular KLT frontend with per-frame parameters and measured counters.

``config`` (light) is imported eagerly; the numba-backed parts (``KLTFrontend``,
``UpdateResult``, kernels) load on first attribute access so that importing the settings
stays instant.
"""

from __future__ import annotations

from typing import Any

from vo_rl.frontend.config import FrontendConfig, FrontendParams, HistogramMethod, load_frontend_preset

__all__ = ["FrontendConfig", "FrontendParams", "HistogramMethod", "load_frontend_preset",
           "KLTFrontend", "UpdateResult"]


def __getattr__(name: str) -> Any:
    if name in ("KLTFrontend", "UpdateResult"):
        from vo_rl.frontend import tracker

        return getattr(tracker, name)
    raise AttributeError(f"module 'vo_rl.frontend' has no attribute {name!r}")
