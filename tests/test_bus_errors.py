"""A missing bus or a dead peer is a one-line error, never a traceback."""

from __future__ import annotations

import subprocess
import sys
import time

from rhc_hil.bus.connect import free_port, start_fallback_server


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rhc_hil.cli", *argv], capture_output=True, text=True, timeout=60)


def test_missing_vcan_is_one_line():
    proc = _run("controller", "--interface", "socketcan", "--channel", "vcan7", "--duration", "1")
    assert proc.returncode == 2
    assert "vcan7 does not exist: run bus/vcan-up.sh" in proc.stdout + proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr


def test_unreachable_fallback_server_is_one_line():
    proc = _run("firmware", "--interface", "remote", "--channel", f"127.0.0.1:{free_port()}", "--duration", "1")
    assert proc.returncode == 2
    out = (proc.stdout + proc.stderr).strip()
    assert "cannot open CAN bus remote" in out and "Traceback" not in out and out.count("\n") == 0


def test_controller_without_firmware_reports_no_heartbeat():
    port = free_port()
    server = start_fallback_server(port)
    try:
        proc = _run("controller", "--interface", "remote", "--channel", f"127.0.0.1:{port}",
                    "--heartbeat-timeout", "1", "--duration", "1")
    finally:
        server.terminate()
        server.wait(timeout=10)
    assert proc.returncode == 2
    assert "no heartbeat from firmware node 1" in proc.stdout and "Traceback" not in proc.stdout + proc.stderr


def test_the_reconnecting_bus_is_a_python_can_bus_with_notifier_and_filters():
    import can
    from rhc_hil.bus.connect import ReconnectingBus

    port = free_port()
    server = start_fallback_server(port)
    channel = f"127.0.0.1:{port}"
    sender = can.Bus(interface="remote", channel=channel)
    bus = ReconnectingBus("remote", channel, can_filters=[{"can_id": 0x2B, "can_mask": 0x7FF}])
    try:
        assert isinstance(bus, can.BusABC)
        reader = can.BufferedReader()
        notifier = can.Notifier(bus, [reader], timeout=0.05)
        for can_id in (0x2B, 0x2D, 0x2B):
            sender.send(can.Message(arbitration_id=can_id, data=bytes(8), is_extended_id=False))
        received = []
        deadline = time.monotonic() + 5.0
        while len(received) < 2 and time.monotonic() < deadline:
            msg = reader.get_message(timeout=0.2)
            if msg is not None:
                received.append(msg.arbitration_id)
        notifier.stop()
        assert received == [0x2B, 0x2B]  # the filter let the 0x2D frame through to nobody
    finally:
        bus.shutdown()
        sender.shutdown()
        server.terminate()
        server.wait(timeout=10)
