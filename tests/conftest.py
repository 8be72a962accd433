"""Shared fixtures: bundled scenarios are simulated once per test session and the records reused."""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from runtime.files import load_scenario  # noqa: E402
from shared.metrics import compute_metrics  # noqa: E402
from shared.record import RunRecord  # noqa: E402
from tools.sim import run  # noqa: E402


@functools.cache
def simulated(name: str) -> tuple[RunRecord, dict, dict]:
    """(record, metrics, details) of a bundled scenario, simulated once."""
    record = run(load_scenario(name))
    metrics, details = compute_metrics(record)
    return record, metrics, details


_port_blocks = iter(range(10_000))


@pytest.fixture
def port_block() -> int:
    """The first of 40 loopback ports for one test, below the ephemeral range (ZENOH-NOTES.md).  The
    block depends on the process (so parallel workers and parallel runs differ) and on a counter (so
    tests in one worker never reuse a port that may still be closing)."""
    slot = (os.getpid() * 7 + next(_port_blocks) * 13) % 550
    return 10_000 + 40 * slot
