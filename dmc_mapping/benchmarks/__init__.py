"""Stage benchmarks behind ``dmc-mapping bench``: figures printed as ratios measured in one run."""
