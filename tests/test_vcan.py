"""The same HIL over SocketCAN on vcan0, where the kernel has it (bus/vcan-up.sh)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from bus.connect import vcan_exists

pytestmark = [pytest.mark.vcan, pytest.mark.skipif(not vcan_exists("vcan0"),
                                                   reason="vcan0 does not exist (no SocketCAN here): "
                                                          "run bus/vcan-up.sh")]


def test_hil_over_socketcan_vcan0(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run",
                           "--interface", "socketcan", "--channel", "vcan0", "--delay", "0.3",
                           "--duration", "12", "--out", str(tmp_path)], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    # 2 cm: the offline 5 mm bound plus real timing noise, as on the fallback bus.
    assert summary["rms_position_error_last10s_m"] < 0.02
    assert sum(summary["frames_rejected"].values()) == 0
