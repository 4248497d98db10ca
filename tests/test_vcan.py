"""The vcan lane: SocketCAN on a real kernel (natively, or inside bus/vm/vcan-vm).

Every test here needs vcan0 and root. Where the kernel has no CAN they are skipped with
the reason; .ci/run then runs them inside the VM. Natively the bounds are those of the
fallback-bus tests (2 cm, +-10 ms). Under qemu's TCG Python runs 25-35x slower, so there
the bounds below are wider, each with the figures it comes from, and the waits for a
process to come up are long.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest
from rhc_hil.bus.connect import RECONNECT_RETRY_S, vcan_exists
from rhc_hil.bus.load import capture_load
from rhc_hil.bus.protocol import STATE_NAMES, Decoder, Encoder, frame_id, wrapped_time

from rhc_hil.runtime.periods import overrun_fraction
from tests.bounds import EMULATED, LATENCY_ABOVE_TOL_S, LATENCY_TOL_S, STARVED_OVERRUN_FRACTION, VM_HIL_RMS_BOUND_M
from tests.fault_checks import assert_nothing_unsafe

ROOT = Path(__file__).resolve().parents[1]
# How long a process may take to come up. Under emulation the imports alone take 10-30 s
# per process, and a loaded CI host once took more than 60 s to bring up the controller.
STARTUP_S = 180.0 if EMULATED else 30.0
# Inside bus/vm/vcan-vm every process shares two emulated CPUs, and decoding 400 feedback
# frames/s in Python alone takes more than one of them. Floating point is emulated too: a
# controller step takes 12-19 ms there (0.5 ms natively). So the HIL runs there turn Zenoh
# telemetry off (tested on the fallback bus), run the firmware's loop at 100 Hz, not 500
# (it tracks alike: 0.59 mm RMS at 100 and 200 Hz, `rhc-hil run --delay 0.3 --duration 22
# --no-telemetry --feedback-rate 25 --firmware-rate N`), and send feedback at 25 Hz, not
# 100 (poses up to 40 ms old instead of 10).
LIGHT = ["--no-telemetry", "--feedback-rate", "25"] if EMULATED else []
LIGHT_RUN = [*LIGHT, "--firmware-rate", "100"] if EMULATED else []
LIGHT_FIRMWARE = [*LIGHT, "--rate", "100"] if EMULATED else ["--no-telemetry"]


def _starved(summary: dict) -> bool:
    """True inside the VM when the controller overran more than STARVED_OVERRUN_FRACTION of its periods."""
    return EMULATED and (overrun_fraction(summary["periods"], summary["overruns"]) or 0.0) > STARVED_OVERRUN_FRACTION


def _skip_if_starved(summary: dict) -> None:
    if _starved(summary):
        pytest.skip(f"the VM was starved of CPU ({summary['overruns']} of {summary['periods']} periods "
                    f"overran): tracking {summary.get('rms_position_error_last10s_m', float('nan')) * 100:.1f} cm "
                    "and the latency's upper bound not judged; the checks that hold regardless passed")


def _assert_latency_seen(summary: dict, expected_s: float, python_hops: int = 1) -> None:
    """The controller's estimate against the latency on the path: at most LATENCY_TOL_S below;
    above, at most LATENCY_ABOVE_TOL_S plus, for each Python process the frame must pass
    through, the wake-up lateness p99 that the bare sentinel beside the run measured (that
    one only when the run was not starved)."""
    assert summary["latency_measured_s"] - expected_s >= -LATENCY_TOL_S
    if not _starved(summary):
        allowance = LATENCY_ABOVE_TOL_S + python_hops * summary["host"]["lateness_s_p99"]
        assert summary["latency_measured_s"] - expected_s <= allowance


def _assert_tracks(summary: dict) -> None:
    """Tracking within VM_HIL_RMS_BOUND_M over the last 10 s, unless the VM was starved (skipped)."""
    _skip_if_starved(summary)
    assert summary["rms_position_error_last10s_m"] < VM_HIL_RMS_BOUND_M

pytestmark = [pytest.mark.vcan, pytest.mark.skipif(not vcan_exists("vcan0"),
                                                   reason="vcan0 does not exist (no SocketCAN here): "
                                                          "run bus/vcan-up.sh, or bus/vm/vcan-vm")]


def _report(name: str, summary: dict) -> None:
    """Keep the measured figures: appended to $RHC_VM_OUT/vcan-report.json inside the VM."""
    keys = ("rms_position_error_last10s_m", "delay_s", "firmware_hold_delay_s_p50",
            "latency_s_p99", "periods", "overruns", "period_jitter_us_p99", "report_delay_us_p50",
            "latency_measured_s", "host",
            "gateway_lateness_us_p50", "bus_outages", "bus_reconnects", "frames_lost", "frames_rejected",
            "watchdog_events", "bus_load")
    entry = {"test": name, **{k: summary[k] for k in keys if k in summary}}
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


def _wait_for_heartbeat(channel: str = "vcan0", node: int = 1, states: tuple[str, ...] = ("READY", "RUNNING")) -> None:
    """Block until the firmware's heartbeat shows one of `states` (RUNNING: a controller drives it)."""
    bus = can.Bus(interface="socketcan", channel=channel)
    decoder = Decoder(node, accept=frozenset({"Heartbeat", "WheelState", "Encoder", "Pose", "PoseTime", "Torques",
                                              "CmdTiming", "ClockEcho"}))
    try:
        deadline = time.monotonic() + STARTUP_S
        while time.monotonic() < deadline:
            msg = bus.recv(timeout=0.5)
            frame = decoder.decode(msg) if msg else None
            if frame and frame.name == "Heartbeat" and STATE_NAMES.get(int(frame.signals["State"])) in states:
                return
        raise AssertionError(f"no {'/'.join(states)} heartbeat from the firmware")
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


# the bit rate canbusload and bus/load.py both assume for vcan0 (which has none): low enough
# that the robot's frames load it by tens of %, where a point of difference shows
LOAD_BITRATE = 50_000


class CanbusloadReader(threading.Thread):
    """Each line `canbusload -e vcan0@B` prints, with the monotonic instant it came."""

    def __init__(self, proc: subprocess.Popen) -> None:
        super().__init__(daemon=True)
        self.proc, self.lines = proc, []

    def run(self) -> None:
        for line in self.proc.stdout:
            self.lines.append((time.monotonic(), line))

    def counts(self) -> list[tuple[float, int, int, int]]:
        """(seconds since the line before, frames, bits, printed load %) of each interface line."""
        counts, before = [], None
        for at, line in self.lines:
            fields = line.split()
            if len(fields) >= 5 and fields[0].startswith("vcan0@") and fields[4].endswith("%"):
                if before is not None:
                    counts.append((at - before, int(fields[1]), int(fields[2]), int(fields[4].rstrip("%"))))
                before = at
        return counts


def assert_load_agrees_with_canbusload(capture: Path, reader: CanbusloadReader) -> dict:
    """bus/load.py on candump's capture against can-utils' canbusload -e (exact stuffing) beside
    it on vcan0: the bits per frame within 1 %, and the median 1 s load within 2 points.
    canbusload counts each second on an alarm that a starved VM delivers late (ci16: its
    printed median 28 % against our 26.5 %, with the same 119.3 bits per frame); so its bits of
    each line are taken over the time that line really covered, as its reader saw it."""
    ours = capture_load(can.LogReader(str(capture)), LOAD_BITRATE)
    lines = [line for line in reader.counts() if line[1] > 0]
    assert len(lines) >= 8, reader.lines[-20:]
    steady = lines[1:-1]  # the first and last seconds of traffic are partial
    theirs_bits_per_frame = sum(b for _, _, b, _ in steady) / sum(f for _, f, _, _ in steady)
    ours_bits_per_frame = ours["bits_nominal"] / ours["frames"]
    theirs_p50 = statistics.median(100.0 * b / (LOAD_BITRATE * dt) for dt, _, b, _ in steady)
    ours_p50 = statistics.median(ours["load_pct_windows"][1:-1])
    figures = {"canbusload_bits_per_frame": theirs_bits_per_frame, "bits_per_frame": ours_bits_per_frame,
               "canbusload_load_pct_p50": theirs_p50, "load_pct_p50": ours_p50,
               "canbusload_printed_pct_p50": statistics.median(p for _, _, _, p in steady),
               "canbusload_interval_s_p50": statistics.median(dt for dt, _, _, _ in steady), "bitrate": LOAD_BITRATE}
    assert ours_bits_per_frame == pytest.approx(theirs_bits_per_frame, rel=0.01), figures
    assert abs(ours_p50 - theirs_p50) <= 2.0, figures
    return figures


def test_hil_over_socketcan_captured_by_candump_and_decoded_by_cantools(tmp_path):
    capture = tmp_path / "capture.log"
    with capture.open("w") as handle:
        # a 1 MiB socket buffer, so that a starved VM does not drop frames from the capture
        candump = subprocess.Popen(["candump", "-L", "-r", str(1 << 20), "vcan0"], stdout=handle)
        canbusload = subprocess.Popen(["canbusload", "-e", f"vcan0@{LOAD_BITRATE}"], stdout=subprocess.PIPE,
                                      text=True)
        reader = CanbusloadReader(canbusload)
        reader.start()
        try:
            proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--interface", "socketcan",
                                   "--channel", "vcan0", "--delay", "0.3", "--duration", "14",
                                   "--out", str(tmp_path), *LIGHT_RUN], capture_output=True, text=True, timeout=600)
        finally:
            candump.terminate()
            candump.wait(timeout=10)
            canbusload.terminate()
            canbusload.wait(timeout=10)
            reader.join(timeout=10)
    assert proc.returncode == 0, proc.stderr
    load = assert_load_agrees_with_canbusload(capture, reader)
    summary = json.loads((tmp_path / "summary.json").read_text())
    _report("hil_socketcan", {**summary, "bus_load": load})
    # no latency injected on the bus: the estimate is the hold plus the bus's own time
    _assert_latency_seen(summary, summary["firmware_hold_delay_s_p50"])
    assert sum(summary["frames_rejected"].values()) == 0, (summary["frames_rejected"], summary["frames_lost"])
    lines = capture.read_text().splitlines()
    assert len(lines) > 1000  # ~430 frames/s for ~14 s
    decoded = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                              str(ROOT / "bus" / "rhc.dbc")], input="\n".join(lines) + "\n",
                             capture_output=True, text=True, timeout=300)
    out_lines = [line for line in decoded.stdout.splitlines() if line.strip()]
    assert len(out_lines) == len(lines)
    assert not [line for line in out_lines if "Unknown frame id" in line]
    _assert_tracks(summary)


def test_cansend_injections_are_rejected_counted_and_never_applied(tmp_path):
    firmware = _cli("firmware", "--interface", "socketcan", "--channel", "vcan0", "--duration", "0",
                    "--watchdog", "5", "--out", str(tmp_path))
    try:
        _wait_for_heartbeat()
        encoder = Encoder(1)
        # one move, to act at once (the firmware and this test share the VM's CLOCK_MONOTONIC)
        genuine = encoder.encode("WheelCmd", Plan=0, Remaining=0, LeftSpeed=2.0, RightSpeed=2.0,
                                 ActAt=wrapped_time(time.monotonic()))
        cmd_id = f"{frame_id('WheelCmd', 1):03X}"
        good = genuine.data.hex().upper()
        bad_crc = f"{genuine.data[0] ^ 0xFF:02X}" + good[2:]
        injections = [f"{cmd_id}#{good}",            # genuine: applied
                      f"{cmd_id}#{good}",            # the same counter again: repeated
                      f"{cmd_id}#{bad_crc}",         # wrong CRC
                      f"{cmd_id}#{good[:12]}",       # wrong DLC (6 bytes)
                      f"{(1 << 5) | 0x1B:03X}#{good}"]  # unknown id of node 1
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
                               "--out", str(tmp_path), *LIGHT_RUN], capture_output=True, text=True, timeout=600)
    finally:
        subprocess.run(["tc", "qdisc", "del", "dev", "vcan0", "root"], check=False)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    _report("netem", summary)
    # netem delays each frame once on its way out of vcan0: the command by netem_s on its
    # way to the firmware. The estimate is the firmware's hold plus that one-way time.
    expected = summary["firmware_hold_delay_s_p50"] + netem_s
    _assert_latency_seen(summary, expected)
    _assert_tracks(summary)


@pytest.mark.skipif(os.geteuid() != 0, reason="vcan-up.sh needs root")
def test_gateway_between_two_vcan_channels(tmp_path):
    """`rhc-hil run --gateway` over vcan0 <-> vcan1. Tracking under a gateway is asserted on the
    fallback bus (tests/test_faults.py, tests/test_injection.py); here, where five processes
    share an emulated 2-CPU VM, the claims are the gateway's: it forwards between two
    SocketCAN channels, its delay is what the controller measures, its corruption is caught."""
    up = _script("vcan-up.sh", "vcan1")
    assert up.returncode == 0, up.stderr
    gateway_delay_s = 0.1
    capture = tmp_path / "capture.log"
    try:
        with capture.open("w") as handle:
            candump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=handle)
            try:
                proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--interface", "socketcan",
                                       "--channel", "vcan0", "--delay", "0", "--duration", "14",
                                       "--out", str(tmp_path), "--no-telemetry", *LIGHT_RUN,
                                       "--gateway", f"--fwd-delay {gateway_delay_s} --fwd-corrupt 5 --seed 2"],
                                      capture_output=True, text=True, timeout=600)
            finally:
                candump.terminate()
                candump.wait(timeout=10)
    finally:
        _script("vcan-down.sh", "vcan1")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    gateway, firmware = summary["gateway"], summary["firmware"]
    _report("gateway_vcan", {**summary, "gateway_lateness_us_p50": gateway["a_to_b"]["added_latency_us_p50"]})
    # the estimate is the firmware's hold, plus the gateway's delay and its own lateness in
    # releasing frames, which it measures (both far larger under emulation than natively)
    expected = firmware["hold_delay_s_p50"] + gateway_delay_s + gateway["a_to_b"]["added_latency_us_p50"] * 1e-6
    # Under emulation the two Python hops (gateway, firmware) each wait to be scheduled
    # (measured 13.5 ms over `expected` in a quiet VM, 41 ms in one loaded by other work)
    _assert_latency_seen(summary, expected, python_hops=2)
    assert firmware["frames_rejected"].get("crc", 0) == gateway["a_to_b"]["corrupted"] > 0
    # candump's socket can overflow in a starved VM: the capture is not reconciled frame for frame
    assert_nothing_unsafe(capture, firmware, summary, expect_stop=False, host=summary["host"], whole_capture=False)
    _skip_if_starved(summary)  # the latency's upper bound was not judged: say so


def test_vcan_down_and_up_watchdog_stops_and_everything_reconnects(tmp_path):
    bus = ["--interface", "socketcan", "--channel", "vcan0"]
    capture = tmp_path / "capture.log"
    recorder = _cli("record-bus", *bus, "--out", str(capture))
    firmware = _cli("firmware", *bus, "--start=-0.4,0.1,0", *LIGHT_FIRMWARE, "--out", str(tmp_path / "fw"))
    sentinel = subprocess.Popen([sys.executable, "-m", "rhc_hil.sentinel", "--out", str(tmp_path / "sentinel.json")])
    controller = None
    try:
        _wait_for_heartbeat()
        controller = _cli("controller", *bus, "--trajectory", "eight", "--no-telemetry", "--initial-delay", "0",
                          "--out", str(tmp_path / "ctl"))
        _wait_for_heartbeat(states=("RUNNING",))  # the controller takes long to start under emulation
        time.sleep(8.0)
        subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True, timeout=10)
        time.sleep(2.0)
        # the controller is held while the bus comes back, so that the recorder, which
        # reopens its socket up to retry_s later than the others, sees the still wheels
        # before the commands return (otherwise which reconnects first is a race)
        controller.send_signal(signal.SIGSTOP)
        subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True, timeout=10)
        _wait_for_heartbeat(states=tuple(STATE_NAMES.values()))
        time.sleep(4 * RECONNECT_RETRY_S)
        controller.send_signal(signal.SIGCONT)
        time.sleep(12.0)
    finally:
        subprocess.run(["ip", "link", "set", "vcan0", "up"], check=False, timeout=10)
        if controller is not None:
            controller.send_signal(signal.SIGCONT)
        for proc in (controller, firmware, recorder, sentinel):
            if proc is not None:
                proc.terminate()
                proc.wait(timeout=120)
    fw = json.loads((tmp_path / "fw" / "firmware.json").read_text())
    ctl = json.loads((tmp_path / "ctl" / "controller.json").read_text())
    _report("vcan_down_up", {**ctl, "watchdog_events": fw["watchdog_events"]})
    assert ctl["bus_outages"] >= 1 and ctl["bus_reconnects"] >= 1
    # the first watchdog trip is the outage; valid commands after it put the firmware back
    # to RUNNING (a later trip is the end of the test: the controller is stopped first)
    assert fw["watchdog_events"] and fw["watchdog_events"][0]["resumed_at_s"] is not None
    host = json.loads((tmp_path / "sentinel.json").read_text())
    assert_nothing_unsafe(capture, fw, ctl, expect_stop=True, host=host, whole_capture=False)


def test_a_keyed_firmware_on_socketcan_takes_an_authenticated_move_and_none_of_a_forger(tmp_path, monkeypatch):
    from rhc_hil.bus.keys import Security, load_keyring
    from rhc_hil.bus.protocol import FAULT_INTRUSION

    monkeypatch.setenv("RHC_HIL_STATE_DIR", str(tmp_path / "state"))
    key = tmp_path / "key"
    subprocess.run([sys.executable, "-m", "rhc_hil.cli", "keygen", "--out", str(key)], check=True, timeout=STARTUP_S)
    socketcan = ["--interface", "socketcan", "--channel", "vcan0"]
    firmware = _cli("firmware", *socketcan, "--key", str(key), "--watchdog", "5", *LIGHT_FIRMWARE,
                    "--out", str(tmp_path))
    try:
        _wait_for_heartbeat()
        # the genuine controller: this test, with the key, a move every 0.1 s (its first after
        # an FvSync), while the forger, a process of its own, sends guessed MACs beside it
        genuine = Security(load_keyring(str(key)), 1, "Controller", frozenset())
        encoder = Encoder(1, genuine.authenticator)
        bus = can.Bus(interface="socketcan", channel="vcan0")
        forger = _cli("attack", "forge", *socketcan, "--after", "1", "--duration", "3", "--rate", "300",
                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        sent = 0
        try:
            while forger.poll() is None:
                now = time.monotonic()
                for frame in encoder.frames("WheelCmd", now, Plan=sent % 16, Remaining=0, LeftSpeed=2.0,
                                            RightSpeed=2.0, ActAt=wrapped_time(now)):
                    bus.send(frame)
                sent += 1
                time.sleep(0.1)
        finally:
            bus.shutdown()
        assert forger.returncode == 0, forger.stderr.read()
        time.sleep(1.0)
    finally:
        firmware.terminate()
        firmware.wait(timeout=STARTUP_S)
    report = json.loads((tmp_path / "firmware.json").read_text())
    verified = report["authentication"]["verified"]["WheelCmd"]
    assert 1 <= verified <= sent and report["applied_commands"] <= verified  # nothing of the forger's
    refused = report["refusals_by_cause"]  # forged MACs, and genuine moves they pushed out of pairing
    assert refused.get("mac", 0) >= 1 and refused.get("mac", 0) + refused.get("evicted", 0) >= 8, refused
    assert report["final_state"] == "ESTOP" and report["faults"] & FAULT_INTRUSION  # the default: stop


def test_a_keyed_firmware_on_socketcan_takes_every_genuine_move_under_a_rogue_a_flood_and_a_replay(tmp_path,
                                                                                                  monkeypatch):
    """The attacks of tests/test_attacks.py at once on vcan0, each its own process, against a
    keyed drive under --on-intrusion count: every genuine move that reached the drive
    verifies, nothing of theirs does. The rates are below the fallback-bus tests' (rogue
    40/s, flood 100/s) because inside the VM the drive's Python decodes each frame 25-35x
    slower. A starved drive there reads a frame and its authenticator up to half a second
    apart; they pair because the pairing goes by when each reached the socket
    (tests/test_stalled_reader.py). A drive further behind than its socket's queue loses
    frames in the kernel, before its checks: the kernel counts them, and each costs at most
    one genuine move. So does a move that this test, starved too, sent with more than
    PAIR_WINDOW_S between its frame and its authenticator: no receiver should pair those."""
    from rhc_hil.bus.keys import Security, load_keyring
    from rhc_hil.bus.secoc import PAIR_WINDOW_S

    monkeypatch.setenv("RHC_HIL_STATE_DIR", str(tmp_path / "state"))
    key = tmp_path / "key"
    subprocess.run([sys.executable, "-m", "rhc_hil.cli", "keygen", "--out", str(key)], check=True, timeout=STARTUP_S)
    socketcan = ["--interface", "socketcan", "--channel", "vcan0"]
    # the watchdog outlasts the wait for the drive to read the last moves, below
    firmware = _cli("firmware", *socketcan, "--key", str(key), "--on-intrusion", "count", "--watchdog", "20",
                    *LIGHT_FIRMWARE, "--out", str(tmp_path))
    recording = tmp_path / "genuine.log"
    attackers: list[subprocess.Popen] = []
    try:
        _wait_for_heartbeat()
        genuine = Security(load_keyring(str(key)), 1, "Controller", frozenset())
        encoder = Encoder(1, genuine.authenticator)
        bus = can.Bus(interface="socketcan", channel="vcan0")
        logger = can.Logger(str(recording))
        sent = 0
        split = 0  # moves whose frame and authenticator this starved sender sent too far apart

        def move(record: bool) -> None:
            nonlocal sent, split
            now = time.monotonic()
            *sync, frame, tag = encoder.frames("WheelCmd", now, Plan=sent % 16, Remaining=0, LeftSpeed=2.0,
                                               RightSpeed=2.0, ActAt=wrapped_time(now))
            for msg in sync:
                bus.send(msg)
            began = time.monotonic()
            bus.send(frame)
            bus.send(tag)
            split += time.monotonic() - began > PAIR_WINDOW_S  # the drive rightly pairs neither
            if record:
                for msg in (*sync, frame, tag):
                    msg.timestamp = time.time()
                    logger(msg)
            sent += 1
            time.sleep(0.1)

        try:
            for _ in range(30):  # 3 s of genuine moves alone: the recording the replay plays back
                move(record=True)
            logger.stop()
            attackers = [_cli("attack", kind, *socketcan, "--after", "1", "--duration", "4", *extra,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                         for kind, extra in (("rogue", ["--rate", "40"]), ("flood", ["--rate", "100"]),
                                             ("replay", ["--log", str(recording)]))]
            deadline = time.monotonic() + STARTUP_S
            while any(a.poll() is None for a in attackers) and time.monotonic() < deadline:
                move(record=False)
            for _ in range(10):
                move(record=False)
        finally:
            bus.shutdown()
        for attacker in attackers:
            assert attacker.wait(timeout=STARTUP_S) == 0, attacker.stderr.read()
        reports = [json.loads(a.stdout.read().splitlines()[-1]) for a in attackers]
        assert all(r["attacks"] > 0 for r in reports), reports
        # a starved VM's drive may read its socket seconds late (read_lag_s_max 4.2 s in a
        # run beside two busy loops on the host): give it time to read the last genuine moves
        time.sleep(10.0 if EMULATED else 1.0)
    finally:
        for attacker in attackers:
            if attacker.poll() is None:
                attacker.kill()
        firmware.terminate()
        firmware.wait(timeout=STARTUP_S)
    report = json.loads((tmp_path / "firmware.json").read_text())
    why = json.dumps({"sent": sent, "split": split, "attackers": reports, "authentication": report["authentication"],
                      "refusals": report["refusals_by_cause"], "dropped_by_kernel": report["frames_dropped_by_kernel"],
                      "seen": report["frames_seen"], "loop_gap_max_s": report["loop_gap_max_s"],
                      "read_lag_s_max": report["read_lag_s_max"]})
    dropped = report["frames_dropped_by_kernel"]
    assert dropped is not None, why  # SocketCAN: the kernel says what its full queue dropped
    verified = report["authentication"]["verified"]["WheelCmd"]
    assert sent - dropped - split <= verified <= sent, why  # every genuine move that reached it, nothing else
    assert report["applied_commands"] <= sent
    assert report["refusals_by_cause"].get("mac", 0) >= 8  # the rogue's guessed MACs, counted
    assert report["intrusion"] and report["intrusion"]["policy"] == "count"
    assert report["final_state"] == "RUNNING"  # count: it kept driving on the genuine moves


def test_vcan_at_mtu_72_carries_the_fd_variant_both_ways(tmp_path):
    """The FD variant on SocketCAN: vcan0 at mtu 72 (bus/vcan-up.sh --fd), a drive with --fd.
    Its pose arrives as 16-byte PoseSample FD frames with bit rate switching, and it takes
    every FD move this test (the controller's side) sends."""
    up = _script("vcan-up.sh", "vcan0", "--fd")
    assert up.returncode == 0 and "mtu 72" in up.stdout, up.stderr
    firmware = _cli("firmware", "--interface", "socketcan", "--channel", "vcan0", "--fd", "--watchdog", "5",
                    *LIGHT_FIRMWARE, "--out", str(tmp_path))
    bus = can.Bus(interface="socketcan", channel="vcan0", fd=True)
    try:
        decoder = Decoder(1, accept=frozenset({"Heartbeat", "PoseSample", "WheelState", "Encoder", "Torques",
                                               "CmdTiming"}), fd=True)
        encoder = Encoder(1, fd=True)
        deadline, samples, sent, fd_frames = time.monotonic() + STARTUP_S, 0, 0, 0
        while time.monotonic() < deadline and (samples < 20 or sent < 5):
            msg = bus.recv(timeout=0.5)
            if msg is None:
                continue
            fd_frames += msg.is_fd and msg.bitrate_switch
            frame = decoder.decode(msg)
            samples += frame is not None and frame.name == "PoseSample" and len(msg.data) == 16
            if frame is not None and frame.name == "Heartbeat" and sent < 20:
                now = time.monotonic()  # one FD move per heartbeat, to act at once
                bus.send(encoder.encode("WheelCmd", Plan=sent % 16, Remaining=0, LeftSpeed=1.0, RightSpeed=1.0,
                                        ActAt=wrapped_time(now)))
                sent += 1
        assert samples >= 20, f"{samples} PoseSample frames in {STARTUP_S:.0f} s"
        assert fd_frames >= samples
    finally:
        bus.shutdown()
        firmware.terminate()
        firmware.wait(timeout=STARTUP_S)
    report = json.loads((tmp_path / "firmware.json").read_text())
    assert report["frames_received"].get("WheelCmd", 0) == sent >= 5
    assert report["frames_sent"].get("PoseSample", 0) >= 20 and "Pose" not in report["frames_sent"]


def test_the_c_controller_on_socketcan_tracks_within_the_python_bound(tmp_path):
    """rhc-controller (the controller process in C) against the Python firmware on vcan0, D =
    0.3 s: tracking within the Python controller's bound in this lane, the latency estimate
    within the same tolerance, and no frame refused on either side. `rhc-hil run --controller c`
    builds it first where it is not built yet (.ci/run builds it outside the VM)."""
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--controller", "c", "--interface", "socketcan",
                           "--channel", "vcan0", "--delay", "0.3", "--duration", "14", "--out", str(tmp_path),
                           *LIGHT_RUN], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr + proc.stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    _report("c_controller_socketcan", summary)
    assert summary["solver"] == "c-controller"
    _assert_latency_seen(summary, summary["firmware_hold_delay_s_p50"])
    assert sum(summary["frames_rejected"].values()) == 0
    assert sum(summary["firmware"]["frames_rejected"].values()) == 0
    _assert_tracks(summary)


def test_base_node_402_drives_the_cia402_drive_on_socketcan():
    """python-canopen's master drives the CiA 402 drive process on vcan0 (SYNC from the
    kernel's broadcast manager) through the same session and checks as on the fallback bus
    (tests/test_cia402.py): power states, a refused mapping, CSV following, a quick stop within
    v^2 / 2a and lost SYNC to FAULT with its EMCY."""
    from tests.test_cia402 import CHECKS, base_node_402_session

    firmware = ("--rate", "100") if EMULATED else ()
    facts = base_node_402_session("socketcan", "vcan0", firmware, startup_s=STARTUP_S)
    for check in CHECKS:
        check(facts)
