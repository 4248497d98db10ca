"""A HIL run as a typed library call: `run(RunSpec(...))` starts the real processes over the
fallback bus and returns a typed `RunSummary`; a spec that does not fit together is refused
before anything starts."""

from __future__ import annotations

import dataclasses
import json

import pytest
from rhc_hil.controller.config import ControllerConfig
from rhc_hil.firmware_sim.process import FirmwareConfig

from rhc_hil.cli import build_parser
from rhc_hil.run import run
from rhc_hil.run_spec import BusSpec, RunSpec, RunSummary, spec_from_options
from rhc_hil.sim_spec import SpecError
from rhc_hil.verdict import parse_expectations

QUIET = {"no_telemetry": True}


@pytest.mark.slow  # a real-time run: in the serial lane, away from the unit lane's timing tests
def test_a_run_is_a_library_call_that_returns_its_figures(tmp_path):
    spec = RunSpec(drive=FirmwareConfig(delay=0.1, **QUIET), controller=ControllerConfig(duration=3.0, **QUIET),
                   out=str(tmp_path), figures=False, expect=tuple(parse_expectations("latency<=1us")))
    result = run(spec)
    assert isinstance(result, RunSummary) and result.out == tmp_path
    # the verdict it was given: missed, and said so, with the figure
    assert result.exit_code == 1 and len(result.expect_missed) == 1 and "latency = " in result.expect_missed[0]
    assert result.failures == ()
    written = json.loads((tmp_path / "summary.json").read_text())
    assert result.summary == written and result.latency_measured_s == written["latency_measured_s"]
    assert result.latency_measured_s >= 0.1 and result.injected_delay_s == 0.1  # the drive held what it was told
    assert isinstance(result.rms_last10s_m, float) and result.watchdog_trips_mid_run == 0


@pytest.mark.parametrize("change,says", [
    ({"controller": ControllerConfig(ts=0.5)}, "--ts must be between"),
    ({"controller": ControllerConfig(ts=0.001)}, "--ts must be between 0.01 and 0.1 s .--controller c: from 0.001"),
    ({"controller": ControllerConfig(ts=0.0005), "program": "c"}, "between 0.001 and 0.1 s with --controller c"),
    ({"drive": FirmwareConfig(fd=True)}, "told different fd"),
    ({"drive": FirmwareConfig(clock_offset=2.0)}, "--clock separate"),
    ({"robots": 3, "gateway": "--fwd-delay 0.1"}, "--robots 3 does not take --gateway"),
    ({"robots": 17}, "--robots must be 1..16"),
    ({"program": "c", "key": "k"}, "the C controller does not take --key"),
    ({"bus": BusSpec(data_bitrate=2_000_000)}, "give --fd too"),
    ({"stall": (("gateway", 1.0, 1.0),)}, "PROCESS:T:S"),
])
def test_a_spec_that_does_not_fit_together_is_refused_in_one_line(change, says):
    with pytest.raises(SpecError, match=says) as refused:
        RunSpec(**change)
    assert "\n" not in str(refused.value)


def test_the_command_line_only_builds_the_spec():
    args = build_parser().parse_args(["run", "--delay", "0.3", "--trajectory", "circle", "--duration", "12",
                                      "--bitrate", "500k", "--robots", "2", "--no-drive-rack", "--no-telemetry",
                                      "--expect", "rms<=5mm"])
    with pytest.raises(SpecError, match="does not take --expect"):
        spec_from_options(args)
    args.expect = None
    spec = spec_from_options(args)
    assert (spec.drive.delay, spec.controller.trajectory, spec.duration) == (0.3, "circle", 12.0)
    assert spec.bus.bitrate == 500_000 and spec.robots == 2 and not spec.drive_rack
    assert spec.drive.no_telemetry and spec.controller.no_telemetry
    # the spec's defaults are the command line's
    defaults = spec_from_options(build_parser().parse_args(["run"]))
    assert dataclasses.replace(defaults, figures=True) == RunSpec()


def test_each_run_has_names_and_a_folder_of_its_own():
    from rhc_hil.run import with_identity

    first, second = with_identity(RunSpec()), with_identity(RunSpec(robots=3))
    assert first.tag != second.tag and first.out == f"out/run-{first.tag}" and second.out != first.out
    assert first.robot(1) == f"robot1-{first.tag}"
    assert [second.robot(k) for k in (1, 3)] == [f"robot1-{second.tag}", f"robot3-{second.tag}"]
    # told to share: the name and the folder given are the ones used
    given = with_identity(RunSpec(drive=FirmwareConfig(robot="arm"), controller=ControllerConfig(robot="arm"),
                                  out="somewhere"))
    assert given.robot(1) == "arm" and given.out == "somewhere"


def test_a_run_refuses_the_folder_of_a_run_still_going(tmp_path):
    """A second `rhc-hil run` into the folder a live run holds (here another OS process
    holding it as a run does) is one line and exit 2, and leaves that folder alone."""
    import subprocess
    import sys

    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom pathlib import Path\n"
                               "from rhc_hil.run import held_folder\n"
                               f"with held_folder(Path({str(tmp_path)!r})):\n"
                               "    print('held', flush=True)\n    time.sleep(60)\n"],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        second = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--duration", "1", "--no-telemetry",
                                 "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    finally:
        holder.kill()
        holder.wait(timeout=10)
    assert second.returncode == 2 and "is the folder of a run still going" in second.stderr, second.stderr
    assert second.stderr.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [".run.lock"]


@pytest.mark.parametrize("name", ["a/b", "robot*", "", "@x"])
def test_a_robot_name_is_one_key_chunk(capsys, name):
    from rhc_hil.cli import main

    with pytest.raises(SystemExit) as refused:
        main(["run", "--robot", name])
    assert refused.value.code == 2 and "one key chunk" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["bus", "host", "host-ab12cd"])
def test_a_robot_may_not_take_the_bus_s_or_the_host_s_key(capsys, name):
    from rhc_hil.cli import main

    with pytest.raises(SystemExit) as refused:
        main(["run", "--robot", name])
    err = capsys.readouterr().err
    assert refused.value.code == 2 and "the bus's and the host's" in err and err.count("\n") == 1


def test_a_run_refuses_a_bus_where_a_drive_already_answers_on_its_node(tmp_path):
    """A run joining a bus it did not start (here a fallback server already running, as
    vcan0 is) listens first: with a drive of another process already on node 1 there it is
    one line and exit 2, before any process of its own starts."""
    import subprocess
    import sys

    from rhc_hil.bus.connect import free_port, start_fallback_server

    from tests.hil_helpers import rhc_hil, wait_for_line

    port = free_port()
    server = start_fallback_server(port)
    drive = rhc_hil("firmware", "--interface", "remote", "--channel", f"127.0.0.1:{port}", "--no-telemetry",
                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for_line(drive, "rhc-hil firmware")  # it is up, and sends its heartbeats
        second = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--port", str(port), "--duration", "1",
                                 "--no-telemetry", "--out", str(tmp_path / "run")], capture_output=True, text=True,
                                timeout=60)
    finally:
        for proc in (drive, server):
            proc.terminate()
            proc.wait(timeout=15)
    assert second.returncode == 2 and "already carries a drive on node 1" in second.stderr, second.stderr
    assert [line for line in second.stderr.splitlines() if "error" in line] == second.stderr.splitlines()[-1:]
    assert "Traceback" not in second.stderr
    assert not (tmp_path / "run" / "firmware.out").exists()  # nothing of its own started


def test_a_1_khz_controller_holds_after_three_of_the_drive_s_pose_periods_not_three_of_its_own():
    from rhc_hil.run import controller_for, stale_periods_for

    at_1khz = RunSpec(controller=ControllerConfig(ts=0.001), program="c")
    assert stale_periods_for(at_1khz) == 30  # the drive's pose comes at 100 Hz: every 10 periods
    assert stale_periods_for(RunSpec()) == 3  # Ts = 0.1 s: its own 3 periods are the longer
    assert stale_periods_for(RunSpec(controller=ControllerConfig(ts=0.01))) == 3  # exactly three poses
    faster = dataclasses.replace(at_1khz, drive=FirmwareConfig(feedback_rate=1000.0))
    assert stale_periods_for(faster) == 3
    assert controller_for(at_1khz, 1, ".", None, None, "remote", "x").stale_periods == 30
