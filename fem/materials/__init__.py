"""fleshforge: fem/materials."""
