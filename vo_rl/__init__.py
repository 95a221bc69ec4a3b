"""vo_rl: an OpenVINS-style KLT frontend with per-frame parameters, its reward, and the RL tuner.

Importing it registers the gymnasium environment ``VoAdapt/Frontend-v0``
(:mod:`vo_rl.rl.registration`).
"""

__version__ = "0.1.0"

from vo_rl.rl.registration import register as _register  # noqa: E402

_register()
