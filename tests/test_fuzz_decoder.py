"""Fuzz the frame decoder: streams of random, mutated and valid frames.

Each example is a stream fed to one Decoder, so counter state carries from frame to frame
the way it does on a bus. Over all examples the decoder sees more than 10^4 frames
(`FRAMES_PER_STREAM_MIN * EXAMPLES`). It must never raise, and a frame it accepts must be
one a real sender could have built: ours, a known message, 8 bytes, a valid E2E Profile 1
CRC and counter, and finite values inside the DBC's and the receiver's own ranges.
"""

from __future__ import annotations

import math

import can
from e2e.p01 import e2e_p01_check
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rhc_hil.bus.protocol import AUTH_NAMES, COUNTER_MODULO, Decoder, Encoder, database

NODE = 1
EXAMPLES = 500
FRAMES_PER_STREAM_MIN = 20  # 500 streams x >= 20 frames >= 10^4 frames
WHEEL_LIMIT = 16.67         # rad/s: the receiver's own range for wheel commands
# not the authenticators (they come from an authenticator) nor the CAN FD-only frame (a classic bus)
MESSAGES = [m.name for m in database().messages if m.name not in AUTH_NAMES and not m.is_fd]

random_frames = st.builds(
    lambda arb, data, dlc, ext, rtr, err: ("random", arb, data, dlc, ext, rtr, err),
    st.one_of(st.integers(0, 0x7FF), st.integers(NODE << 5, (NODE << 5) | 0x1F)),  # half aimed at our node
    st.binary(min_size=0, max_size=8),
    st.one_of(st.none(), st.integers(0, 15)),  # None: the dlc matches the data
    st.booleans(), st.booleans(), st.booleans())
# an encoder's frame with some bits flipped: 1 bit is always caught by the CRC
mutated_frames = st.tuples(st.just("mutated"), st.sampled_from(MESSAGES),
                           st.lists(st.integers(0, 63), min_size=1, max_size=4, unique=True))
valid_frames = st.tuples(st.just("valid"), st.sampled_from(MESSAGES), st.floats(-40, 40))
streams = st.lists(st.one_of(random_frames, mutated_frames, valid_frames),
                   min_size=FRAMES_PER_STREAM_MIN, max_size=60)


def _build(item, encoder: Encoder) -> tuple[can.Message, str]:
    kind = item[0]
    if kind == "random":
        _, arb, data, dlc, ext, rtr, err = item
        msg = can.Message(arbitration_id=arb, data=data, is_extended_id=ext, is_remote_frame=rtr,
                          is_error_frame=err, check=False)
        if dlc is not None:
            msg.dlc = dlc  # a DLC that disagrees with the data, as a broken driver may deliver
        return msg, kind
    name = item[1]
    signals = {s.name: (item[2] if kind == "valid" else 1.0) for s in database().get_message_by_name(name).signals
               if s.name not in ("Crc", "Counter")}
    msg = encoder.encode(name, **signals)
    if kind == "mutated":
        data = bytearray(msg.data)
        for bit in item[2]:
            data[bit // 8] ^= 1 << (bit % 8)
        msg.data = data
    return msg, kind


@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(streams)
def test_decoder_accepts_no_garbage(stream):
    decoder = Decoder(NODE, limits={f"WheelCmd.{s}Speed": (-WHEEL_LIMIT, WHEEL_LIMIT) for s in ("Left", "Right")})
    encoder = Encoder(NODE)
    for item in stream:
        msg, kind = _build(item, encoder)
        decoded = decoder.decode(msg)  # must not raise, whatever the frame
        if decoded is None:
            continue
        assert not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame)
        assert msg.arbitration_id >> 5 == NODE and msg.dlc == 8 and len(msg.data) == 8
        assert e2e_p01_check(bytearray(msg.data), msg.arbitration_id)  # an independent CRC check
        assert msg.data[1] & 0x0F < COUNTER_MODULO
        dbc = database().get_message_by_name(decoded.name)
        assert dbc.frame_id & 0x1F == msg.arbitration_id & 0x1F
        for signal in dbc.signals:
            value = decoded.signals[signal.name]
            # raw * scale may land a float ulp past the DBC bound (65535 * 0.0001): allow 1e-9 of a LSB
            slack = 1e-9 * signal.scale
            assert math.isfinite(value) and signal.minimum - slack <= value <= signal.maximum + slack
        if decoded.name == "WheelCmd":
            assert abs(decoded.signals["LeftSpeed"]) <= WHEEL_LIMIT
            assert abs(decoded.signals["RightSpeed"]) <= WHEEL_LIMIT
        if kind == "mutated" and len(item[2]) == 1:
            raise AssertionError(f"a single bit flip was accepted: {msg}")
    # every frame is accounted for: accepted, rejected by kind, or another node's
    assert decoder.seen == len(stream)
    assert decoder.seen == sum(decoder.received.values()) + decoder.rejected_total() + decoder.other_node
