"""A child process's command line, made from its typed config: the inverse of parsing it
(rhc_hil.argtypes.config_from). One function serves every kind of process: each field of
the config that differs from the command line's default becomes its option, written as the
option's own type reads it. A new option is a field of the config and an option of the
command; nothing else assembles a child's argv.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
from collections.abc import Callable
from functools import cache
from typing import Any

from .argtypes import intrusion_threshold, offset_xy, parse_delay_step, parse_pose


def _numbers(values: Any) -> str:
    return ",".join(repr(float(v)) for v in values)


# the option types whose text is not str(value), each with the writer its parser reads back
WRITERS: dict[Callable, Callable[[Any], str]] = {
    parse_pose: _numbers,
    offset_xy: _numbers,
    parse_delay_step: lambda step: f"{float(step[0])!r}:{float(step[1])!r}",
    intrusion_threshold: lambda threshold: f"{int(threshold[0])}/{float(threshold[1])!r}",
}


@cache
def _options(command: str) -> dict[str, argparse.Action]:
    """The options of `rhc-hil COMMAND`, by destination."""
    from .cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {action.dest: action for action in sub.choices[command]._actions if action.option_strings}


@cache
def _defaults(command: str) -> argparse.Namespace:
    """`rhc-hil COMMAND`'s options as the command line alone gives them."""
    from .cli import build_parser

    return build_parser().parse_args([command])


def _text(action: argparse.Action, value: Any) -> str:
    writer = WRITERS.get(action.type)
    if writer is not None:
        return writer(value)
    if isinstance(value, float):
        return repr(value)  # read back to the same float
    if isinstance(value, tuple | list | dict):
        raise ValueError(f"{action.option_strings[-1]}: no writer for {value!r}")
    return str(value)


def options_of(command: str, config: Any) -> list[str]:
    """The options of `rhc-hil COMMAND` that make its process's config `config` (a
    dataclass whose fields are the command's options by name). A field that the command has
    no option for must hold its default; ValueError otherwise."""
    actions = _options(command)
    argv: list[str] = []
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        action = actions.get(field.name)
        if action is None:
            if value != field.default:
                raise ValueError(f"rhc-hil {command} has no option for {field.name} = {value!r}")
            continue
        if value == action.default or (value is None and action.default is None):
            continue
        flag = next(s for s in action.option_strings if s.startswith("--"))
        if isinstance(action, argparse.BooleanOptionalAction):
            argv.append(flag if value else f"--no-{flag[2:]}")
        elif action.nargs == 0:  # store_true
            if value is not True:
                raise ValueError(f"{flag} is a flag: it can only be set, not given {value!r}")
            argv.append(flag)
        elif isinstance(action, argparse._AppendAction):
            for item in value:
                argv.extend(_pair(flag, _text(action, item)))
        else:
            argv.extend(_pair(flag, _text(action, value)))
    return argv


def _pair(flag: str, text: str) -> list[str]:
    """`--flag value`, as a person types it; `--flag=value` where the value starts with a
    dash (a negative start), which argparse would take for an option."""
    return [f"{flag}={text}"] if text.startswith("-") else [flag, text]


def options_namespace(command: str, values: dict[str, Any]) -> argparse.Namespace:
    """The parsed options of `rhc-hil COMMAND` with `values` (by destination) given, each read
    by the option's own type and checked against its choices, as the command line would;
    ValueError in one line naming the option otherwise."""
    actions = _options(command)
    parsed = copy.copy(_defaults(command))  # its values are set, never changed in place
    for name, value in values.items():
        action = actions.get(name)
        if action is None or name == "help":
            raise ValueError(f"{name}: not an option of rhc-hil {command}")
        flag = next(s for s in action.option_strings if s.startswith("--"))
        if action.nargs == 0 or isinstance(action, argparse.BooleanOptionalAction):
            if not isinstance(value, bool):
                raise ValueError(f"{name} ({flag}) is true or false, got {value!r}")
            setattr(parsed, name, value)
            continue
        items = value if isinstance(action, argparse._AppendAction) else [value]
        if not isinstance(items, list):
            raise ValueError(f"{name} ({flag}) takes a list, got {value!r}")
        read = []
        for item in items:
            try:
                item = action.type(str(item)) if action.type else str(item)
            except (argparse.ArgumentTypeError, ValueError) as exc:
                raise ValueError(f"{name} ({flag}): {str(exc).splitlines()[0]}") from None
            if action.choices is not None and item not in action.choices:
                raise ValueError(f"{name} ({flag}) must be one of {', '.join(map(str, action.choices))}, "
                                 f"got {item!r}")
            read.append(item)
        setattr(parsed, name, read if isinstance(action, argparse._AppendAction) else read[0])
    return parsed
