"""Pure scoring core: action <-> parameters, per-update metrics, the paper's reward and runtime model, the per-frame record and its summary."""
