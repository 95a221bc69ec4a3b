"""Frame streams: train/test splits over stores, the regime schedule, the chunked prefetching loader."""
