"""Generic artifact I/O: schema-checked Zarr groups and Parquet manifests, cache keys."""
