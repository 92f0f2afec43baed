"""Seeded randomness: every draw comes from a generator derived from the run's master seed, per
service and per purpose, so adding a draw in one place never shifts the numbers of another."""

from __future__ import annotations

import hashlib

import numpy as np


def rng_for(master_seed: int, service: str, purpose: str) -> np.random.Generator:
    """An independent, reproducible generator for (service, purpose) of a run."""
    digest = hashlib.sha256(f"{service}/{purpose}".encode()).digest()
    spawn_key = tuple(int.from_bytes(digest[i : i + 4], "little") for i in range(0, 16, 4))
    return np.random.default_rng(np.random.SeedSequence(master_seed, spawn_key=spawn_key))
