"""Telemetry key expressions and the JSON schemas of their payloads.

Keys: rhc/<robot>/<process>/<topic>. Every payload is a JSON object with the
application/json encoding and a "schema" field naming the schema and its version.
"""

from __future__ import annotations

SCHEMA_VERSION = 4


WIRE = "wire"  # the process a bit-timed bus publishes as (rhc/bus-<tag>/wire/state): a bus, not a robot
SENTINEL = "sentinel"  # the host's timing sentinel (rhc/host-<tag>/sentinel/state): the host, not a robot
SITES = ("bus", "host")  # the names, alone or as <name>-<tag>, that are not robots


def is_site(name: str) -> bool:
    """Whether the second part of a key names a bus or the host, not a robot."""
    return name.split("-", 1)[0] in SITES


def key(robot: str, process: str, topic: str) -> str:
    """The key expression of a topic."""
    return f"rhc/{robot}/{process}/{topic}"


def liveliness_key(robot: str, process: str) -> str:
    """The key of a process's liveliness token."""
    return f"rhc/{robot}/{process}"


def schema_name(process: str, topic: str) -> str:
    """The value of the payload's "schema" field."""
    return f"rhc-hil.{process}.{topic}.v{SCHEMA_VERSION}"


_NUMBER = {"type": "number"}
_POSE = {"type": "object", "properties": {"x": _NUMBER, "y": _NUMBER, "theta": _NUMBER},
         "required": ["x", "y", "theta"]}
_COUNTS = {"type": "object", "additionalProperties": {"type": "integer"}}


def _schema(process: str, topic: str, properties: dict, measured: tuple[str, ...] = ()) -> dict:
    """Every property is required, except the `measured` ones, which are required only when the
    payload is not stale (a stale step has no pose to report)."""
    schema = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": schema_name(process, topic),
              "type": "object", "properties": {"schema": {"const": schema_name(process, topic)}, "t": _NUMBER,
                                               **properties},
              "required": ["schema", "t", *(k for k in properties if k not in measured)]}
    if measured:
        schema["if"] = {"properties": {"stale": {"const": False}}}
        schema["then"] = {"required": list(measured)}
    return schema


SCHEMAS = {
    ("controller", "state"): _schema("controller", "state", {
        "ref": _POSE, "pose": _POSE, "error": {"type": "array", "items": _NUMBER, "minItems": 3, "maxItems": 3},
        "cmd": {"type": "object", "properties": {"v": _NUMBER, "w": _NUMBER}},
        "wheels": {"type": "object", "properties": {"left": _NUMBER, "right": _NUMBER}},
        "qp": {"type": "object", "properties": {"status": {"type": "string"}, "iterations": {"type": "integer"},
                                                "solve_time_us": _NUMBER}},
        "latency": {"type": "object", "properties": {"delay_s": _NUMBER, "d": {"type": "integer"},
                                                     "gamma_s": _NUMBER, "measured_s": {"type": ["number", "null"]}},
                    "required": ["delay_s", "d", "gamma_s", "measured_s"]},
        "overruns": {"type": "integer"}, "stale": {"type": "boolean"}, "loop_rate_hz": _NUMBER,
        "lateness_s": _NUMBER, "step_time_us": _NUMBER},
        measured=("ref", "pose", "error", "qp", "step_time_us")),
    ("controller", "health"): _schema("controller", "health", {
        "offset_m": {"type": "array", "items": _NUMBER, "minItems": 2, "maxItems": 2},
        "authenticated": {"type": "boolean"},
        "frames_rejected": _COUNTS, "frames_received": _COUNTS, "frames_sent": _COUNTS,
        "frames_seen": {"type": "integer"}, "frames_other_node": {"type": "integer"},
        "solver_failures": {"type": "integer"}, "overruns": {"type": "integer"},
        "stale_periods": {"type": "integer"}, "refusals_by_cause": _COUNTS, "intrusion": {"type": "boolean"},
        "intrusions": {"type": "integer"}, "evictions": {"type": "integer"}}),
    ("firmware", "state"): _schema("firmware", "state", {
        "pose": _POSE, "wheels": {"type": "object", "properties": {"left": _NUMBER, "right": _NUMBER}},
        "torques": {"type": "object", "properties": {"left": _NUMBER, "right": _NUMBER}},
        "state": {"type": "string"}, "faults": {"type": "integer"},
        "applied_delay_s": {"type": ["number", "null"]}}),
    ("firmware", "health"): _schema("firmware", "health", {
        "frames_rejected": _COUNTS, "frames_received": _COUNTS, "frames_sent": _COUNTS,
        "frames_seen": {"type": "integer"}, "frames_other_node": {"type": "integer"},
        "send_errors": {"type": "integer"}, "refusals_by_cause": _COUNTS, "intrusion": {"type": "boolean"},
        "intrusions": {"type": "integer"}, "evictions": {"type": "integer"}, "latch": {"type": "integer"},
        "authenticated": {"type": "boolean"}}),
    ("sentinel", "state"): _schema("sentinel", "state", {
        "sample_time_s": _NUMBER, "lateness_s_max": _NUMBER, "gap_s_max": _NUMBER,
        "periods": {"type": "integer"}, "overruns": {"type": "integer"}, "stalls_over_20ms": {"type": "integer"}}),
}
