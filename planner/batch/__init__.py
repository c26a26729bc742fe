"""Batches of plans and requests: planned or verified in this process or on a Dask cluster (docs/verification.md, "Batches")."""
