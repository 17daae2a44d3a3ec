"""Fuzz targets: ``fuzz_<name>(n, seed) -> counts`` per reader.

bench/fuzz.py runs them long; the tests run each briefly.
"""
