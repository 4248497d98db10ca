"""Restarts under a key, over a real bus with separate OS processes: a controller killed and
started again, then the firmware, and tracking resumes each time without an operator. From
the bus capture, rebuilt here: no freshness value was ever sent twice under the key."""

from __future__ import annotations

import csv
import math
import signal
import subprocess
import sys
import time
from collections import defaultdict

import can
import pytest
from rhc_hil.bus.connect import free_port, start_fallback_server
from rhc_hil.bus.protocol import database
from rhc_hil.bus.record import READY as RECORDING
from rhc_hil.controller.trajectory_file import make_trajectory

from tests.hil_helpers import eight_reference, rhc_hil, wait_for_line

pytestmark = pytest.mark.slow

DRIVE_S = 9.0  # each life between restarts: the robot is back on its path within 5 s of one


def _rebuilt_freshness(capture) -> list[tuple[str, int, int]]:
    """(sender role, stream cmd, full freshness value) of every authenticator in the capture.
    An FvSync gives a stream's full value (its authenticator, which follows it, names the
    sender and carries the low 8 bits); each later authenticator of the stream carries the low
    8 bits, so its value is the next one after the previous with those bits."""
    db = database()
    by_cmd = {m.frame_id & 0x1F: m for m in db.messages}
    sync_cmd = db.get_message_by_name("FvSync").frame_id & 0x1F
    auth_roles = {m.frame_id & 0x1F: m.name[len("Auth"):] for m in db.messages if m.name.startswith("Auth")}
    current: dict[tuple[str, int], int] = {}
    syncs: dict[tuple[str, int], tuple[int, int]] = {}  # (sender, E2E counter) -> (target, value less low bits)
    values = []
    for msg in can.LogReader(str(capture)):
        cmd = msg.arbitration_id & 0x1F
        if cmd == sync_cmd:
            signals = by_cmd[cmd].decode(bytes(msg.data))
            target = int(signals["Msg"])
            sender = by_cmd[target].senders[0]  # the streams of each role are disjoint
            syncs[sender, msg.data[1] & 0x0F] = (target, int(signals["Epoch"]) << 40 | int(signals["FvHigh"]) << 8)
            continue
        if cmd not in auth_roles:
            continue
        sender = auth_roles[cmd]
        raw = int.from_bytes(msg.data, "little")
        target, link, low = raw & 0x1F, (raw >> 5) & 0x0F, (raw >> 12) & 0xFF
        if target == sync_cmd:
            stream, high = syncs.pop((sender, link))
            current[sender, stream] = high | low
            values.append((sender, stream, high | low))
            continue
        previous = current.get((sender, target))
        if previous is None:
            continue  # before its first sync in the capture
        fv = previous + ((low - previous) & 0xFF or 256)
        current[sender, target] = fv
        values.append((sender, target, fv))
    return values


def test_a_restarted_controller_or_firmware_resumes_under_a_key_and_no_freshness_value_repeats(tmp_path,
                                                                                                 monkeypatch):
    monkeypatch.setenv("RHC_HIL_STATE_DIR", str(tmp_path / "state"))
    key = tmp_path / "key"
    subprocess.run([sys.executable, "-m", "rhc_hil.cli", "keygen", "--out", str(key)], check=True, timeout=60)
    port = free_port()
    server = start_fallback_server(port)
    bus_args = ["--interface", "remote", "--channel", f"127.0.0.1:{port}", "--key", str(key)]
    capture = tmp_path / "bus.log"
    recorder = rhc_hil("record-bus", "--interface", "remote", "--channel", f"127.0.0.1:{port}", "--out", str(capture),
                       stdout=subprocess.PIPE, text=True)
    wait_for_line(recorder, RECORDING)  # the capture holds every frame from here on
    start = ",".join(f"{v:g}" for v in make_trajectory("eight").start_pose)
    firmware = [rhc_hil("firmware", *bus_args, f"--start={start}", "--no-telemetry")]
    outs = [tmp_path / f"ctrl{i}" for i in range(2)]
    controllers = [rhc_hil("controller", *bus_args, "--no-telemetry", "--out", str(outs[0]))]
    try:
        time.sleep(DRIVE_S)
        controllers[0].kill()  # no clean stop: its freshness state is what it persisted at start
        controllers[0].wait(timeout=10)
        controllers.append(rhc_hil("controller", *bus_args, "--no-telemetry", "--out", str(outs[1])))
        time.sleep(DRIVE_S)
        firmware[0].kill()
        firmware[0].wait(timeout=10)
        firmware.append(rhc_hil("firmware", *bus_args, f"--start={start}", "--no-telemetry"))
        time.sleep(DRIVE_S)
        controllers[1].send_signal(signal.SIGTERM)
        controllers[1].wait(timeout=30)
    finally:
        for proc in (*controllers, *firmware, recorder, server):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=10)
    # tracking resumed after each restart: the second controller drove with fresh,
    # authenticated poses both before and after the firmware's restart
    with (outs[1] / "log.csv").open() as handle:
        rows = [r for r in csv.DictReader(handle)]
    driven = [float(r["t"]) for r in rows if r["stale"] == "0"]
    assert driven and driven[-1] - driven[0] >= 1.5 * DRIVE_S
    gap = max(b - a for a, b in zip(driven, driven[1:], strict=False))
    assert gap < DRIVE_S  # the firmware restart held it a few seconds, not for good
    last = [r for r in rows if r["stale"] == "0" and float(r["t"]) >= driven[-1] - 3.0]
    errors = [math.dist((float(r["x"]), float(r["y"])), eight_reference(float(r["t"]) - float(r["pose_age_s"])))
              for r in last]
    assert max(errors) <= RESTART_ERROR_BOUND_M
    # no freshness value twice under the key, over three controller and firmware lives
    values = _rebuilt_freshness(capture)
    assert len(values) > 1000
    assert len(set(values)) == len(values)
    epochs = defaultdict(set)
    for sender, _, fv in values:
        epochs[sender].add(fv >> 40)
    assert all(len(e) >= 2 for e in epochs.values())  # each sender restarted at least once, with a new epoch


RESTART_ERROR_BOUND_M = 0.05
