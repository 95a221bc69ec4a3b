"""vo_data: TartanAirV2 trajectories -> chunked Zarr stores -> re-rendered rates -> regime streams."""

__version__ = "0.1.0"
