"""The bit-timed bus: exact frame lengths (against check values and an independent bit-serial
reference), arbitration, transmit queues and the load counts; then the wire server across
OS processes."""

from __future__ import annotations

import json
import subprocess
import sys

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rhc_hil.bus.arbiter import Arbiter, arbitration_key
from rhc_hil.bus.connect import free_port, start_fallback_server
from rhc_hil.bus.wire import crc15, frame_bits, stuff_bits

# (id, extended, data) -> bits with the interframe space, worked by hand from ISO 11898-1
CHECK_VALUES = [
    (0x000, False, b"", 53),
    (0x000, False, bytes(8), 127),
    (0x7FF, False, b"\xff" * 8, 126),
    (0x123, False, b"\x55" * 8, 112),
    (0x123, False, b"", 48),
    (0x12345678, True, bytes(8), 145),
    (0x00000000, True, bytes(8), 150),
]


def _msg(ident: int, data: bytes = bytes(8), extended: bool = False, **kw) -> can.Message:
    return can.Message(arbitration_id=ident, data=data, is_extended_id=extended, **kw)


@pytest.mark.parametrize("ident,extended,data,bits", CHECK_VALUES)
def test_classic_frames_have_their_worked_lengths(ident, extended, data, bits):
    assert frame_bits(_msg(ident, data, extended)).total == bits


def test_an_fd_frame_of_64_bytes_with_brs_splits_its_bits_between_the_two_rates():
    bits = frame_bits(_msg(0x123, b"\x55" * 64, is_fd=True, bitrate_switch=True))
    # 67 + 8 * 64 before stuffing (CRC-21, 7 fixed stuff bits); 0x55 bytes take no dynamic ones
    assert bits.total == 579 and bits.nominal == 29
    assert bits.seconds(500e3, 2e6) == pytest.approx(29 / 500e3 + 550 / 2e6)
    no_switch = frame_bits(_msg(0x123, b"\x55" * 64, is_fd=True, bitrate_switch=False))
    assert no_switch.total == 579 and no_switch.data == 0


def _reference_crc15(bits: str) -> int:
    crc = 0
    for bit in bits:
        feedback = int(bit) ^ (crc >> 14 & 1)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= 0x4599
    return crc


def _reference_stuffing(bits: str) -> list[int]:
    """Bit by bit, as a transmitter stuffs: the positions after which a stuff bit goes."""
    positions, run, last = [], 0, None
    for index, bit in enumerate(bits):
        run = run + 1 if bit == last else 1
        last = bit
        if run == 5:
            positions.append(index)
            last, run = ("1" if bit == "0" else "0"), 1
    return positions


runs = st.lists(st.tuples(st.sampled_from("01"), st.integers(1, 12)), max_size=30)


@settings(max_examples=400, deadline=None)
@given(runs)
def test_stuffing_and_the_crc_agree_with_a_bit_serial_reference(pieces):
    bits = "".join(bit * n for bit, n in pieces)
    positions = _reference_stuffing(bits)
    count, _, last = stuff_bits(bits)
    assert count == len(positions) and last == (bool(positions) and positions[-1] == len(bits) - 1)
    head = len(bits) // 3  # carried across a split, as a frame's stuffing is across BRS
    first, state, _ = stuff_bits(bits[:head])
    assert first + stuff_bits(bits[head:], state)[0] == len(positions)
    assert crc15(bits) == _reference_crc15(bits)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_a_classic_frame_lies_between_its_unstuffed_and_worst_stuffed_lengths(ident, data):
    n = len(data)
    assert 47 + 8 * n <= frame_bits(_msg(ident, data)).total <= 55 + 10 * n


def test_arbitration_the_lowest_id_wins_and_a_base_frame_beats_an_extended_one():
    assert arbitration_key(_msg(0x100)) < arbitration_key(_msg(0x101))
    assert arbitration_key(_msg(0x100)) < arbitration_key(_msg(0x100 << 18, extended=True))
    assert arbitration_key(_msg(0x0FF << 18 | 0x3FFFF, extended=True)) < arbitration_key(_msg(0x100))
    assert arbitration_key(_msg(0x100)) < arbitration_key(_msg(0x100, b"", is_remote_frame=True))


def _offer(bus: Arbiter, node: int, msg: can.Message, now: float, sent: list) -> None:
    """As the wire's thread does: run the bus up to now, then queue."""
    sent += bus.advance(now)[0]
    bus.enqueue(node, msg, now)


def test_one_frame_at_a_time_and_of_those_waiting_the_lowest_id_goes_next():
    bus = Arbiter(500e3)
    a, b, c = bus.add_node(), bus.add_node(), bus.add_node()
    sent: list = []
    _offer(bus, a, _msg(0x300), 0.0, sent)          # takes the idle wire at once
    _offer(bus, b, _msg(0x200), 0.0001, sent)       # both wait for it
    _offer(bus, c, _msg(0x100), 0.0002, sent)
    sent += bus.advance(1.0)[0]
    assert [s.msg.arbitration_id for s in sent] == [0x300, 0x100, 0x200]
    assert sent[0].start == 0.0
    for before, after in zip(sent, sent[1:], strict=False):
        assert after.start == pytest.approx(before.end)  # back to back
        assert after.end - after.start == pytest.approx(frame_bits(after.msg).total / 500e3)


def test_a_node_sends_in_order_so_its_low_id_waits_behind_its_own_queue():
    bus = Arbiter(500e3)
    a, b = bus.add_node(), bus.add_node()
    sent: list = []
    _offer(bus, b, _msg(0x700), 0.0, sent)  # on the wire while the others queue
    _offer(bus, a, _msg(0x400), 0.0001, sent)
    _offer(bus, a, _msg(0x050), 0.0001, sent)
    _offer(bus, b, _msg(0x100), 0.0001, sent)
    sent += bus.advance(1.0)[0]
    assert [s.msg.arbitration_id for s in sent] == [0x700, 0x100, 0x400, 0x050]


def test_an_idle_wire_starts_a_frame_when_it_is_queued_and_delivers_it_at_its_last_bit():
    bus = Arbiter(250e3)
    a = bus.add_node()
    bus.enqueue(a, _msg(0x123), 5.0)
    sent, due = bus.advance(5.0)
    assert sent == [] and due == pytest.approx(5.0 + frame_bits(_msg(0x123)).total / 250e3)
    sent, due = bus.advance(due)
    assert len(sent) == 1 and sent[0].start == 5.0 and due is None


def test_a_full_transmit_queue_drops_its_oldest_frame_and_counts_it():
    bus = Arbiter(125e3, tx_queue=3)
    a = bus.add_node()
    sent: list = []
    for k in range(6):
        _offer(bus, a, _msg(0x100 + k), 0.0, sent)  # the first goes on the wire; 5 for 3 places
    sent += bus.advance(1.0)[0]
    assert [s.msg.arbitration_id for s in sent] == [0x100, 0x103, 0x104, 0x105]
    report = bus.report(1.0)
    assert report["dropped"] == 2 and report["per_id"]["0x101"]["dropped"] == 1
    assert report["nodes"][0]["queue_max"] == 3


def test_the_load_counts_each_frames_exact_time_in_its_window():
    bus = Arbiter(500e3)
    a = bus.add_node()
    frames = [_msg(0x100 + k, bytes([k]) * 8) for k in range(20)]
    for frame in frames:
        _offer(bus, a, frame, 0.0, [])  # back to back from t = 0
    bus.advance(1.0)
    exact = sum(frame_bits(f).total for f in frames) / 500e3
    report = bus.report(0.35)  # windows 0, 1 and 2 are over
    assert report["busy_s"] == pytest.approx(exact)
    assert report["load_pct_windows"][0] == pytest.approx(100 * exact / 0.1)
    assert report["load_pct_windows"][1:] == [0.0, 0.0]
    assert report["load_pct"] == pytest.approx(100 * exact / 0.35)


def test_fd_with_a_fast_data_phase_takes_less_wire_time():
    slow, fast = Arbiter(500e3), Arbiter(500e3, data_bitrate=2e6)
    for bus in (slow, fast):
        bus.enqueue(bus.add_node(), _msg(0x100, bytes(64), is_fd=True, bitrate_switch=True), 0.0)
        bus.advance(1.0)
    assert fast.busy_s < 0.4 * slow.busy_s


SENDER = """
import sys, time, can
bus = can.Bus(interface="remote", channel=sys.argv[1])
time.sleep(0.5)
for k in range(int(sys.argv[2])):
    bus.send(can.Message(arbitration_id=0x100 + k % 64, data=k.to_bytes(8, "little"), is_extended_id=False))
time.sleep(1.0)
bus.shutdown()
"""


def test_the_wire_server_times_frames_from_another_process_and_counts_what_it_drops(tmp_path):
    """A sender process offers 1000 frames as fast as it can to a 10 kbit/s wire: they
    arrive one frame time apart (the wire's timestamps), and what its queue could not hold
    is counted, in the report, as dropped: received + dropped = sent."""
    port, report = free_port(), tmp_path / "wire.json"
    server = start_fallback_server(port, bitrate=10_000, tx_queue=16, report=str(report))
    channel = f"127.0.0.1:{port}"
    listener = can.Bus(interface="remote", channel=channel)
    try:
        sender = subprocess.run([sys.executable, "-c", SENDER, channel, "1000"], timeout=120,
                                capture_output=True, text=True)
        assert sender.returncode == 0, sender.stderr
        received = []
        while (msg := listener.recv(timeout=1.0)) is not None:
            received.append(msg)
    finally:
        listener.shutdown()
        server.terminate()
        server.wait(timeout=10)
    figures = json.loads(report.read_text())
    assert figures["frames"] == len(received) and len(received) + figures["dropped"] == 1000
    assert figures["dropped"] > 0  # the sender outran the wire
    gaps = [b.timestamp - a.timestamp for a, b in zip(received, received[1:], strict=False)]
    shortest = min(frame_bits(m).total for m in received) / 10_000
    # one frame on the wire at a time; 1 us for the rounding of wall-clock stamps (a double
    # near 1.7e9 s resolves 0.24 us)
    assert min(gaps) >= shortest - 1e-6
    # A frame takes 12 ms at 10 kbit/s: a sender that offers more than 83 a second (this one
    # offers thousands) keeps the queue full, so the wire is busy without a gap for whole
    # 100 ms windows, unless the host stalled the sender for the 0.19 s the queue lasts, in
    # every window; and no window is ever busier than its length.
    assert figures["load_pct_window_max"] > 99.0
    assert max(figures["load_pct_windows"]) <= 100.0 + 1e-6
    assert figures["bits_nominal"] == sum(frame_bits(m).total for m in received)


def test_a_classic_wire_refuses_an_fd_frame_and_an_fd_wire_carries_it_faster():
    classic = can.Bus(interface="rhc-wire", channel="test-classic", bitrate=500_000)
    try:
        with pytest.raises(can.CanOperationError, match="FD frame on a classic"):
            classic.send(_msg(0x123, bytes(16), is_fd=True, bitrate_switch=True))
    finally:
        classic.shutdown()
    sender = can.Bus(interface="rhc-wire", channel="test-fd", bitrate=500_000, data_bitrate=2_000_000)
    receiver = can.Bus(interface="rhc-wire", channel="test-fd", bitrate=500_000, data_bitrate=2_000_000)
    try:
        frame = _msg(0x123, bytes(range(16)), is_fd=True, bitrate_switch=True)
        sender.send(frame)
        got = receiver.recv(timeout=1.0)
        assert got is not None and got.is_fd and got.bitrate_switch and bytes(got.data) == bytes(range(16))
        report = sender.wire.report()
        bits = frame_bits(frame)
        assert report["busy_s"] == pytest.approx(bits.nominal / 500e3 + bits.data / 2e6)
    finally:
        sender.shutdown()
        receiver.shutdown()
