"""The somo-data command line: one module per DVC stage, assembled in :mod:`stages.cli`."""
