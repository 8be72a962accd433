"""Shared fixtures: bundled scenarios are simulated once per test session and the records reused."""

from __future__ import annotations

import functools
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from shared.metrics import compute_metrics  # noqa: E402
from shared.record import RunRecord  # noqa: E402
from tools.scenarios import load_scenario  # noqa: E402
from tools.sim import run  # noqa: E402


@functools.cache
def simulated(name: str) -> tuple[RunRecord, dict, dict]:
    """(record, metrics, details) of a bundled scenario, simulated once."""
    record = run(load_scenario(name))
    metrics, details = compute_metrics(record)
    return record, metrics, details
