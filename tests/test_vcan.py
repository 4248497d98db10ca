"""The vcan lane: SocketCAN on a real kernel (natively, or inside bus/vm/vcan-vm).

Every test here needs vcan0 and root. Where the kernel has no CAN they are skipped with
the reason; .ci/run then runs them inside the VM. Tolerances allow for the emulation:
Python runs several times slower under qemu's TCG, so HIL bounds are those of the
fallback-bus tests (2 cm, +-10 ms), which already include real timing noise, and the
waits for a process to come up are generous.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from bus.connect import vcan_exists
from bus.protocol import Decoder, Encoder, frame_id

ROOT = Path(__file__).resolve().parents[1]
HIL_RMS_BOUND_M = 0.02   # offline 5 mm plus real timing noise, as on the fallback bus
LATENCY_TOL_S = 0.010    # the issue's +-10 ms
STARTUP_S = 60.0         # how long a process may take to come up under emulation

pytestmark = [pytest.mark.vcan, pytest.mark.skipif(not vcan_exists("vcan0"),
                                                   reason="vcan0 does not exist (no SocketCAN here): "
                                                          "run bus/vcan-up.sh, or bus/vm/vcan-vm")]


def _report(name: str, summary: dict) -> None:
    """Keep the measured figures: appended to $RHC_VM_OUT/vcan-report.json inside the VM."""
    keys = ("rms_position_error_last10s_m", "latency_estimate_s", "firmware_hold_delay_s_p50",
            "latency_s_p99", "overruns", "period_jitter_us_p99", "bus_round_trip_us_p50")
    entry = {"test": name, **{k: summary.get(k) for k in keys}}
    print(json.dumps(entry))
    if os.environ.get("RHC_VM_OUT"):
        with (Path(os.environ["RHC_VM_OUT"]) / "vcan-report.json").open("a") as handle:
            handle.write(json.dumps(entry) + "\n")


def _cli(*argv: str, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", *argv], **kwargs)


def _script(name: str, *argv: str, as_user: bool = False) -> subprocess.CompletedProcess:
    cmd = [str(ROOT / "bus" / name), *argv]
    if as_user:
        cmd = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", *cmd]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60)


def _wait_for_heartbeat(channel: str = "vcan0", node: int = 1) -> None:
    bus = can.Bus(interface="socketcan", channel=channel)
    decoder = Decoder(node, accept=frozenset({"Heartbeat", "WheelState", "Encoder", "Pose", "Torques",
                                              "CmdTiming"}))
    try:
        deadline = time.monotonic() + STARTUP_S
        while time.monotonic() < deadline:
            msg = bus.recv(timeout=0.5)
            frame = decoder.decode(msg) if msg else None
            if frame and frame.name == "Heartbeat" and int(frame.signals["State"]) in (1, 2):
                return
        raise AssertionError("no READY heartbeat from the firmware")
    finally:
        bus.shutdown()


@pytest.mark.skipif(os.geteuid() != 0, reason="vcan-up.sh needs root")
def test_vcan_scripts_are_idempotent_and_say_why_they_fail():
    for _ in range(2):
        up = _script("vcan-up.sh", "vcan5", "--txqueuelen", "500")
        assert up.returncode == 0, up.stderr
    assert Path("/sys/class/net/vcan5/tx_queue_len").read_text().strip() == "500"
    for _ in range(2):
        down = _script("vcan-down.sh", "vcan5")
        assert down.returncode == 0, down.stderr
    assert not vcan_exists("vcan5")
    not_root = _script("vcan-up.sh", "vcan6", as_user=True)
    assert not_root.returncode == 1 and "must run as root" in not_root.stderr
    echo_loaded = Path("/sys/module/vcan/parameters/echo").read_text().strip() == "Y"
    if not echo_loaded:  # asking for echo=1 when vcan is loaded without it
        wrong = _script("vcan-up.sh", "vcan6", "--echo")
        assert wrong.returncode == 3 and "without echo=1" in wrong.stderr


def test_hil_over_socketcan_captured_by_candump_and_decoded_by_cantools(tmp_path):
    capture = tmp_path / "capture.log"
    with capture.open("w") as handle:
        candump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=handle)
        try:
            proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--interface", "socketcan",
                                   "--channel", "vcan0", "--delay", "0.3", "--duration", "14",
                                   "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
        finally:
            candump.terminate()
            candump.wait(timeout=10)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    _report("hil_socketcan", summary)
    assert summary["rms_position_error_last10s_m"] < HIL_RMS_BOUND_M
    assert abs(summary["latency_estimate_s"] - summary["firmware_hold_delay_s_p50"]) <= LATENCY_TOL_S
    assert sum(summary["frames_rejected"].values()) == 0
    lines = capture.read_text().splitlines()
    assert len(lines) > 1000  # ~430 frames/s for ~14 s
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                              str(ROOT / "bus" / "rhc.dbc")], input="\n".join(lines) + "\n",
                             capture_output=True, text=True, timeout=300)
    out_lines = [line for line in decoded.stdout.splitlines() if line.strip()]
    assert len(out_lines) == len(lines)
    assert not [line for line in out_lines if "Unknown frame id" in line]


def test_cansend_injections_are_rejected_counted_and_never_applied(tmp_path):
    firmware = _cli("firmware", "--interface", "socketcan", "--channel", "vcan0", "--duration", "0",
                    "--watchdog", "5", "--out", str(tmp_path))
    try:
        _wait_for_heartbeat()
        encoder = Encoder(1)
        genuine = encoder.encode("WheelCmd", LeftSpeed=2.0, RightSpeed=2.0, Seq=1)
        cmd_id = f"{frame_id('WheelCmd', 1):03X}"
        good = genuine.data.hex().upper()
        bad_crc = f"{genuine.data[0] ^ 0xFF:02X}" + good[2:]
        injections = [f"{cmd_id}#{good}",            # genuine: applied
                      f"{cmd_id}#{good}",            # the same counter again: repeated
                      f"{cmd_id}#{bad_crc}",         # wrong CRC
                      f"{cmd_id}#{good[:12]}",       # wrong DLC (6 bytes)
                      f"{(1 << 5) | 0x1F:03X}#{good}"]  # unknown id of node 1
        for frame in injections:
            subprocess.run(["cansend", "vcan0", frame], check=True, timeout=10)
            time.sleep(0.05)
        time.sleep(1.0)
    finally:
        firmware.terminate()
        firmware.wait(timeout=60)
    report = json.loads((tmp_path / "firmware.json").read_text())
    assert report["frames_rejected"] == {"repeated": 1, "crc": 1, "dlc": 1, "unknown_id": 1}
    assert report["applied_commands"] == 1  # only the genuine frame


@pytest.mark.skipif(not Path("/sys/module/vcan/parameters/echo").exists()
                    or Path("/sys/module/vcan/parameters/echo").read_text().strip() != "Y",
                    reason="netem delays vcan frames only with vcan loaded as echo=1 (bus/vm/vcan-vm --echo)")
def test_netem_latency_is_seen_by_the_controller_and_it_still_tracks(tmp_path):
    netem_s = 0.05
    subprocess.run(["tc", "qdisc", "replace", "dev", "vcan0", "root", "netem", "delay", f"{int(netem_s * 1000)}ms"],
                   check=True)
    try:
        proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--interface", "socketcan",
                               "--channel", "vcan0", "--delay", "0.1", "--duration", "14",
                               "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    finally:
        subprocess.run(["tc", "qdisc", "del", "dev", "vcan0", "root"], check=False)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    _report("netem", summary)
    # netem delays each frame once on its way out of vcan0: the command by netem_s on its
    # way to the firmware. The estimate is the firmware's hold plus that one-way time.
    expected = summary["firmware_hold_delay_s_p50"] + netem_s
    assert abs(summary["latency_estimate_s"] - expected) <= LATENCY_TOL_S
    assert summary["rms_position_error_last10s_m"] < HIL_RMS_BOUND_M
