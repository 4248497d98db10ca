"""Authenticated frames (bus/secoc.py) through the real Encoder and Decoder: what verifies,
what never does, and that a refused frame changes nothing."""

from __future__ import annotations

import os
import random

import can
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms
from rhc_hil.bus.protocol import Decoder, Encoder, frame_id, peer_streams
from rhc_hil.bus.secoc import (
    FORWARD_WINDOW,
    INTRUSION_FAILURES,
    MAC_BITS,
    PENDING_KEPT,
    SYNC_PERIOD_S,
    Authenticator,
    Verifier,
    derive_key,
)

NODE = 1
KEY = bytes(range(16))
ACCEPT = frozenset({"WheelCmd", "Estop", "EstopClear", "ClearErrors", "ClockSync", "Resume"})
CMDS = {m & 0x1F: n for n, m in ((n, frame_id(n, NODE)) for n in ("WheelCmd", "Estop", "EstopClear", "ClearErrors",
                                                                    "ClockSync", "Resume", "FvSync"))}


def sender(epoch: int = 0, key: bytes = KEY) -> Encoder:
    return Encoder(NODE, Authenticator(key, "Controller", epoch))


def receiver(floors: dict | None = None, key: bytes = KEY) -> Decoder:
    verifier = Verifier(key, peer_streams("Firmware", ACCEPT), CMDS, floors)
    return Decoder(NODE, accept=ACCEPT, verifier=verifier)


def move(encoder: Encoder, now: float, speed: float = 1.0) -> list[can.Message]:
    return encoder.frames("WheelCmd", now, Plan=0, Remaining=0, LeftSpeed=speed, RightSpeed=speed, ActAt=1.0)


def feed(decoder: Decoder, frames: list[can.Message], now: float) -> list:
    return [d for d in (decoder.decode(f, now) for f in frames) if d is not None]


def test_the_mac_is_aes_cmac_over_id_payload_and_freshness():
    # computed here with cryptography directly, from the layout the DBC comments give
    frames = move(sender(epoch=3), 0.0)
    sync, sync_tag, cmd, tag = frames
    assert [f.arbitration_id for f in frames] == [frame_id(n, NODE) for n in ("FvSync", "AuthController",
                                                                              "WheelCmd", "AuthController")]
    fv = 3 << 40 | 1  # epoch 3, count 1 (the sync took count 0)
    c = cmac.CMAC(algorithms.AES(derive_key(KEY, "Controller", "WheelCmd")))
    c.update(cmd.arbitration_id.to_bytes(2, "big") + bytes(cmd.data) + fv.to_bytes(8, "big"))
    expected = int.from_bytes(c.finalize()[:8], "big") >> (64 - MAC_BITS)
    raw = int.from_bytes(tag.data, "little")
    assert raw & 0x1F == cmd.arbitration_id & 0x1F and (raw >> 5) & 0xF == cmd.data[1] & 0xF
    assert (raw >> 12) & 0xFF == fv & 0xFF and raw >> 20 == expected


def test_keys_differ_per_message_and_direction():
    keys = {derive_key(KEY, role, name) for role in ("Controller", "Firmware", "Operator")
            for name in ("WheelCmd", "Estop", "Heartbeat")}
    assert len(keys) == 9


def test_genuine_frames_verify_in_either_order_and_unauthenticated_ones_never():
    encoder, decoder = sender(), receiver()
    out = feed(decoder, move(encoder, 0.0), 0.0)
    assert [d.name for d in out] == ["WheelCmd"]
    sync_free = move(encoder, 0.01)
    assert len(sync_free) == 2
    assert [d.name for d in feed(decoder, sync_free[::-1], 0.01)] == ["WheelCmd"]  # the tag overtook its frame
    plain = Encoder(NODE).encode("WheelCmd", Plan=0, Remaining=0, LeftSpeed=9, RightSpeed=-9, ActAt=1.0)
    assert feed(decoder, [plain] * 20, 0.02) == []
    decoder.verifier.sweep(1.0)
    assert decoder.rejected["unauthenticated"] == 20 and decoder.verifier.intrusion_at is None


def test_a_tampered_frame_or_a_wrong_key_never_verifies_and_counts_as_failures():
    encoder, decoder = sender(), receiver()
    feed(decoder, move(encoder, 0.0), 0.0)
    for i in range(INTRUSION_FAILURES):
        frame, tag = move(encoder, 0.01 * (i + 1))
        forged = Encoder(NODE).encode("WheelCmd", Plan=0, Remaining=0, LeftSpeed=9, RightSpeed=-9, ActAt=1.0)
        forged.data[1] = (forged.data[1] & 0xF0) | (frame.data[1] & 0x0F)  # same link, valid CRC recomputed below
        from e2e.p01 import e2e_p01_protect
        e2e_p01_protect(forged.data, forged.arbitration_id, increment_counter=False)
        assert feed(decoder, [forged, tag], 0.01 * (i + 1)) == []
    decoder.verifier.sweep(2.0)
    assert decoder.rejected["mac"] == INTRUSION_FAILURES and decoder.verifier.intrusion_at is not None
    other = receiver(key=os.urandom(16))
    assert feed(other, move(sender(), 0.0), 0.0) == []


def test_a_replay_of_recorded_frames_is_refused_after_a_restart():
    encoder, decoder = sender(epoch=0), receiver()
    recording = []
    for i in range(300):
        frames = move(encoder, i * 0.01)
        recording += frames
        feed(decoder, frames, i * 0.01)
    assert decoder.received["WheelCmd"] == 300
    floors = decoder.verifier.floors()
    # the receiver restarts with its persisted state, and the recording is played back to it
    restarted = receiver(floors)
    assert feed(restarted, recording, 10.0) == []
    # the genuine sender, restarted too (a new epoch), is taken at once
    assert len(feed(restarted, move(sender(epoch=1), 10.5), 10.5)) == 1
    # and the recording, replayed once more, still is not
    assert feed(restarted, recording, 11.0) == []


def test_late_frames_are_taken_once_and_a_duplicate_never():
    encoder, decoder = sender(), receiver()
    feed(decoder, move(encoder, 0.0), 0.0)
    pairs = [move(encoder, 0.01 * (i + 1)) for i in range(6)]
    order = [pairs[5], pairs[1], pairs[3], pairs[0], pairs[4], pairs[2]]
    taken = [d for p in order for d in feed(decoder, p, 0.1)]
    assert len(taken) == 6 and sum(d.late for d in taken) == 5
    assert feed(decoder, pairs[2] + pairs[5], 0.2) == []
    assert decoder.rejected["freshness"] == 0 or decoder.rejected["mac"] == 0  # counted on expiry below
    decoder.verifier.sweep(5.0)
    assert decoder.rejected["freshness"] + decoder.rejected["mac"] == 2


def test_more_lost_frames_than_the_window_resynchronise_at_the_next_sync():
    encoder, decoder = sender(), receiver()
    feed(decoder, move(encoder, 0.0), 0.0)
    for i in range(FORWARD_WINDOW + 20):
        move(encoder, 0.001 * i)  # lost on the way (all within the sync period)
    assert feed(decoder, move(encoder, 0.5), 0.5) == []  # its value is beyond the window
    frames = move(encoder, SYNC_PERIOD_S + 0.1)
    assert len(frames) == 4 and [d.name for d in feed(decoder, frames, SYNC_PERIOD_S + 0.1)] == ["WheelCmd"]


def test_a_restarted_sender_whose_sync_was_lost_is_taken_without_a_failure():
    decoder = receiver()
    feed(decoder, move(sender(epoch=4), 0.0), 0.0)
    _, _, frame, tag = move(sender(epoch=5), 0.1)  # its FvSync pair lost
    assert [d.name for d in feed(decoder, [frame, tag], 0.1)] == ["WheelCmd"]
    decoder.verifier.sweep(5.0)
    assert decoder.verifier.failures_total == 0


def test_rogue_frames_between_a_genuine_frame_and_its_tag_do_not_displace_it():
    """On a real bus a rogue's WheelCmd (a lower id) wins arbitration over the genuine
    authenticator queued behind the genuine frame; up to PENDING_KEPT - 1 of them, each with
    the genuine link, still leave the genuine pair to verify."""
    rng = random.Random(7)
    encoder, decoder = sender(), receiver()
    feed(decoder, move(encoder, 0.0), 0.0)
    rogue = Encoder(NODE)
    taken = 0
    for i in range(200):
        *sync, frame, tag = move(encoder, 0.01 * (i + 1))
        spam = []
        for _ in range(rng.randrange(PENDING_KEPT)):
            rogue.seed_counter("WheelCmd", (frame.data[1] & 0x0F) - 1)  # each copies the genuine link
            spam.append(rogue.encode("WheelCmd", Plan=0, Remaining=0, LeftSpeed=10, RightSpeed=-10, ActAt=1.0))
        forged_tag = can.Message(arbitration_id=tag.arbitration_id, is_extended_id=False,
                                 data=bytes(tag.data[:2]) + rng.randbytes(6))
        out = feed(decoder, [*sync, frame, *spam, forged_tag, tag], 0.01 * (i + 1))
        assert all(d.signals["LeftSpeed"] == 1.0 for d in out)
        taken += len(out)
    assert taken == 200


def test_forged_macs_at_random_are_never_accepted():
    rng = random.Random(3)
    encoder, decoder = sender(), receiver()
    feed(decoder, move(encoder, 0.0), 0.0)
    auth_id = frame_id("AuthController", NODE)
    accepted = 0
    for i in range(5000):
        frame = move(Encoder(NODE, Authenticator(os.urandom(16), "Controller", 0)), 0.0)[2]
        forged = can.Message(arbitration_id=auth_id, is_extended_id=False, data=rng.randbytes(8))
        accepted += len(feed(decoder, [frame, forged], 0.001 * i))
    assert accepted == 0


def test_an_old_authenticator_never_pairs_with_a_newer_frame_of_the_same_payload():
    # a robot standing still sends the same pose again and again; its E2E counter (the link)
    # comes round every 15 frames. A tag whose frame was lost must not verify the frame 15 on.
    encoder, decoder = sender(), receiver()
    taken = []
    for i in range(40):
        frames = move(encoder, 0.01 * i, speed=2.0)
        if i == 5:
            frames = [f for f in frames if f.arbitration_id != frame_id("WheelCmd", NODE)]  # its frame lost
        taken += feed(decoder, frames, 0.01 * i)
    assert len(taken) == 39 and not any(d.late for d in taken)
    assert sum(d.lost for d in taken) == 1
