"""No traceback ever escapes the command line: every bad value of every option of every
subcommand, and every bad config value, is one line and exit 2, before anything starts."""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tomllib

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from rhc_hil.controller.params import DEFAULTS_FILE, ConfigError, load_params

from rhc_hil.cli import build_parser, main

BAD_TEXT = ["nan", "inf", "-inf", "-1", "-0.5", "abc", "", "1e999", "0x10", "9" * 40, "64", "70000", "1:2",
            "controller:x:1", "-0"]


def _typed_options() -> list[tuple[str, str, object]]:
    """(subcommand, option, its type) for every option that parses a value."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    found = []
    for name, subparser in sub.choices.items():
        for action in subparser._actions:
            if action.option_strings and action.type is not None and action.type is not str:
                found.append((name, action.option_strings[0], action.type))
    return found


OPTIONS = _typed_options()


def _rejects(kind, text: str) -> bool:
    try:
        value = kind(text)
    except (argparse.ArgumentTypeError, ValueError, TypeError):
        return True
    return isinstance(value, float) and not math.isfinite(value)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(OPTIONS), text=st.sampled_from(BAD_TEXT) | st.text(max_size=12))
def test_a_bad_option_value_is_one_line_and_exit_2(capsys, option, text):
    command, flag, kind = option
    assume(_rejects(kind, text))  # a value its type takes would start the command for real
    with pytest.raises(SystemExit) as stop:
        main([command, f"{flag}={text}"])
    err = capsys.readouterr().err
    assert stop.value.code == 2
    assert err.count("\n") == 1 and err.startswith(f"rhc-hil {command}: error: ") and "Traceback" not in err


def test_every_typed_option_is_covered():
    assert len(OPTIONS) > 40 and {c for c, _, _ in OPTIONS} >= {"run", "controller", "firmware", "simulate",
                                                                   "inject", "estop", "monitor"}


KEYS = [(section, key) for section, values in tomllib.loads(DEFAULTS_FILE.read_text()).items() for key in values]
BAD_VALUES = ['"fast"', "-1", "0", "nan", "inf", "1e999", "[1, 2]", "true", "[]", "{a = 1}", '"predictor"', "1e-300"]


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(KEYS), value=st.sampled_from(BAD_VALUES))
def test_a_bad_config_value_is_a_config_error_or_valid(tmp_path_factory, key, value):
    path = tmp_path_factory.mktemp("cfg") / "c.toml"
    path.write_text(f"[{key[0]}]\n{key[1]} = {value}\n")
    try:
        params = load_params(path)
    except ConfigError as exc:
        assert "\n" not in str(exc) and f"{key[0]}.{key[1]}" in str(exc) or "TOML" in str(exc)
        return
    # accepted: then it is a value the law can run with
    assert params.rhc.sample_time_s > 0 and params.rhc.horizon >= 1 and params.limits.v_max > 0


@pytest.mark.parametrize("argv,needle", [
    (["run", "--ts", "0.5"], "--ts must be between 0.01 and 0.1 s"),
    (["run", "--stall", "gateway:1:1"], "PROCESS:T:S"),
    (["controller", "--ts", "0.005", "--interface", "virtual", "--channel", "x"], "--ts must be between"),
    (["run", "--trajectory", "nowhere.csv", "--duration", "1"], "nowhere.csv"),
    (["simulate", "--start", "1,2"], "--start must be"),
    (["inject", "--from", "virtual:a", "--to", "virtual:b", "--fwd-delay", "nan"], "--fwd delay must be >= 0"),
])
def test_values_checked_after_parsing_are_one_line_too(argv, needle, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", *argv, *(["--out", str(tmp_path / "o")]
                          if argv[0] in ("run", "simulate") else [])], capture_output=True, text=True, timeout=60)
    out = (proc.stdout + proc.stderr).strip()
    assert proc.returncode == 2 and needle in out and "Traceback" not in out and out.count("\n") == 0, out
