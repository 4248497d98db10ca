"""The fallback bus server (bus/remote_hub.py behind python -m rhc_hil.bus.wire_server), with
python-can-remote clients in separate OS processes: every frame arrives, in order, only where
the filters let it; a server the host stalls still queues each frame at its sender's moment;
a client that is not a CAN client gets one line."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import can
import pytest
from rhc_hil.bus.connect import free_port, start_fallback_server
from rhc_hil.bus.protocol import node_filters

# frames of nodes 1 and 2, numbered, `spacing` apart, through ReconnectingBus (which stamps
# each). A sender the host held back goes on from where it is, without catching up: a burst
# of its own would fill its node's transmit queue, which is not what the tests look at.
SENDER = """
import sys, time, can
from rhc_hil.bus.connect import ReconnectingBus
bus = ReconnectingBus("remote", sys.argv[1])
count, spacing = int(sys.argv[2]), float(sys.argv[3])
time.sleep(0.3)
due = time.monotonic()
for k in range(count):
    for ident in (0x2B, 0x4B, 0x2C):
        bus.send(can.Message(arbitration_id=ident, data=k.to_bytes(8, "little"), is_extended_id=False))
    due = max(due + spacing, time.monotonic())
    while time.monotonic() < due:
        pass
time.sleep(0.5)
bus.shutdown()
"""


def _server(tmp_path, **kwargs):
    port, report = free_port(), tmp_path / "bus.json"
    server = start_fallback_server(port, report=str(report), **kwargs)
    return server, f"127.0.0.1:{port}", report


def _drain(bus: can.BusABC) -> list[can.Message]:
    received = []
    while (msg := bus.recv(timeout=2.0)) is not None:
        received.append(msg)
    return received


def _stop(server: subprocess.Popen) -> None:
    server.send_signal(signal.SIGCONT)
    server.terminate()
    server.wait(timeout=10)


@pytest.mark.parametrize("bitrate", [500_000, None], ids=["timed", "untimed"])
def test_every_frame_arrives_in_order_and_only_where_the_filters_let_it(tmp_path, bitrate):
    server, channel, report = _server(tmp_path, bitrate=bitrate)
    node1 = can.Bus(interface="remote", channel=channel, can_filters=node_filters(1))
    everything = can.Bus(interface="remote", channel=channel)
    try:
        sender = subprocess.run([sys.executable, "-c", SENDER, channel, "1500", "0.001"], timeout=120,
                                capture_output=True, text=True)
        assert sender.returncode == 0, sender.stderr
        mine, seen = _drain(node1), _drain(everything)
    finally:
        node1.shutdown()
        everything.shutdown()
        _stop(server)
    assert {m.arbitration_id for m in mine} == {0x2B, 0x2C}  # node 2's 0x4B never reaches it
    for got, ids in ((mine, (0x2B, 0x2C)), (seen, (0x2B, 0x4B, 0x2C))):
        for ident in ids:
            numbers = [int.from_bytes(m.data, "little") for m in got if m.arbitration_id == ident]
            assert numbers == list(range(1500)), f"0x{ident:X}: {len(numbers)} of 1500, or out of order"
    if bitrate:
        figures = json.loads(report.read_text())
        assert figures["frames"] == 4500 and figures["dropped"] == 0


def test_a_stalled_server_still_queues_each_frame_at_its_senders_moment(tmp_path):
    """The server is stopped (SIGSTOP) for 0.4 s while a sender sends 3 frames every 2 ms:
    600 frames pile up unread. A 500 kbit/s wire carries them in real time (3 frames take
    0.7 ms), so queued at their senders' stamps not one is dropped from the 8-frame transmit
    queue, and they leave the wire about 2 ms apart per id. Queued when read, they would be
    one burst of 600, all but 8 dropped."""
    server, channel, report = _server(tmp_path, bitrate=500_000, tx_queue=8)
    listener = can.Bus(interface="remote", channel=channel)
    try:
        sender = subprocess.Popen([sys.executable, "-c", SENDER, channel, "600", "0.002"],
                                  stderr=subprocess.PIPE, text=True)
        time.sleep(0.9)  # the sender is up and sending
        os.kill(server.pid, signal.SIGSTOP)
        time.sleep(0.4)
        os.kill(server.pid, signal.SIGCONT)
        assert sender.wait(timeout=120) == 0, sender.stderr.read()
        received = _drain(listener)
    finally:
        listener.shutdown()
        _stop(server)
    figures = json.loads(report.read_text())
    assert figures["dropped"] == 0 and len(received) == 1800
    assert figures["admitted_late"] >= 100  # the stall was real: frames read well after their stamps
    stamps = [m.timestamp for m in received if m.arbitration_id == 0x2B]
    gaps = sorted(b - a for a, b in zip(stamps, stamps[1:], strict=False))
    # each id's frames leave the wire at the sender's spacing (2 ms, give or take the host's
    # scheduling of the sender), not at a frame time (0.25 ms) as one burst would
    assert gaps[len(gaps) // 2] >= 0.0015


# a client that opens the bus, says where it is, and then (stopped by the test) reads nothing;
# continued, it reads what waits for it and says how many of the flood's frames it got
STALLED_READER = """
import sys, can
bus = can.Bus(interface="remote", channel=sys.argv[1])
host, port = bus.socket.getsockname()[:2]
print(f"{host}:{port}", flush=True)
sys.stdin.readline()  # the test stops this process here, and continues it once the flood is over
numbers = [int.from_bytes(m.data, "little") for m in iter(lambda: bus.recv(timeout=2.0), None)
           if m.arbitration_id == 0x123]
print(len(numbers), int(numbers == sorted(numbers)), flush=True)
bus.shutdown()
"""
FLOOD = """
import sys, time, can
bus = can.Bus(interface="remote", channel=sys.argv[1])
count, rate = int(sys.argv[2]), float(sys.argv[3])
start = time.monotonic()
for k in range(count):
    bus.send(can.Message(arbitration_id=0x123, data=k.to_bytes(8, "little"), is_extended_id=False))
    if k % 100 == 99:
        time.sleep(max(0.0, start + (k + 1) / rate - time.monotonic()))
time.sleep(0.5)
bus.shutdown()
"""
FLOOD_FRAMES = 80_000  # 2 MB of WebSocket frames: past the hub's 1 MiB cap and the sockets' buffers
FLOOD_RATE = 16_000    # frames/s: two 1 Mbit/s buses' worth of 8-byte frames


def test_a_client_that_does_not_read_is_capped_and_counted_and_costs_the_others_nothing(tmp_path):
    """A client stopped (SIGSTOP) while another floods the bus: what waits for it stops at
    the hub's cap, the rest is dropped and counted under its address, and a client that reads
    gets every frame, in order. Continued, the stopped client reads the frames kept for it:
    kept and counted as dropped add up to the flood, in order, nothing lost unsaid."""
    server, channel, report = _server(tmp_path)
    stalled = subprocess.Popen([sys.executable, "-c", STALLED_READER, channel], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    reader = can.Bus(interface="remote", channel=channel)
    try:
        address = stalled.stdout.readline().strip()
        assert address, stalled.stderr.read()
        os.kill(stalled.pid, signal.SIGSTOP)
        flood = subprocess.Popen([sys.executable, "-c", FLOOD, channel, str(FLOOD_FRAMES), str(FLOOD_RATE)],
                                 stderr=subprocess.PIPE, text=True)
        numbers = [int.from_bytes(m.data, "little") for m in _drain(reader) if m.arbitration_id == 0x123]
        assert flood.wait(timeout=120) == 0, flood.stderr.read()
        os.kill(stalled.pid, signal.SIGCONT)
        kept, in_order = (int(word) for word in stalled.communicate("go\n", timeout=120)[0].split())
    finally:
        reader.shutdown()
        stalled.send_signal(signal.SIGCONT)
        if stalled.poll() is None:  # it failed before reading: nothing more to wait for
            stalled.kill()
            stalled.wait(timeout=10)
        _stop(server)
    assert numbers == list(range(FLOOD_FRAMES))  # the reader lost nothing to the stopped one
    figures = json.loads(report.read_text())
    dropped = figures["dropped_for_slow_readers_by_client"].get(address, 0)
    assert dropped > 0 and figures["dropped_for_slow_readers"] == dropped  # only the stopped client lost any
    assert kept + dropped == FLOOD_FRAMES and in_order


def test_a_client_that_is_not_a_can_client_gets_one_line(tmp_path):
    server, channel, _ = _server(tmp_path, bitrate=500_000)
    host, port = channel.split(":")
    try:
        with socket.create_connection((host, int(port)), timeout=5) as sock:
            sock.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n\r\n")
            answer = sock.recv(4096).decode()
        assert answer.startswith("HTTP/1.1 400") and "python-can's remote interface" in answer
        bus = can.Bus(interface="remote", channel=channel)  # and the server still serves
        bus.shutdown()
    finally:
        _stop(server)
