"""fleshforge: springs."""
