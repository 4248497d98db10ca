"""A missing bus or a dead peer is a one-line error, never a traceback."""

from __future__ import annotations

import subprocess
import sys

from bus.connect import free_port, start_fallback_server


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
