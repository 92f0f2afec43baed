"""Test doubles that replace a service of a run through `--swap` (tests/test_swap.py)."""
