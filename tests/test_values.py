"""The shared value checkers: one set of rules, each raising the caller's error class."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import pytest

from agents.geometry.density import DensityError
from agents.net import protocol
from agents.values import boolean, choice, integer, number, one_line, pair, positive, string
from faults.plan import FaultPlanError
from sim.world.scenario import ScenarioError


@pytest.mark.parametrize("error", [ScenarioError, FaultPlanError, DensityError])
@pytest.mark.parametrize(
    ("check", "value", "says"),
    [
        (number, True, "x: must be a number, got a boolean True"),
        (number, "1", "x: must be a number, got a string '1'"),
        (number, math.nan, "x: must be finite, got nan"),
        (number, math.inf, "x: must be finite, got inf"),
        (positive, 0, "x: must be positive, got 0"),
        (positive, -2.5, "x: must be positive, got -2.5"),
        (integer, 1.0, "x: must be an integer, got a number 1.0"),
        (integer, False, "x: must be an integer, got a boolean False"),
        (boolean, 1, "x: must be a boolean, got an integer 1"),
        (string, 3, "x: must be a string, got an integer 3"),
        (one_line, "a\nb", "x: must be one line"),
        (pair, [1, 2, 3], "x: must be a pair of numbers [x, y]"),
        (pair, [1, math.inf], "x: must be finite"),
    ],
)
def test_checkers_raise_the_given_error_naming_the_value(
    error: type[Exception], check: Any, value: Any, says: str
) -> None:
    with pytest.raises(error) as err:
        check(value, "x", error)
    assert type(err.value) is error and str(err.value).startswith(says), str(err.value)


def test_checkers_pass_good_values_through() -> None:
    assert number(2, "x", ValueError) == 2.0 and isinstance(number(2, "x", ValueError), float)
    assert math.isinf(number(math.inf, "x", ValueError, allow_inf=True))
    assert integer(7, "x", ValueError) == 7 and pair([1, 2.5], "x", ValueError) == (1.0, 2.5)
    assert choice("b", "x", ValueError, ("a", "b"), "letter") == "b"
    with pytest.raises(ValueError, match=r"^x: unknown letter 'c' \(use one of a, b\)"):
        choice("c", "x", ValueError, ("a", "b"), "letter")
    with pytest.raises(ValueError, match=r"^x: must be a number or inf, got nan"):
        number(math.nan, "x", ValueError, allow_inf=True)


@pytest.mark.parametrize(
    ("field", "value", "reason"),
    [("k", 1.5, "schema"), ("t", True, "schema"), ("t", math.nan, "non_finite")],
)
def test_the_protocol_counts_by_reason_and_names_the_field(
    field: str, value: Any, reason: str
) -> None:
    """The wire uses the same checkers: a bad type is "schema", a nan or inf "non_finite",
    and the detail names the field."""
    msg = {"v": protocol.VERSION, "k": 1, "t": 0.0, "cmd": "stop", field: value}
    with pytest.raises(protocol.ProtocolError) as err:
        protocol.decode("control", msgpack.packb(msg))
    assert err.value.reason == reason and f"{reason}: {field}:" in str(err.value)


@pytest.mark.parametrize("carried", [{"u": [[0.0, 0.0]] * 10}, {"uk": 0}])
def test_a_position_carries_its_plan_and_the_plans_step_together(carried: dict) -> None:
    """A position with a plan but not its step (or the step alone) is "schema": a
    receiver that took it would have a plan of no step (once a KeyError that ended the
    simulator's run); both together pass."""
    msg = {"v": protocol.VERSION, "k": 1, "t": 0.0, "id": 3, "p": [0.5, 0.5], **carried}
    with pytest.raises(protocol.ProtocolError) as err:
        protocol.decode("position", msgpack.packb(msg), 3)
    assert err.value.reason == "schema" and "come together" in str(err.value)
    both = {**msg, "u": [[0.0, 0.0]] * 10, "uk": 0}
    assert protocol.decode("position", msgpack.packb(both), 3)["uk"] == 0
