"""A run's verdict: bounds stated on the command line, checked against its summary.

    rhc-hil run --expect "rms<=5mm,max<=1cm,trips==0"

Each bound is QUANTITY OP VALUE[UNIT], comma-separated. The quantities are figures of the
run summary (summary.json); lengths are in m (or mm, cm), times in s (or ms):

    rms, max            tracking error over t >= 10 s
    rms_last10s, max_last10s
                        the same over the run's last 10 s
    trips               watchdog trips mid-run (the trip after the controller stopped is not one)
    latency             the controller's latency estimate at the end
    latency_error       |latency estimate - injected delay| (with the delay at the firmware)
    overruns, solver_failures, rejected (frames refused on either side)

A bad expression is a ValueError with a one-line message; `check` returns one line per
bound the run missed.
"""

from __future__ import annotations

import math
import operator
import re
from dataclasses import dataclass

_OPS = {"<=": operator.le, "<": operator.lt, ">=": operator.ge, ">": operator.gt, "==": operator.eq}
_UNITS = {"": 1.0, "m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "s": 1.0, "ms": 1e-3, "us": 1e-6}
_LENGTH, _TIME, _COUNT = "length", "time", "count"
QUANTITIES = {  # name -> (kind, how to read it from the summary)
    "rms": (_LENGTH, lambda s: s.get("rms_position_error_m")),
    "max": (_LENGTH, lambda s: s.get("max_position_error_m")),
    "rms_last10s": (_LENGTH, lambda s: s.get("rms_position_error_last10s_m")),
    "max_last10s": (_LENGTH, lambda s: s.get("max_position_error_last10s_m")),
    "trips": (_COUNT, lambda s: s.get("watchdog_trips_mid_run")),
    "latency": (_TIME, lambda s: s.get("latency_measured_s")),
    "latency_error": (_TIME, lambda s: None if s.get("latency_measured_s") is None
                      else abs(s["latency_measured_s"] - s.get("injected_delay_s", 0.0))),
    "overruns": (_COUNT, lambda s: s.get("overruns")),
    "solver_failures": (_COUNT, lambda s: s.get("solver_failures")),
    "rejected": (_COUNT, lambda s: sum(s.get("frames_rejected", {}).values())
                 + sum(s.get("firmware", {}).get("frames_rejected", {}).values())),
}
_KIND_UNITS = {_LENGTH: {"", "m", "cm", "mm", "um"}, _TIME: {"", "s", "ms", "us"}, _COUNT: {""}}
_TERM = re.compile(r"^\s*([a-z_0-9]+)\s*(<=|>=|==|<|>)\s*([-+0-9.eE]+)\s*([a-z]*)\s*$")


@dataclass(frozen=True)
class Bound:
    """One stated bound: quantity, operator, value in SI units, the unit it was typed in."""

    quantity: str
    op: str
    value: float
    unit: str
    text: str

    def figure(self, summary: dict) -> float | None:
        """The run's figure for this quantity, in SI units; None if the run has none."""
        value = QUANTITIES[self.quantity][1](summary)
        return None if value is None else float(value)

    def describe(self, value: float) -> str:
        """`value` in the unit the bound was typed in."""
        return f"{value / _UNITS[self.unit]:.4g}{' ' + self.unit if self.unit else ''}"


def parse_expectations(text: str) -> list[Bound]:
    """The bounds of an --expect expression; ValueError with one line if it is not one."""
    bounds = []
    for term in text.split(","):
        if not term.strip():
            raise ValueError(f"empty bound in {text!r}: write QUANTITY OP VALUE, e.g. rms<=5mm")
        match = _TERM.match(term)
        if not match:
            raise ValueError(f"{term.strip()!r} is not QUANTITY OP VALUE (ops <=, <, >=, >, ==), e.g. max<=1cm")
        name, op, number, unit = match.groups()
        if name not in QUANTITIES:
            raise ValueError(f"unknown quantity {name!r} in {term.strip()!r}; known: {', '.join(QUANTITIES)}")
        kind = QUANTITIES[name][0]
        if unit not in _KIND_UNITS[kind]:
            raise ValueError(f"{name} is a {kind}: unit {unit!r} does not fit it "
                             f"(use {', '.join(sorted(u for u in _KIND_UNITS[kind] if u)) or 'no unit'})")
        try:
            value = float(number) * _UNITS[unit]
        except ValueError:
            raise ValueError(f"{number!r} is not a number in {term.strip()!r}") from None
        if not math.isfinite(value):
            raise ValueError(f"the bound in {term.strip()!r} must be a finite number")
        bounds.append(Bound(name, op, value, unit, term.strip()))
    return bounds


def check(bounds: list[Bound], summary: dict) -> list[str]:
    """One line per bound the run missed (a figure the run does not have misses it too)."""
    missed = []
    for bound in bounds:
        figure = bound.figure(summary)
        if figure is None or not math.isfinite(figure):
            missed.append(f"{bound.text}: the run has no {bound.quantity} figure")
        elif not _OPS[bound.op](figure, bound.value):
            missed.append(f"{bound.text} missed: {bound.quantity} = {bound.describe(figure)}")
    return missed
