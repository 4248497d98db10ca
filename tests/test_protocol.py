"""The DBC codec and its E2E protection: round trips and every kind of rejection."""

from __future__ import annotations

import can
import pytest
from e2e.crc import calculate_crc8
from e2e.p01 import e2e_p01_check
from rhc_hil.bus.protocol import (
    COUNTER_MODULO,
    OBSERVER_FEEDBACK,
    SECOC_NAMES,
    TIME_WRAP_S,
    Decoder,
    Encoder,
    SignalError,
    database,
    frame_id,
    node_filters,
    stamp_key,
    unwrap_time,
    wrapped_time,
)

SAMPLES = {
    "Heartbeat": {"State": 2, "Faults": 1, "Latch": 65535, "RxRejected": 4095, "SendTime": 6.5535},
    "Estop": {"Reason": 3},
    "WheelState": {"LeftSpeed": 3.25, "RightSpeed": -16.5, "AppliedAt": 4.2421},
    "Encoder": {"LeftPosition": -1234.567, "RightPosition": 8000.001},
    "Pose": {"X": -0.4, "Y": 1.234, "Theta": -3.1415},
    "PoseTime": {"PoseCounter": 14, "SampleTime": 0.0001},
    "WheelCmd": {"Plan": 15, "Remaining": 9, "LeftSpeed": 16.665, "RightSpeed": -0.0025, "ActAt": 6.5535},
    "CmdTiming": {"Plan": 3, "ActAt": 1.7, "AvailTime": 0.5614, "ApplyTime": 6.5},
    "ClockSync": {"ReqTime": 3.2768},
    "ClockEcho": {"ReqTime": 3.2768, "RecvTime": 0.0, "SendTime": 6.5535},
    "Torques": {"LeftTorque": 0.1234, "RightTorque": -0.5},
    "ClearErrors": {"Latch": 1},
    "EstopClear": {"Latch": 40000},
    "Resume": {"Latch": 65535},
    "PoseSample": {"X": 2.5, "Y": -3.1, "Theta": 1.5, "SampleTime": 6.0},
}


def test_sae_j1850_check_value():
    # The SAE J1850 check value: CRC-8 SAE J1850 (init 0xFF, xorout 0xFF) of b"123456789" is 0x4B.
    assert calculate_crc8(b"123456789") == 0x4B


def test_e2e_profile_1_gives_its_example_s_crcs():
    """AUTOSAR E2E Profile 1's example (data id 0x123, both id bytes, eight zero bytes): CRC
    0xCC at counter 0 and 0x91 at counter 1. Node 9's Estop with reason 0 is that frame: id
    0x123 (9 << 5 | 3), every payload bit zero, so the Encoder must give exactly those bytes."""
    for counter, crc in ((0, 0xCC), (1, 0x91)):
        encoder = Encoder(9)
        encoder.seed_counter("Estop", counter - 1)
        frame = encoder.encode("Estop", Reason=0)
        assert frame.arbitration_id == 0x123
        assert bytes(frame.data) == bytes([crc, counter, 0, 0, 0, 0, 0, 0])
        assert e2e_p01_check(bytearray(frame.data), 0x123)


def test_a_frozen_wheel_cmd_frame():
    """The frame controller/c/protocol_check.c holds the C encoder to, from the Python one:
    node 1, plan 5, 3 moves after it, 1.25 and -2.5 rad/s, acting at 12.3456 s, counter 7."""
    encoder = Encoder(1)
    encoder.seed_counter("WheelCmd", 6)
    frame = encoder.encode("WheelCmd", Plan=5, Remaining=3, LeftSpeed=1.25, RightSpeed=-2.5,
                           ActAt=(round(12.3456 / 1e-4) % 65536) * 1e-4)
    assert frame.arbitration_id == 0x2D and bytes(frame.data).hex() == "0a57431f60f040e2"


@pytest.mark.parametrize("name", [m.name for m in database().messages if m.name not in SECOC_NAMES])
@pytest.mark.parametrize("fd", [False, True])
def test_every_message_round_trips(name, fd):
    message = database().get_message_by_name(name)
    if message.is_fd and not fd:
        pytest.skip("an FD-only message")
    encoder, decoder = Encoder(3, fd=fd), Decoder(3, fd=fd)
    frame = encoder.encode(name, **SAMPLES[name])
    assert frame.arbitration_id == frame_id(name, 3) and frame.dlc == message.length and not frame.is_extended_id
    assert frame.is_fd == fd and frame.bitrate_switch == fd
    assert e2e_p01_check(bytearray(frame.data), frame.arbitration_id)  # third-party check of the header
    decoded = decoder.decode(frame)
    assert decoded is not None and decoded.name == name
    for key, value in SAMPLES[name].items():
        scale = database().get_message_by_name(name).get_signal_by_name(key).scale
        assert decoded.signals[key] == pytest.approx(value, abs=scale / 2 + 1e-12)  # one LSB of the DBC scaling


def test_fd_frames_are_taken_only_on_an_fd_bus_and_the_fd_only_message_only_as_fd():
    classic, fd = Encoder(1), Encoder(1, fd=True)
    with pytest.raises(SignalError, match="CAN FD frame"):
        classic.encode("PoseSample", **SAMPLES["PoseSample"])
    assert classic.refused["PoseSample"] == 1
    on_classic_bus = Decoder(1)
    assert on_classic_bus.decode(fd.encode("Pose", **SAMPLES["Pose"])) is None
    assert on_classic_bus.rejected["unknown_id"] == 1
    on_fd_bus = Decoder(1, fd=True)
    assert on_fd_bus.decode(classic.encode("Pose", **SAMPLES["Pose"])).name == "Pose"  # classic frames too
    sample = fd.encode("PoseSample", **SAMPLES["PoseSample"])
    as_classic = can.Message(arbitration_id=sample.arbitration_id, data=sample.data, is_extended_id=False)
    assert on_fd_bus.decode(as_classic) is None and on_fd_bus.rejected["dlc"] == 1  # 16 bytes are FD's


def test_counter_cycles_through_0_to_14():
    encoder = Encoder(1)
    counters = [encoder.encode("Pose", X=0, Y=0, Theta=0).data[1] & 0x0F for _ in range(32)]
    assert max(counters) == COUNTER_MODULO - 1 and counters[15] == 0


def _fresh_pair():
    return Encoder(1), Decoder(1)


def test_wrong_crc_is_rejected_and_counted():
    encoder, decoder = _fresh_pair()
    frame = encoder.encode("WheelCmd", Plan=0, Remaining=0, LeftSpeed=1, RightSpeed=1, ActAt=1)
    frame.data[3] ^= 0x10  # one bit flipped in the payload
    assert decoder.decode(frame) is None
    assert decoder.rejected["crc"] == 1


def test_repeated_counter_is_rejected():
    encoder, decoder = _fresh_pair()
    frame = encoder.encode("WheelCmd", Plan=0, Remaining=0, LeftSpeed=1, RightSpeed=1, ActAt=1)
    assert decoder.decode(frame) is not None
    assert decoder.decode(frame) is None
    assert decoder.rejected["repeated"] == 1


def test_out_of_sequence_counter_is_rejected_and_a_genuine_stream_survives():
    encoder, decoder = _fresh_pair()
    frames = [encoder.encode("Pose", X=0, Y=0, Theta=i * 0.1) for i in range(12)]
    assert decoder.decode(frames[10]) is not None
    assert decoder.decode(frames[3]) is None  # a stale frame replayed
    assert decoder.rejected["wrong_sequence"] == 1
    assert decoder.decode(frames[11]) is not None  # the genuine next frame still passes


def _moves(encoder, count):
    return [encoder.encode("WheelCmd", Plan=0, Remaining=0, LeftSpeed=1, RightSpeed=1, ActAt=i * 0.01)
            for i in range(count)]


@pytest.mark.parametrize("behind", [1, 3, 8])
def test_a_plan_move_behind_a_newer_one_is_late_not_wrong_and_leaves_the_counter(behind):
    encoder, decoder = _fresh_pair()
    frames = _moves(encoder, 12)
    newest = 10
    assert decoder.decode(frames[newest]) is not None
    late = decoder.decode(frames[newest - behind])  # jitter let a newer frame overtake it
    assert late is not None and late.late and decoder.late == 1 and not decoder.rejected
    assert decoder.decode(frames[newest]) is None and decoder.rejected["repeated"] == 1  # the state stayed
    assert decoder.decode(frames[newest + 1]).lost == 0


def test_a_plan_move_that_overtook_the_ones_before_it_is_the_newest():
    encoder, decoder = _fresh_pair()
    frames = _moves(encoder, 12)
    assert decoder.decode(frames[0]) is not None
    assert not decoder.decode(frames[5]).late  # 4 ahead: frames 1..4 are still on their way
    assert all(decoder.decode(frames[i]).late for i in (1, 2, 3, 4))
    assert not decoder.rejected and decoder.lost == 0


def test_a_frame_refused_for_its_content_does_not_move_the_counter():
    encoder = Encoder(1)
    decoder = Decoder(1, limits={"WheelCmd.LeftSpeed": (-16.7, 16.7)})
    assert decoder.decode(encoder.encode("WheelCmd", Plan=0, Remaining=0, LeftSpeed=1, RightSpeed=1, ActAt=0))
    assert decoder.decode(encoder.encode("WheelCmd", Plan=1, Remaining=0, LeftSpeed=20, RightSpeed=1, ActAt=0)) is None
    assert decoder.rejected == {"out_of_range": 1}
    # the genuine sender's next frame carries the counter after the one the refused frame took: 1 lost, in order
    genuine = Encoder(1)
    genuine.seed_counter("WheelCmd", 0)
    assert decoder.decode(genuine.encode("WheelCmd", Plan=1, Remaining=0, LeftSpeed=1, RightSpeed=1, ActAt=0))


def test_restarted_peer_resynchronises_after_two_frames_in_order():
    _, decoder = _fresh_pair()
    old = Encoder(1)
    for _ in range(7):
        assert decoder.decode(old.encode("Pose", X=0, Y=0, Theta=0))
    restarted = Encoder(1)
    restarted._counters["Pose"] = 12  # its next frames carry 13, 14: far from 6
    assert decoder.decode(restarted.encode("Pose", X=0, Y=0, Theta=0)) is None
    assert decoder.decode(restarted.encode("Pose", X=0, Y=0, Theta=0)) is not None


def test_wrong_dlc_is_rejected():
    encoder, decoder = _fresh_pair()
    frame = encoder.encode("WheelCmd", Plan=0, Remaining=0, LeftSpeed=1, RightSpeed=1, ActAt=1)
    short = can.Message(arbitration_id=frame.arbitration_id, data=frame.data[:6], is_extended_id=False)
    assert decoder.decode(short) is None
    assert decoder.rejected["dlc"] == 1


def test_unknown_id_is_rejected():
    _, decoder = _fresh_pair()
    assert decoder.decode(can.Message(arbitration_id=(1 << 5) | 0x1B, data=bytes(8), is_extended_id=False)) is None
    assert decoder.decode(can.Message(arbitration_id=0x1234567, data=bytes(8), is_extended_id=True)) is None
    assert decoder.rejected["unknown_id"] == 2


def test_frame_of_another_message_id_fails_crc_masquerade():
    # The data id is the frame id: the same bytes under another id do not pass.
    encoder, decoder = _fresh_pair()
    frame = encoder.encode("WheelCmd", Plan=0, Remaining=0, LeftSpeed=1, RightSpeed=1, ActAt=1)
    forged = can.Message(arbitration_id=frame_id("Pose", 1), data=frame.data, is_extended_id=False)
    assert decoder.decode(forged) is None and decoder.rejected["crc"] == 1


def test_non_finite_or_missing_signals_are_refused_and_counted_never_sent():
    encoder, decoder = _fresh_pair()
    with pytest.raises(SignalError, match="not a finite number"):
        encoder.encode("WheelCmd", Plan=0, Remaining=0, LeftSpeed=float("nan"), RightSpeed=1.0, ActAt=1.0)
    with pytest.raises(SignalError, match="missing"):
        encoder.encode("Pose", X=0.0, Y=0.0)
    with pytest.raises(SignalError, match="unknown"):
        encoder.encode("Pose", X=0.0, Y=0.0, Theta=0.0, Z=1.0)
    assert encoder.refused == {"WheelCmd": 1, "Pose": 2} and sum(encoder.sent.values()) == 0
    # a finite value beyond the DBC range is clipped to it (the receiver's own limits refuse it)
    decoded = decoder.decode(encoder.encode("WheelCmd", Plan=0, Remaining=0, LeftSpeed=1e9, RightSpeed=-1.0,
                                            ActAt=1.0))
    assert decoded.signals["LeftSpeed"] == pytest.approx(20.4775)


def test_time_stamps_wrap_and_unwrap_near_a_reference():
    for t in (0.0, 1.23456, 6.55355, 6.5536, 1e4 + 0.00004):
        stamp = wrapped_time(t)
        assert 0.0 <= stamp < TIME_WRAP_S and stamp_key(stamp) < 2 ** 16
        assert unwrap_time(stamp, t + 1.0) == pytest.approx(t, abs=0.5e-4 + 1e-9)
        assert unwrap_time(stamp, t - 3.0) == pytest.approx(t, abs=0.5e-4 + 1e-9)


def test_a_node_filter_passes_its_node_s_ids_but_those_left_out():
    def passes(filters: list[dict], ident: int) -> bool:  # as the kernel and python-can match them
        return any(ident & f["can_mask"] == f["can_id"] & f["can_mask"] for f in filters)

    for node in (1, 2, 37, 63):
        everything = node_filters(node)
        assert [i for i in range(0x800) if passes(everything, i)] == list(range(node << 5, (node + 1) << 5))
        left_out = {frame_id(name, node) for name in OBSERVER_FEEDBACK}
        narrow = node_filters(node, leave_out=OBSERVER_FEEDBACK)
        assert [i for i in range(0x800) if passes(narrow, i)] == [
            i for i in range(node << 5, (node + 1) << 5) if i not in left_out]
        assert len(narrow) <= 8  # aligned blocks, not one filter per id


def test_the_c_side_s_message_numbers_are_the_dbc_s():
    """controller/c/rhc_protocol.h names each message's number (id & 0x1F) by hand: every one
    it names is the DBC's, and it names every message the C controller sends or reads."""
    import re
    from pathlib import Path

    header = (Path(__file__).parents[1] / "controller" / "c" / "rhc_protocol.h").read_text()
    body = header[header.index("enum rhc_cmd {"):header.index("};", header.index("enum rhc_cmd {"))]
    numbers = {name: int(value) for name, value in re.findall(r"RHC_([A-Z_]+) = (\d+)", body)}
    snake = {re.sub(r"(?<!^)(?=[A-Z])", "_", m.name).upper(): m.frame_id & 0x1F for m in database().messages}
    assert numbers and all(snake[name] == value for name, value in numbers.items()), numbers
    assert {"HEARTBEAT", "POSE", "POSE_TIME", "WHEEL_CMD", "CMD_TIMING", "CLEAR_ERRORS"} <= set(numbers)


@pytest.mark.parametrize("plan_moves", [2, 5, 16])
def test_a_plan_puts_at_most_plan_moves_of_its_moves_on_the_bus_each_naming_how_many_follow(plan_moves):
    """rhc.plan_moves: the rest of the horizon stays off the bus (a frame per move)."""
    from rhc_hil.controller.clock import ClockOffset
    from rhc_hil.controller.link import CommandLink

    channel = f"plan-moves-{plan_moves}"
    with can.Bus(interface="virtual", channel=channel) as sender, can.Bus(interface="virtual", channel=channel) as bus:
        link = CommandLink(sender, Encoder(1), ClockOffset(shared=True), lambda: 5.0, plan_moves)
        assert link.send_plan(5.3, [(0.1 * j, -0.1 * j) for j in range(40)], 0.001) == plan_moves
        assert link.moves_sent == plan_moves
        decoder = Decoder(1)
        moves = [decoder.decode(frame).signals for frame in iter(lambda: bus.recv(timeout=0.05), None)]
    assert [m["Remaining"] for m in moves] == list(range(plan_moves - 1, -1, -1))
    assert [m["LeftSpeed"] for m in moves] == pytest.approx([0.1 * j for j in range(plan_moves)], abs=0.003)

