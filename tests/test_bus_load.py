"""The load of a recorded bus: exact bits per frame, its windows, and the command's errors."""

from __future__ import annotations

import json
import subprocess
import sys

import can
import pytest
from rhc_hil.bus.load import capture_load

# a frame of known length: 0x123 with 8 x 0x55 is 112 bits, interframe space included
# (bus/wire.py's check values, which tests/test_wire.py checks against a bit-serial reference)
KNOWN = can.Message(arbitration_id=0x123, is_extended_id=False, data=bytes([0x55] * 8))
KNOWN_BITS = 112


def _frames(count: int, every_s: float, start: float = 1000.0) -> list[can.Message]:
    return [can.Message(timestamp=start + i * every_s, arbitration_id=KNOWN.arbitration_id, is_extended_id=False,
                        data=KNOWN.data) for i in range(count)]


def test_a_capture_loads_the_bus_by_its_exact_bits():
    frames = _frames(2001, 0.001)  # 1000 frames/s for 2 s
    load = capture_load(frames, 500_000)
    assert load["frames"] == 2001 and load["bits_nominal"] == 2001 * KNOWN_BITS and load["bits_data"] == 0
    frame_s = KNOWN_BITS / 500_000
    assert load["busy_s"] == pytest.approx(2001 * frame_s, rel=1e-12)
    assert load["span_s"] == pytest.approx(2.0 + frame_s, rel=1e-12)  # first bit of the first to last bit of the last
    assert load["load_pct"] == pytest.approx(100 * 2001 * frame_s / (2.0 + frame_s), rel=1e-9)
    # the full 1 s windows each hold 1000 frames: 22.4 %
    assert load["load_pct_windows"][1] == pytest.approx(100 * 1000 * frame_s, rel=1e-6)
    assert sum(load["load_pct_windows"]) / 100 == pytest.approx(load["busy_s"], rel=1e-9)
    assert load["per_id"] == {"0x123": {"frames": 2001, "bits": 2001 * KNOWN_BITS}}


def test_the_same_frames_load_a_slower_bus_more():
    frames = _frames(500, 0.004)
    assert capture_load(frames, 125_000)["load_pct"] == pytest.approx(4 * capture_load(frames, 500_000)["load_pct"],
                                                                      rel=0.01)


def test_an_fd_frame_with_brs_counts_its_data_phase_at_the_data_rate():
    fd = [can.Message(timestamp=1.0 + i * 0.01, arbitration_id=0x123, is_fd=True, bitrate_switch=True,
                      is_extended_id=False, data=bytes([0x55] * 64)) for i in range(100)]
    load = capture_load(fd, 500_000, 2_000_000)
    # 64 bytes of 0x55 with BRS: 29 nominal + 550 data bits (bus/wire.py)
    assert (load["bits_nominal"], load["bits_data"]) == (100 * 29, 100 * 550)
    assert load["busy_s"] == pytest.approx(100 * (29 / 500_000 + 550 / 2_000_000), rel=1e-12)


def _bus_load(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rhc_hil.cli", "bus-load", *argv], capture_output=True, text=True,
                          timeout=120)


def test_the_command_reads_a_candump_log_and_writes_its_figures(tmp_path):
    log = tmp_path / "capture.log"
    with can.CanutilsLogWriter(str(log), channel="vcan0") as writer:
        for msg in _frames(300, 0.002):
            writer.on_message_received(msg)
    out = tmp_path / "load.json"
    done = _bus_load(str(log), "--bitrate", "250k", "--json", str(out))
    assert done.returncode == 0, done.stderr
    assert "0x123" in done.stdout
    load = json.loads(out.read_text())
    assert load["frames"] == 300 and load["bits_nominal"] == 300 * KNOWN_BITS


@pytest.mark.parametrize("make,argv,needle", [
    (None, ["--bitrate", "500k"], "does not exist"),
    ("garbage", ["--bitrate", "500k"], "is not a log python-can reads"),
    ("empty", ["--bitrate", "500k"], "holds no CAN frames"),
    ("empty", ["--bitrate", "fast"], "bit rate"),
    ("empty", ["--bitrate", "500k", "--data-bitrate", "100k"], "is below --bitrate"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, make, argv, needle):
    log = tmp_path / "capture.log"
    if make == "garbage":
        log.write_text("this is not a candump line\n(1.0) vcan0 12G#zz\n")
    elif make == "empty":
        log.write_text("")
    done = _bus_load(str(log), *argv)
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert needle in done.stderr and len(done.stderr.strip().splitlines()) == 1, done.stderr
