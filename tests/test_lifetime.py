"""A run killed outright (SIGKILL) leaves nothing running: its drive, controller, sentinel and
bus server get SIGTERM from the kernel and stop as on Ctrl-C."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest

from tests.hil_helpers import processes_mentioning, rhc_hil

pytestmark = pytest.mark.slow


def test_a_run_killed_with_sigkill_leaves_no_process_behind(tmp_path):
    out = tmp_path / "run"
    run = rhc_hil("run", "--duration", "60", "--bitrate", "500k", "--no-telemetry", "--out", str(out),
                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    log = out / "log.csv"
    while time.monotonic() < deadline and not (log.exists() and log.stat().st_size):  # rows: it is driving
        time.sleep(0.2)
    children = [pid for pid in processes_mentioning(str(out)) if pid != run.pid]
    # the sentinel, the bus server (its report is in OUT), the drive and the controller
    assert len(children) >= 4, children
    run.send_signal(signal.SIGKILL)
    run.wait(timeout=10)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and processes_mentioning(str(out)):
        time.sleep(0.2)
    left = processes_mentioning(str(out))
    for pid in left:  # so that a failure here does not load the tests after it
        os.kill(pid, signal.SIGKILL)
    assert not left
    assert (out / "firmware.json").exists()  # the drive stopped as on Ctrl-C: braked, and reported
