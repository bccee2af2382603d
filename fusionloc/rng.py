"""One place for randomness: numpy generators from seeds, and torch seeding."""

from __future__ import annotations

import random
from collections.abc import Sequence

import numpy as np

RngLike = np.random.Generator | int | Sequence[int] | None  # a sequence seeds a SeedSequence


def as_generator(rng: RngLike) -> np.random.Generator:
    """Return ``rng`` if it is a Generator, else a new one seeded with it (None = fresh entropy)."""
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng(rng)


def seed_everything(seed: int) -> None:
    """Seed Python's ``random`` and torch (if importable) with ``seed``; numpy draws go through generators."""
    random.seed(seed)
    try:
        import torch
    except ImportError:  # torch is optional for the geometry core
        return
    torch.manual_seed(seed)
