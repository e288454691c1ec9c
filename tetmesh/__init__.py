"""fleshforge: tetmesh."""
