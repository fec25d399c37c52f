"""Project-wide basics: the exception family, params.yaml access, atomic writes, seeds, devices."""
