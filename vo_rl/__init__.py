"""vo_rl: an OpenVINS-style KLT frontend with per-frame parameters, its reward, and the RL tuner."""

__version__ = "0.1.0"
