"""Fuzz targets: ``fuzz_<name>(n, seed) -> counts`` per reader, run long by bench/fuzz.py and briefly by the tests."""
