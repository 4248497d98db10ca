"""No traceback ever escapes the command line, and no bad value gets in: every option of
every subcommand, and every config key, against an oracle written here from what each
value means (a delay is finite seconds >= 0, a loss a percentage, a node id 0..63), not
from the code's own parsers. A value the oracle accepts must be taken as typed; one it
refuses must be one line and exit 2."""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tomllib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rhc_hil.cli import build_parser
from rhc_hil.params import DEFAULTS_FILE, MODES, ConfigError, load_params

# What each kind of value may be: (low, high, low included, high included, whole numbers only)
KINDS = {
    "seconds>=0": (0.0, math.inf, True, False, False),
    "seconds>0": (0.0, math.inf, False, False, False),
    "hz>0": (0.0, math.inf, False, False, False),
    "hz>=0": (0.0, math.inf, True, False, False),
    "percent": (0.0, 100.0, True, True, False),
    "count>=1": (1, math.inf, True, False, True),
    "count>=0": (0, math.inf, True, False, True),
    "node": (0, 63, True, True, True),
    "port": (0, 65535, True, True, True),
    "seed": (-math.inf, math.inf, False, False, True),
    "offset": (-1e6, 1e6, True, True, False),
}
IMPAIRMENT = {f"--{d}-{k}": "seconds>=0" if k in ("delay", "jitter") else "percent"
              for d in ("fwd", "back") for k in ("delay", "jitter", "drop", "corrupt", "duplicate", "reorder")}
# every numeric option, by what it means
OPTION_KINDS = {
    "--delay": "seconds>=0", "--jitter": "seconds>=0", "--plant-delay": "seconds>=0",
    "--initial-delay": "seconds>=0", "--plan-lead": "seconds>=0", "--ts": "seconds>0",
    "--heartbeat-timeout": "seconds>0", "--latency-threshold": "seconds>0", "--timeout": "seconds>0",
    "--watchdog": "seconds>0", "--feedback-rate": "hz>0", "--firmware-rate": "hz>0", "--rate": "hz>0",
    "--telemetry-rate": "hz>=0", "--latency-window": "count>=1", "--stale-periods": "count>=1",
    "--latency-change-run": "count>=0", "--node": "node", "--port": "port", "--seed": "seed",
    "--duration": "seconds>=0", "--clock-offset": "offset", "--window": "seconds>0", **IMPAIRMENT,
}
# an offline run needs a length; for the others 0 is "until stopped"
COMMAND_KINDS = {("simulate", "--duration"): "seconds>0"}


def kind_of(command: str, flag: str) -> str:
    """What the value of `flag` means for `command`."""
    return COMMAND_KINDS.get((command, flag), OPTION_KINDS[flag])
REQUIRED = {"inject": ["--from", "remote:127.0.0.1:1", "--to", "remote:127.0.0.1:2"],
            "record": ["--out", "x.mcap"], "record-bus": ["--out", "x.log"], "attack": ["rogue"],
            "bus-load": ["x.log", "--bitrate", "500k"]}
NUMBERS = ["nan", "NaN", "inf", "-inf", "1e999", "-1", "-0.5", "-0", "0", "0.5", "1", "2", "63", "64", "100",
           "100.5", "65535", "65536", "1e-9", "abc", "", "0x10", "1,5", "9" * 30]


def _numeric_options() -> list[tuple[str, str, str]]:
    """(subcommand, option, dest) of every option that parses a number."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return [(name, action.option_strings[0], action.dest) for name, subparser in sub.choices.items()
            for action in subparser._actions
            if action.option_strings and action.option_strings[0] in OPTION_KINDS]


OPTIONS = _numeric_options()


def oracle(kind: str, text: str) -> float | int | None:
    """The value `text` means for an option of `kind`, or None if it is not one."""
    low, high, low_in, high_in, whole = KINDS[kind]
    try:
        value = int(text) if whole else float(text)
    except ValueError:
        return None
    if not math.isfinite(value):
        return None
    if value < low or (value == low and not low_in) or value > high or (value == high and not high_in):
        return None
    return value


def _parse(argv: list[str], capsys) -> tuple[int, object, str]:
    """(exit code, parsed namespace, stderr) of parsing argv."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as stop:
        return int(stop.code), None, capsys.readouterr().err
    return 0, args, capsys.readouterr().err


def test_every_numeric_option_has_a_meaning_here():
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    untyped = [(name, a.option_strings[0]) for name, sp in sub.choices.items() for a in sp._actions
               if a.option_strings and a.type is float]
    assert not untyped, f"options parsed with a bare float/int (NaN gets in): {untyped}"
    assert len(OPTIONS) > 40 and {c for c, _, _ in OPTIONS} >= {"run", "controller", "firmware", "simulate",
                                                                   "inject", "estop", "monitor"}


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(OPTIONS), text=st.sampled_from(NUMBERS) | st.text(max_size=8))
def test_an_option_takes_exactly_the_values_it_means(capsys, option, text):
    command, flag, dest = option
    code, args, err = _parse([command, *REQUIRED.get(command, []), f"{flag}={text}"], capsys)
    expected = oracle(kind_of(command, flag), text)
    if expected is None:
        assert code == 2, f"{command} {flag}={text!r} was taken as {getattr(args, dest, None)!r}"
        assert err.count("\n") == 1 and err.startswith(f"rhc-hil {command}: error: ") and "Traceback" not in err
    else:
        assert code == 0, f"{command} {flag}={text!r} is a valid {kind_of(command, flag)} but was refused: {err}"
        assert getattr(args, dest) == expected


@pytest.mark.parametrize("argv", [
    ["run", "--delay-step=nan:0.5"], ["run", "--delay-step=1:inf"], ["run", "--delay-step=-1:0.5"],
    ["run", "--stall=controller:nan:1"], ["run", "--stall=firmware:1:0"], ["run", "--stall=gateway:1:1"],
    ["firmware", "--start=nan,0,0"], ["firmware", "--start=0,0"], ["run", "--expect=rms<=nan"],
    ["run", "--expect=rms<=inf"], ["run", "--expect=rms<=5"[:-1]], ["run", "--gateway=--fwd-delay nan"],
    ["run", "--gateway=--fwd-drop 101"], ["run", "--gateway=--fwd-jitter -1"],
])
def test_structured_values_refuse_what_is_not_finite_or_in_range(capsys, argv):
    code, _, err = _parse(argv, capsys)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err


# --- config keys ---------------------------------------------------------------------------
DEFAULTS = tomllib.loads(DEFAULTS_FILE.read_text())
# What each key may be: ("real", low, high, low included, high included), ("int", low, high),
# ("mode",), ("one of", names), or for a list a ("list", element kind, length)
POSITIVE = ("real", 0.0, math.inf, False, False)
CONFIG_KINDS = {
    **{("robot", k): POSITIVE for k in DEFAULTS["robot"]},
    **{("limits", k): POSITIVE for k in DEFAULTS["limits"]},
    ("rhc", "sample_time_s"): POSITIVE, ("rhc", "horizon"): ("int", 1, 200), ("rhc", "plan_moves"): ("int", 2, 16),
    ("rhc", "mode"): ("mode",),
    ("rhc", "delay_s"): ("real", 0.0, 5.0, True, True),
    ("rhc", "a_r"): ("list", ("real", 0.0, 1.0, False, False), 3),
    ("rhc", "q"): ("list", ("real", 0.0, math.inf, True, False), 3),
    ("rhc", "r"): ("list", POSITIVE, 2),
    ("rhc", "prediction_filter_ratio"): ("real", 0.0, 10.0, True, True),
    ("rhc", "hidden_delay_max_s"): ("hidden",),
    ("osqp", "eps_abs"): POSITIVE, ("osqp", "eps_rel"): POSITIVE, ("osqp", "max_iter"): ("int", 1, math.inf),
    ("osqp", "on_max_iter"): ("one of", ("iterate", "fallback")),
    ("osqp", "scaling"): ("int", 0, 100), ("osqp", "check_termination"): ("int", 1, math.inf),
    **{("kanayama", k): ("real", -math.inf, math.inf, False, False) for k in DEFAULTS["kanayama"]},
    ("nonlinear", "q"): ("list", ("real", 0.0, math.inf, True, False), 3),
    ("nonlinear", "r"): ("list", POSITIVE, 2),
}
TOML_VALUES = {'"fast"': "fast", "-1": -1, "0": 0, "1": 1, "3": 3, "0.5": 0.5, "2.5": 2.5, "nan": math.nan,
               "inf": math.inf, "-inf": -math.inf, "1e999": math.inf, "true": True, "[]": [], "[1, 2]": [1, 2],
               "[0.5, 0.5, 0.5]": [0.5] * 3, "[1.0, 0.0, 2.0]": [1.0, 0.0, 2.0], "[0.1, 0.1]": [0.1, 0.1],
               "[-1.0, 1.0]": [-1.0, 1.0], "[1, 0.5, nan]": [1, 0.5, math.nan], "{a = 1}": {"a": 1},
               '"predictor"': "predictor", '"robust"': "robust", "1e-300": 1e-300, "0.04": 0.04, "0.01": 0.01,
               "250": 250, '"iterate"': "iterate", '"fallback"': "fallback"}


def _real_ok(kind, value) -> bool:
    _, low, high, low_in, high_in = kind
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return False
    return (value > low or (low_in and value == low)) and (value < high or (high_in and value == high))


def config_oracle(key: tuple[str, str], value) -> bool:
    """Whether `value` is a valid value of config `key`, from what the key means."""
    kind = CONFIG_KINDS[key]
    if kind[0] == "real":
        return _real_ok(kind, value)
    if kind[0] == "int":
        return isinstance(value, int) and not isinstance(value, bool) and kind[1] <= value <= kind[2]
    if kind[0] == "mode":
        return value in MODES
    if kind[0] == "one of":
        return value in kind[1]
    if kind[0] == "hidden":  # 0 is off; else 2 grid steps (0.04 s) .. 2 s
        return _real_ok(("real", -1.0, 2.0, False, True), value) and (value == 0 or value >= 0.04)
    return isinstance(value, list) and len(value) == kind[2] and all(_real_ok(kind[1], v) for v in value)


def test_every_config_key_has_a_meaning_here():
    assert set(CONFIG_KINDS) == {(s, k) for s, table in DEFAULTS.items() for k in table}


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(key=st.sampled_from(sorted(CONFIG_KINDS)), text=st.sampled_from(sorted(TOML_VALUES)))
def test_a_config_key_takes_exactly_the_values_it_means(tmp_path_factory, key, text):
    section, name = key
    path = tmp_path_factory.mktemp("cfg") / "c.toml"
    path.write_text(f"[{section}]\n{name} = {text}\n")
    value = TOML_VALUES[text]
    try:
        params = load_params(path)
    except ConfigError as exc:
        assert not config_oracle(key, value), f"{section}.{name} = {text} is valid but was refused: {exc}"
        assert "\n" not in str(exc) and (f"{section}.{name}" in str(exc) or "TOML" in str(exc))
        return
    assert config_oracle(key, value), f"{section}.{name} = {text} was taken"
    taken = getattr(getattr(params, section), name)
    assert (list(taken) if isinstance(taken, tuple) else taken) == value  # the key set is the key read


@pytest.mark.parametrize("argv,needle", [
    (["run", "--ts", "0.5"], "--ts must be between 0.01 and 0.1 s"),
    (["controller", "--ts", "0.005", "--interface", "virtual", "--channel", "x"], "--ts must be between"),
    (["run", "--trajectory", "nowhere.csv", "--duration", "1"], "nowhere.csv"),
    (["simulate", "--start", "1,2"], "--start must be"),
    (["inject", "--from", "virtual:a", "--to", "virtual:b", "--fwd-delay", "nan"], "--fwd-delay: must be a finite"),
])
def test_values_checked_after_parsing_are_one_line_too(argv, needle, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", *argv, *(["--out", str(tmp_path / "o")]
                          if argv[0] in ("run", "simulate") else [])], capture_output=True, text=True, timeout=60)
    out = (proc.stdout + proc.stderr).strip()
    assert proc.returncode == 2 and needle in out and "Traceback" not in out and out.count("\n") == 0, out
