"""On-disk formats: capture dataset, BTF cube (zarr), calibration, fit results, EXR."""
