"""Shared test configuration: deterministic hypothesis, seeded generators, the process group and
router fixtures of the real-process tests."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from procs import ProcGroup, free_ports, omniform_cmd

STARTUP = 30.0  # generous bound for a process to come up on a loaded 2-core machine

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


@pytest.fixture
def group() -> Iterator[ProcGroup]:
    """A process group for the test: everything spawned in it is reaped at the end."""
    with ProcGroup() as g:
        yield g


@pytest.fixture
def router(group: ProcGroup) -> str:
    """A router process on a free loopback port; its endpoint."""
    (port,) = free_ports(1)
    ep = f"tcp/127.0.0.1:{port}"
    p = group.spawn(omniform_cmd("router", "--listen", ep), name="router")
    p.wait_for_line("listening on", STARTUP)
    return ep
