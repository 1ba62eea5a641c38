"""Helpers every stage shares: atomic writes and dataset indexes (atomic), worker pools and dask
(parallel), OpenEXR/PNG images (images), the dome's direction sets (directions)."""
