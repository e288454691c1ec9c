"""fleshforge: pipelines."""
