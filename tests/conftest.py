"""Shared test configuration: deterministic hypothesis, seeded generators."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

# Every property test is derandomised (the same examples each run) and bounded in time.
settings.register_profile(
    "omniform",
    derandomize=True,
    deadline=None,
    max_examples=200,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("omniform")


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator (each test gets the same stream)."""
    return np.random.default_rng(12345)
