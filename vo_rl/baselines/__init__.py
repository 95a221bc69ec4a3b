"""Static baselines: frontend presets (OpenVINS defaults and per-dataset settings) and PSO."""
