"""Fuzzing (issue 16, item 5): generated inputs for every message type and for the scenario, robot and
calibration parsers.  A decoder either refuses with ProtocolError or returns a message whose wire form
validates against the published JSON schema; a parser either returns or raises its own error naming the
problem.  Nothing else may escape.

`FUZZ_EXAMPLES` sets the inputs per target (default 800, which keeps the suite's budget); the long run
is ``FUZZ_EXAMPLES=100000 pytest tests/test_fuzz.py``.  Generation is derandomized, so a failure here is
reproducible, and any case it finds becomes a regression test below."""

from __future__ import annotations

import copy
import json
import math
import os
import tomllib
from pathlib import Path
from typing import Any

import jsonschema
import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from camera_node.calib import CalibrationError, calibration_of
from runtime.files import SCENARIO_DIR, bundled_scenarios, formation_catalog
from shared.config import ConfigError, parse_robot_config, parse_scenario
from shared.protocol import MESSAGES, ProtocolError, decode

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "800"))
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much],
)

# Values of every kind the wire can carry, the awkward ones weighted in.
SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**64), max_value=2**64 - 1),
    st.sampled_from([0, 1, -1, 2**62, 2**62 - 1, 2**63, 65535, 65536]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1.0, 1e11, 1e11 + 1, 1e-300, 5e-324, -5e-324, 1e308, math.nan, math.inf]),
    st.text(max_size=30),
    st.binary(max_size=30),
)
VALUES = st.recursive(
    SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=6),
        st.dictionaries(st.one_of(st.text(max_size=8), st.integers()), inner, max_size=4),
    ),
    max_leaves=12,
)


def _samples() -> dict[str, dict[str, Any]]:
    """One valid wire map per topic (test_protocol's samples)."""
    from test_protocol import samples

    return {m.TOPIC: m.to_wire() for m in samples()}  # type: ignore[attr-defined]


SAMPLES = _samples()


def _paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every place in a nested map/list: the paths a mutation may hit."""
    found = [prefix]
    if isinstance(value, dict):
        for key, item in value.items():
            found += _paths(item, (*prefix, key))
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            found += _paths(item, (*prefix, i))
    return found


def _thaw(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _thaw(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_thaw(v) for v in value]
    return value


def _mutate(draw: st.DrawFn, data: Any, values: st.SearchStrategy[Any]) -> Any:
    """`data` with one to three places replaced by one of `values`, deleted, or given a new key."""
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(data) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = data
        for step in path[:-1]:
            parent = parent[step]
        action = draw(st.integers(0, 5))
        if action == 0 and isinstance(parent, dict):
            del parent[path[-1]]
        elif action == 1 and isinstance(parent, dict):
            parent[draw(st.text(max_size=8))] = draw(values)
        else:
            parent[path[-1]] = draw(values)
    return data


@st.composite
def mutated(draw: st.DrawFn, base: dict[str, Any]) -> Any:
    """A valid map with one to three places replaced by any value, deleted, or given a new key; now and
    then something that is not a map at all."""
    if draw(st.integers(0, 19)) == 0:
        return draw(VALUES)
    return _mutate(draw, _thaw(copy.deepcopy(base)), VALUES)


def _check_accepted(topic: str, message: Any) -> None:
    """What a decoder let through is in the schema: its wire form (strict JSON, so no NaN) validates."""
    wire = json.loads(message.encode_json(), parse_constant=lambda c: pytest.fail(f"{topic}: {c} accepted"))
    jsonschema.validate(wire, MESSAGES[topic].json_schema())
    assert wire["ver"] == 1 and type(wire["ver"]) is int


@pytest.mark.parametrize("topic", sorted(MESSAGES))
def test_decoders_refuse_or_return_a_schema_valid_message(topic: str) -> None:
    base = SAMPLES[topic]

    @FUZZ
    @given(mutated(base))
    def fuzz(data: Any) -> None:
        try:
            payload = msgpack.packb(data, use_bin_type=True, strict_types=False)
        except (TypeError, ValueError, OverflowError):  # (a value msgpack cannot carry: no payload)
            return
        try:
            message = decode(topic, payload)
        except ProtocolError:
            return
        _check_accepted(topic, message)

    fuzz()


def _bundled_tables() -> list[dict[str, Any]]:
    return [
        tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text(encoding="utf-8"))
        for name in bundled_scenarios()
    ]


SCENARIOS = _bundled_tables()
CATALOG = {name: entry.formation for name, entry in formation_catalog(3).items()}
TOML_VALUES = st.recursive(
    st.one_of(
        st.booleans(),
        st.integers(min_value=-(2**63), max_value=2**63 - 1),
        st.floats(allow_nan=True, allow_infinity=True),
        st.sampled_from([0, -1, 1e9, 1e-300, 5e-324, 0.0, -0.0]),
        st.text(max_size=20),
    ),
    lambda inner: st.one_of(
        st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=10), inner, max_size=4)
    ),
    max_leaves=10,
)


@st.composite
def mutated_table(draw: st.DrawFn, bases: list[dict[str, Any]]) -> dict[str, Any]:
    """A bundled file's table with one to three places replaced, deleted or added to."""
    return _mutate(draw, copy.deepcopy(draw(st.sampled_from(bases))), TOML_VALUES)


def test_the_scenario_parser_refuses_by_name_or_parses() -> None:
    @FUZZ
    @given(mutated_table(SCENARIOS))
    def fuzz(data: dict[str, Any]) -> None:
        try:
            parse_scenario(data, "fuzz.toml", "fuzz", CATALOG)
        except ConfigError as exc:
            assert str(exc).startswith("fuzz.toml")

    fuzz()


def test_the_robot_parser_refuses_by_name_or_parses() -> None:
    robots = [tomllib.loads((ROOT / "configs/robots/jetbot.toml").read_text(encoding="utf-8"))]

    @FUZZ
    @given(mutated_table(robots))
    def fuzz(data: dict[str, Any]) -> None:
        try:
            parse_robot_config(data, "robot.toml")
        except ConfigError as exc:
            assert str(exc).startswith("robot.toml")

    fuzz()


def test_the_calibration_parser_refuses_by_name_or_parses() -> None:
    calibrations = [json.loads((ROOT / "configs/camera/live.json").read_text(encoding="utf-8"))]
    path = Path("fuzz.json")

    @FUZZ
    @given(mutated_table(calibrations))
    def fuzz(data: dict[str, Any]) -> None:
        try:
            calibration_of(data, path)
        except CalibrationError as exc:
            assert str(exc).startswith("fuzz.json")

    fuzz()


# Cases the fuzzers found ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("section", "change", "problem"),
    [
        ("tags", {"ids": {"1": [[], "orange"]}}, "tags.ids"),  # a list for a colour: was TypeError
        ("markers", {"dictionary": ["DICT_4X4_50"]}, "markers.dictionary"),  # a list: was TypeError
    ],
)
def test_found_calibration_cases_are_refused_by_name(
    section: str, change: dict[str, Any], problem: str
) -> None:
    data = json.loads((ROOT / "configs/camera/live.json").read_text(encoding="utf-8"))
    data.setdefault(section, {}).update(change)
    with pytest.raises(CalibrationError, match=rf"^fuzz\.json: {problem}"):
        calibration_of(data, Path("fuzz.json"))
