"""Real-time loops in real processes: a run with --realtime puts the drive's, the controller's
and the sentinel's loops at SCHED_FIFO and tracks; a controller whose loop runs away (a test
flag makes each step spin past its period) goes back to normal priority within a second, and
a normal-priority loop on the same CPU keeps its periods."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from rhc_hil.bus.connect import free_port, start_fallback_server

from bench.spread import SCENARIOS
from tests.bounds import scenario_bound
from tests.hil_helpers import tracking_from_log

pytestmark = [pytest.mark.slow, pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root here")]
SPIN_AFTER_S = 2.0
CONTROLLER_S = 8.0


def test_a_realtime_run_puts_every_loop_at_sched_fifo_and_tracks(tmp_path):
    """bench.spread's realtime scenario."""
    done = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", *SCENARIOS["realtime"][1], "--no-telemetry",
                           "--no-figures", "--out", str(tmp_path)], capture_output=True, text=True, timeout=180)
    assert done.returncode == 0, done.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    controller = json.loads((tmp_path / "controller.json").read_text())["realtime"]
    firmware = json.loads((tmp_path / "firmware.json").read_text())["realtime"]
    assert controller["granted"] and firmware["granted"] and controller["asked_priority"] == 50
    assert controller["demoted_at_monotonic_s"] is None and firmware["demoted_at_monotonic_s"] is None
    assert "SCHED_FIFO 50" in (tmp_path / "sentinel.out").read_text()  # the sentinel beside them, alike
    tracking = tracking_from_log(tmp_path)
    assert tracking["rms_last10s_m"] <= scenario_bound("realtime", "rms_last10s_mm")
    assert tracking["max_last10s_m"] <= scenario_bound("realtime", "max_last10s_mm")
    assert 0.0 <= summary["latency_measured_s"] - 0.3 <= scenario_bound("realtime", "latency_error_ms")


def test_a_runaway_loop_goes_back_to_normal_priority_within_a_second_and_the_cpu_is_shared_again(tmp_path):
    port = free_port()
    server = start_fallback_server(port)
    bus = ["--interface", "remote", "--channel", f"127.0.0.1:{port}"]
    cli = [sys.executable, "-m", "rhc_hil.cli"]
    firmware = subprocess.Popen([*cli, "firmware", *bus, "--start=-0.4,0.1,0", "--no-telemetry", "--out",
                                 str(tmp_path / "fw")], stderr=subprocess.DEVNULL)
    # a plain loop at normal priority on the CPU the controller's loop takes
    sentinel = subprocess.Popen([sys.executable, "-m", "rhc_hil.sentinel", "--out", str(tmp_path / "sentinel.json")],
                                preexec_fn=lambda: os.sched_setaffinity(0, {0}))
    try:
        controller = subprocess.run([*cli, "controller", *bus, "--realtime", "20", "--cpu", "0", "--spin-after",
                                     str(SPIN_AFTER_S), "--duration", str(CONTROLLER_S), "--no-telemetry", "--out",
                                     str(tmp_path / "ctl")], capture_output=True, text=True, timeout=120)
    finally:
        sentinel.terminate()
        sentinel.wait(timeout=30)
        firmware.terminate()
        firmware.wait(timeout=30)
        server.terminate()
        server.wait(timeout=10)
    assert controller.returncode == 0, controller.stderr
    said = [line for line in controller.stderr.splitlines() if "realtime" in line]
    assert len(said) == 2 and "SCHED_FIFO 20 on CPU 0" in said[0] and "back to normal priority" in said[1], said
    summary = json.loads((tmp_path / "ctl" / "controller.json").read_text())
    demoted_at = summary["realtime"]["demoted_at_monotonic_s"]
    spinning_from = summary["start_monotonic_s"] + SPIN_AFTER_S
    # it spins from its first step at t >= 2 s: behind from that step's end, demoted 0.5 s on
    # (0.82-0.90 s after t = 2 s in 5 runs: the step's own length and the next's come in)
    assert demoted_at is not None and 0.5 <= demoted_at - spinning_from <= 1.0, (demoted_at, spinning_from)
    # the plain loop beside it on CPU 0 kept its periods (0 overruns of about 90 in 5 runs).
    # Not the proof of the demotion, which is the line and its time above: a Python loop that
    # spins still gives the CPU up at each hand-over of the GIL to its bus reader (every
    # ~10 ms), with the demotion or without it (measured alike with the demotion removed)
    host = json.loads((tmp_path / "sentinel.json").read_text())
    assert host["periods"] >= 50 and host["overruns"] <= 0.05 * host["periods"], host
