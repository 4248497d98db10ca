"""A child's command line made from its typed config reads back, through the command line's
own parsing, as that config: for every field of the drive's and the controller's configs."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest
from rhc_hil.controller.config import ControllerConfig
from rhc_hil.firmware_sim.process import FirmwareConfig

from rhc_hil.argtypes import config_from
from rhc_hil.child_argv import options_of
from rhc_hil.cli import build_parser


@pytest.fixture(scope="module")
def key(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("key") / "key"
    made = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "keygen", "--out", str(path)], capture_output=True,
                          text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    return str(path)


def read_back(command: str, config_type, argv: list[str]):
    parsed = build_parser().parse_args([command, *argv])
    config = config_from(parsed, config_type)
    return dataclasses.replace(config, **{f.name: tuple(v) for f in dataclasses.fields(config)
                                          if isinstance(v := getattr(config, f.name), list)})


def changed(config_type, **values):
    """A config with `values`, each checked to differ from its default."""
    defaults = config_type()
    assert all(getattr(defaults, k) != v for k, v in values.items())
    return config_type(**values)


def test_every_field_of_the_drive_s_config_reads_back(key):
    config = changed(FirmwareConfig, interface="remote", channel="127.0.0.1:1234", node=3, delay=0.56,
                     clock_offset=-12.25, jitter=0.0123456789, delay_step=((7.0, 0.5), (12.5, 0.1)), rate=250.0,
                     feedback_rate=50.0, watchdog=0.3, start=(-0.4, 0.1, 1e-3), duration=16.0, seed=7,
                     config="a.toml", plant="b.toml", out="out/x", zenoh_config="z.json5", robot="r9",
                     telemetry_rate=5.0, no_telemetry=True, key=key, on_intrusion="count",
                     intrusion_threshold=(4, 0.5), new_state=True, fd=True, realtime="require:70", cpu=0)
    assert [f.name for f in dataclasses.fields(config) if getattr(config, f.name) == f.default] == []  # all set
    assert read_back("firmware", FirmwareConfig, options_of("firmware", config)) == config


def test_every_field_of_the_controller_s_config_reads_back(key):
    config = changed(ControllerConfig, interface="socketcan", channel="vcan0", node=2, trajectory="circle",
                     offset=(0.6, -0.6), mode="predictor", ts=0.05, duration=20.0, initial_delay=0.3,
                     plan_lead=0.01, latency_window=12, latency_change_run=0, latency_threshold=0.002,
                     stale_periods=5, clock="separate", fault_recovery="hold", heartbeat_timeout=30.0,
                     config="c.toml", out="out/y", progress=True, zenoh_config="z.json5", robot="r2",
                     telemetry_rate=2.5, no_telemetry=True, key=key, on_intrusion="count",
                     intrusion_threshold=(9, 2.0), new_state=True, fd=True, begin_on_signal=True, solver="codegen",
                     realtime="20", cpu=0, spin_after=3.5)
    unset = [f.name for f in dataclasses.fields(config) if getattr(config, f.name) == f.default]
    assert unset == ["compiled_library"]  # set by the controller command itself, not an option
    assert read_back("controller", ControllerConfig, options_of("controller", config)) == config


def test_the_defaults_make_no_option_and_a_field_without_one_is_refused():
    assert options_of("firmware", FirmwareConfig()) == []
    assert options_of("controller", ControllerConfig()) == []
    with pytest.raises(ValueError, match="compiled_library"):
        options_of("controller", ControllerConfig(compiled_library="/tmp/librhc_step.so"))


# the run's option of each child's field, where the names differ; and the fields the run sets
# per process itself (its bus, node, start, folder and key)
RUN_NAME = {(FirmwareConfig, "rate"): "firmware_rate"}
PER_PROCESS = {"interface", "channel", "node", "start", "out", "key", "offset", "begin_on_signal"}
KEPT = {(FirmwareConfig, "duration")}  # the drive runs on until the run stops it


@pytest.mark.parametrize("config_type", [FirmwareConfig, ControllerConfig], ids=["firmware", "controller"])
def test_every_run_option_a_child_takes_reaches_it(config_type):
    """Each option of `rhc-hil run` that names a field of a child's config, set to a value
    of its own, is in the config the run builds for that child: no run option is dropped."""
    from rhc_hil.run import controller_for, drive_for
    from rhc_hil.run_spec import spec_from_options

    run = build_parser().parse_args(["run"])
    values = {"delay": 0.31, "jitter": 0.002, "delay_step": [(3.0, 0.2)], "firmware_rate": 250.0,
              "feedback_rate": 50.0, "config": "p.toml", "plant": "q.toml", "clock_offset": 2.5, "zenoh_config": "z",
              "robot": "r7", "telemetry_rate": 4.0, "no_telemetry": True, "on_intrusion": "count",
              "intrusion_threshold": (3, 0.5), "new_state": True, "fd": True, "trajectory": "circle",
              "mode": "paper", "solver": "codegen", "ts": 0.05, "duration": 12.0, "clock": "separate",
              "watchdog": 0.25, "realtime": "30"}
    for name, value in values.items():
        setattr(run, name, value)
    spec = spec_from_options(run)  # through the run's typed spec, as `rhc-hil run` goes
    if config_type is FirmwareConfig:
        built = drive_for(spec, 2, (0.0, 0.0, 0.0), "out", None, run.zenoh_config)
    else:
        built = controller_for(spec, 2, "out", None, run.zenoh_config, "remote", "127.0.0.1:1")
    taken = {f.name for f in dataclasses.fields(config_type)
             if RUN_NAME.get((config_type, f.name), f.name) in vars(run) and f.name not in PER_PROCESS
             and (config_type, f.name) not in KEPT}
    assert taken  # the run passes options down
    missed = {name: getattr(built, name) for name in taken
              if getattr(built, name) != (tuple(v) if isinstance(v := values.get(RUN_NAME.get((config_type, name),
                                                                                           name)), list) else v)}
    assert missed == {}
