"""The data side: raw driving logs (sources, the simulator) to occupancy grids in a Zarr store."""
