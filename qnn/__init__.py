"""fleshforge: qnn."""
