"""Two hosts on one: the controller in one network namespace, the drive, the bus server and a
Zenoh router in another, joined by a veth pair (bus/netns-up.sh). CAN crosses over IP with
python-can-remote; telemetry through the router. Needs root and `ip netns`."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.bounds import CLEAN_HIL_MAX_BOUND_M, CLEAN_HIL_RMS_BOUND_M, LATENCY_TOL_S
from tests.hil_helpers import tracking_from_log

ROOT = Path(__file__).resolve().parents[1]
CTL, DRV = "rhc-test-ctl", "rhc-test-drv"


def _netns_works() -> bool:
    if os.geteuid() != 0 or shutil.which("ip") is None:
        return False
    probe = subprocess.run(["ip", "netns", "add", "rhc-test-probe"], capture_output=True)
    subprocess.run(["ip", "netns", "del", "rhc-test-probe"], capture_output=True)
    return probe.returncode == 0


pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not _netns_works(), reason="needs root and network namespaces (ip netns)")]


@pytest.fixture
def two_hosts():
    up = subprocess.run([str(ROOT / "bus" / "netns-up.sh"), CTL, DRV], capture_output=True, text=True, timeout=60)
    assert up.returncode == 0, up.stderr
    try:
        yield
    finally:
        down = subprocess.run([str(ROOT / "bus" / "netns-down.sh"), CTL, DRV], capture_output=True, text=True,
                              timeout=60)
        assert down.returncode == 0, down.stderr


def test_the_scripts_are_idempotent_and_leave_nothing_behind():
    for _ in range(2):
        up = subprocess.run([str(ROOT / "bus" / "netns-up.sh"), CTL, DRV], capture_output=True, text=True, timeout=60)
        assert up.returncode == 0 and "10.77.0.1" in up.stdout, up.stderr
    links = subprocess.run(["ip", "-n", CTL, "-o", "link", "show"], capture_output=True, text=True).stdout
    assert {line.split(":")[1].strip().split("@")[0] for line in links.splitlines()} == {"lo", f"{CTL}0"}
    for _ in range(2):
        down = subprocess.run([str(ROOT / "bus" / "netns-down.sh"), CTL, DRV], capture_output=True, text=True,
                              timeout=60)
        assert down.returncode == 0, down.stderr
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert CTL not in listed and DRV not in listed


def test_a_run_across_two_namespaces_tracks_and_its_telemetry_crosses_the_router(tmp_path, two_hosts):
    out = tmp_path / "run"
    run = subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", "run", "--netns", f"{CTL}:{DRV}", "--delay", "0.1",
                            "--duration", "16", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    try:
        client = out / "zenoh-client.json5"
        deadline = time.monotonic() + 60
        while not client.exists() and time.monotonic() < deadline and run.poll() is None:
            time.sleep(0.2)
        assert client.exists(), "the router never wrote its client config"
        time.sleep(6.0)  # the processes are up and publishing
        # the monitor, on the controller's side, sees both processes through the router
        monitor = subprocess.run(["ip", "netns", "exec", CTL, sys.executable, "-m", "rhc_hil.cli", "monitor",
                                  "--zenoh-config", str(client), "--json", "--duration", "3"],
                                 capture_output=True, text=True, timeout=60)
        stdout, stderr = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait(timeout=30)
    assert run.returncode == 0, stderr[-2000:]
    assert monitor.returncode == 0, monitor.stderr
    summary = json.loads((out / "summary.json").read_text())
    seen = json.loads(monitor.stdout)["robots"][summary["robot"]]
    assert seen["controller"]["alive"] and seen["firmware"]["alive"]
    assert summary["netns"] == [CTL, DRV]
    # the drive holds each move 0.1 s; the link and the bus server add what they add, and the
    # estimate must see at least the hold
    assert summary["latency_measured_s"] >= 0.1 - LATENCY_TOL_S
    tracking = tracking_from_log(out)
    assert tracking["rms_last10s_m"] <= CLEAN_HIL_RMS_BOUND_M
    assert tracking["max_last10s_m"] <= CLEAN_HIL_MAX_BOUND_M
    assert summary["watchdog_trips_mid_run"] == 0
