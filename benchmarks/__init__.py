"""Benchmarks: each module has ``main()`` that prints its figures (``python -m benchmarks.NAME``).

They are not tests: targets are reported, never asserted.
"""
