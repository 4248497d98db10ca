"""A campaign file (TOML) and the runs it stands for.

    kind = "simulate"          # the offline closed loop (rhc_hil.sim_spec.SimSpec)
    repeats = 1                # runs per cell
    metrics = ["rms_position_error_m", "max_position_error_m"]
    expect = "rms<=5cm"        # each run's verdict (rhc_hil.verdict)

    [base]                     # every run's fields: SimSpec (or RunSpec) fields, or "section.key" of the TOML
    trajectory = "eight"

    [grid]                     # every combination of these values
    delay_s = [0.0, 0.56]

    [[cells]]                  # and/or cells named one by one (each crossed with the grid)
    mode = "robust"

    [random]                   # and/or seeded draws: uniform [lo, hi], integers [lo, hi], choice [...]
    seed = 1
    draws = 8
    fields = { delay_mismatch = { uniform = [-0.3, 0.3] } }

The file is checked against CAMPAIGN_SCHEMA (JSON Schema), then every cell's spec is built,
so a bad file fails before any run starts, in one line naming the key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
from jsonschema import Draft202012Validator
from jsonschema.exceptions import best_match

from rhc_hil.params import ConfigError, config_with
from rhc_hil.run_spec import RunSpec, spec_from_options
from rhc_hil.sim_spec import SimSpec, SpecError
from rhc_hil.verdict import parse_expectations

# the figures of each kind's summary that a campaign can collect: an offline run's
# (rhc_hil.simulate.summarise) and a HIL run's (its summary.json, rhc_hil.run)
METRICS = {
    "simulate": ("rms_position_error_m", "max_position_error_m", "max_position_error_whole_run_m",
                 "constraint_violations", "solver_failures", "capped_solves", "guard_activations",
                 "step_time_us_p50", "step_time_us_p99"),
    "run": ("rms_position_error_m", "max_position_error_m", "rms_position_error_last10s_m",
            "max_position_error_last10s_m", "latency_measured_s", "latency_s_p50", "latency_s_p99",
            "watchdog_trips_mid_run", "solver_failures", "capped_solves", "overruns", "stale_periods"),
}
KINDS = tuple(METRICS)
DEFAULT_METRICS = ("rms_position_error_m", "max_position_error_m", "solver_failures")
SPEC_FIELDS = tuple(f.name for f in dataclasses.fields(SimSpec) if f.name != "params")
FIELD_NAME = r"^[a-z_]+(\.[a-z_0-9]+)?$"  # a run's field, or SECTION.KEY of the parameter file
# what a HIL campaign sets for each run itself
RUN_OWN = ("out", "expect", "figures")
_VALUE = {"type": ["number", "string", "boolean", "array"]}
CAMPAIGN_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object",
    "required": ["kind"],
    "additionalProperties": False,
    "properties": {
        "kind": {"enum": list(KINDS)},
        "name": {"type": "string"},
        "repeats": {"type": "integer", "minimum": 1, "maximum": 1000},
        "metrics": {"type": "array", "items": {"enum": sorted({m for ms in METRICS.values() for m in ms})},
                    "minItems": 1, "uniqueItems": True},
        "expect": {"type": "string"},
        "base": {"type": "object", "propertyNames": {"pattern": FIELD_NAME}, "additionalProperties": _VALUE},
        "grid": {"type": "object", "propertyNames": {"pattern": FIELD_NAME},
                 "additionalProperties": {"type": "array", "minItems": 1, "items": _VALUE}},
        "cells": {"type": "array", "minItems": 1, "items": {
            "type": "object", "propertyNames": {"pattern": FIELD_NAME}, "additionalProperties": _VALUE}},
        "random": {
            "type": "object", "required": ["seed", "draws", "fields"], "additionalProperties": False,
            "properties": {
                "seed": {"type": "integer", "minimum": 0},
                "draws": {"type": "integer", "minimum": 1, "maximum": 100000},
                "fields": {"type": "object", "minProperties": 1, "propertyNames": {"pattern": FIELD_NAME},
                           "additionalProperties": {
                               "type": "object", "minProperties": 1, "maxProperties": 1, "additionalProperties": False,
                               "properties": {
                                   "uniform": {"type": "array", "items": {"type": "number"}, "minItems": 2,
                                               "maxItems": 2},
                                   "integers": {"type": "array", "items": {"type": "integer"}, "minItems": 2,
                                                "maxItems": 2},
                                   "choice": {"type": "array", "minItems": 1, "items": _VALUE}}}}}},
    },
}
MAX_RUNS = 100000


class CampaignError(ValueError):
    """A campaign file or folder is unusable; the message is one line."""


@dataclass(frozen=True)
class Run:
    """One run of a campaign: its id, its cell and repeat, the fields that vary and all of them."""

    id: str
    cell: int
    repeat: int
    varied: dict[str, Any]
    fields: dict[str, Any]


@dataclass(frozen=True)
class Campaign:
    """A checked campaign file and its runs, in a fixed order."""

    name: str
    kind: str
    repeats: int
    metrics: tuple[str, ...]
    expect: str | None
    swept: tuple[str, ...]     # the fields that vary between cells, in the file's order
    runs: tuple[Run, ...]
    fingerprint: str           # of the file's content, not its layout
    data: dict[str, Any]


def spec_of(fields: dict[str, Any]) -> SimSpec:
    """The SimSpec of an offline run's fields ("section.key" ones go to its params)."""
    plain = {k: v for k, v in fields.items() if "." not in k}
    unknown = sorted(set(plain) - set(SPEC_FIELDS))
    if unknown:
        raise SpecError(f"{unknown[0]}: not a field of an offline run (fields: {', '.join(SPEC_FIELDS)})")
    if isinstance(plain.get("start"), list):
        plain["start"] = tuple(plain["start"])
    return SimSpec(**plain, params={k: v for k, v in fields.items() if "." in k})


def run_spec_of(fields: dict[str, Any], out: str = "out/campaign-run", write_config: bool = False) -> RunSpec:
    """The RunSpec of a HIL run's fields: `rhc-hil run`'s options by name, each read as the
    command line reads it, and "section.key" fields over its parameter file. The run is on a
    bus of its own, with its telemetry off unless a field turns it on, and reports nothing.
    With `write_config`, the parameter file with those keys on top is written as
    `out`/params.toml and the run reads it (without, the keys are only checked)."""
    from rhc_hil.child_argv import options_namespace

    own = sorted(set(fields) & set(RUN_OWN))
    if own:
        raise SpecError(f"{own[0]}: a campaign sets it for each run itself")
    keys = {name: value for name, value in fields.items() if "." in name}
    fields = {name: value for name, value in fields.items() if "." not in name}
    if keys:
        try:
            tables = config_with(fields.get("config"), keys)
        except ConfigError as exc:
            raise SpecError(str(exc).splitlines()[0]) from None
        if write_config:
            path = Path(out) / "params.toml"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(tomli_w.dumps(tables))
            fields["config"] = str(path)
    try:
        options = options_namespace("run", {"no_telemetry": True, **fields, "out": out})
    except ValueError as exc:
        raise SpecError(str(exc)) from None
    spec = spec_from_options(options, figures=False)
    return dataclasses.replace(spec, report=False, bus=dataclasses.replace(spec.bus, shared=False))


def check_fields(kind: str, fields: dict[str, Any]) -> None:
    """SpecError if the fields do not make a run of `kind`."""
    if kind == "run":
        run_spec_of(fields)
    else:
        spec_of(fields)


def load_campaign(path: str | Path) -> Campaign:
    """Read, check and expand a campaign file; CampaignError with one line naming the key."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise CampaignError(f"cannot read {path}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{path}: not TOML: {exc}") from None
    return campaign_from(data, source=str(path), name=path.stem)


def campaign_from(data: dict[str, Any], source: str = "campaign", name: str = "campaign") -> Campaign:
    """Check and expand a parsed campaign file (see the module's docstring)."""
    error = best_match(Draft202012Validator(CAMPAIGN_SCHEMA).iter_errors(data))
    if error is not None:
        where = ".".join(str(p) for p in error.absolute_path) or "the file"
        raise CampaignError(f"{source}: {where}: {error.message}")
    unknown = [m for m in data.get("metrics", ()) if m not in METRICS[data["kind"]]]
    if unknown:
        raise CampaignError(f"{source}: metrics: {unknown[0]} is not a figure of a {data['kind']} run "
                            f"(its figures: {', '.join(METRICS[data['kind']])})")
    expect = data.get("expect")
    if expect is not None:
        try:
            parse_expectations(expect)
        except ValueError as exc:
            raise CampaignError(f"{source}: expect: {exc}") from None
    base, grid, random = data.get("base", {}), data.get("grid", {}), data.get("random")
    named = data.get("cells", [{}])
    drawn = list(random["fields"]) if random else []
    listed = list(dict.fromkeys(key for cell in named for key in cell))
    sources = (("base", set(base)), ("grid", set(grid)), ("random", set(drawn)), ("cells", set(listed)))
    clash = sorted({k for (_, a), (_, b) in itertools.combinations(sources, 2) for k in a & b})
    if clash:
        raise CampaignError(f"{source}: {clash[0]} is given in more than one of base, grid, random and cells")
    repeats = data.get("repeats", 1)
    count = len(named) * math.prod(len(values) for values in grid.values()) * (random["draws"] if random else 1)
    if count * repeats > MAX_RUNS:
        raise CampaignError(f"{source}: {count * repeats} runs: at most {MAX_RUNS} in one campaign")
    points = [dict(zip(grid, values, strict=True)) for values in itertools.product(*grid.values())] or [{}]
    draws = _draws(random, source) if random else [{}]
    cells = [{**one, **point, **draw} for one in named for point in points for draw in draws]
    runs = []
    for index, varied in enumerate(cells):
        fields = {**base, **varied}
        try:
            check_fields(data["kind"], fields)
        except (SpecError, TypeError) as exc:
            label = ", ".join(f"{k}={v}" for k, v in varied.items()) or "base"
            raise CampaignError(f"{source}: cell {index} ({label}): {exc}") from None
        runs.extend(Run(f"{index:04d}-{r}", index, r, varied, fields) for r in range(repeats))
    canonical = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return Campaign(name=data.get("name", name), kind=data["kind"], repeats=repeats,
                    metrics=tuple(data.get("metrics", DEFAULT_METRICS)), expect=expect,
                    swept=(*listed, *grid, *drawn), runs=tuple(runs),
                    fingerprint=hashlib.sha256(canonical.encode()).hexdigest()[:16], data=data)


def _draws(random: dict[str, Any], source: str) -> list[dict[str, Any]]:
    """The seeded draws, one dict per draw (the same file gives the same draws)."""
    rng = np.random.default_rng(random["seed"])
    columns = {}
    for key, how in random["fields"].items():
        (law, args), = how.items()
        if law in ("uniform", "integers") and not args[0] <= args[1]:
            raise CampaignError(f"{source}: random.fields.{key}.{law}: low {args[0]} is above high {args[1]}")
        if law == "uniform":
            columns[key] = [float(v) for v in rng.uniform(args[0], args[1], random["draws"])]
        elif law == "integers":
            columns[key] = [int(v) for v in rng.integers(args[0], args[1], random["draws"], endpoint=True)]
        else:
            columns[key] = [args[int(i)] for i in rng.integers(0, len(args), random["draws"])]
    return [{key: values[i] for key, values in columns.items()} for i in range(random["draws"])]
