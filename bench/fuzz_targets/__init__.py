"""Fuzz targets: ``fuzz_<name>(n, seed) -> counts`` per reader.

bench/fuzz.py runs them long; the tests run each briefly. Counts are ``clean_error`` (a
``TorchfaceError`` naming the input), ``handled`` (accepted, and the result passed the reader's
sanity checks) and ``failure`` (any other exception, an error that does not name the input, or
a result that is silently wrong).
"""
