"""The forward-model map solved across dask.distributed workers (README.md)."""
