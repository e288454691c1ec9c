"""fleshforge: fem."""
