"""Benchmarks: ``make bench`` (``python -m bench``); each compares against a baseline in the same run."""
