"""Evaluation: `vo-rl evaluate` and its table and plots, `vo-rl track`, `vo-rl calibrate-runtime`."""
