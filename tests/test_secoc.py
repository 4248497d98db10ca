"""Authenticated frames (bus/secoc.py) through the real Encoder and Decoder: known answers for
the primitives, what verifies, what never does, that a refused frame changes nothing, and
that what an attacker can still do is counted as evidence."""

from __future__ import annotations

import os
import random

import can
import pytest
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.kdf.kbkdf import KBKDFCMAC, CounterLocation, Mode
from rhc_hil.bus.protocol import Decoder, Encoder, frame_id, peer_streams, role_streams
from rhc_hil.bus.secoc import (
    FD_TRAILER_BYTES,
    FORWARD_WINDOW,
    GUARD_WINDOW,
    INTRUSION_FAILURES,
    KDF_LABEL,
    LATE_WINDOW,
    MAC_BITS,
    PENDING_KEPT,
    SUSPECT_HOLD_S,
    SYNC_PERIOD_S,
    Authenticator,
    Keyring,
    SecOCError,
    Verifier,
    aes_cmac,
    derive_key,
)

NODE = 1
KEY = bytes(range(16))
ACCEPT = frozenset({"WheelCmd", "Estop", "EstopClear", "ClearErrors", "ClockSync", "Resume"})
CMDS = {m & 0x1F: n for n, m in ((n, frame_id(n, NODE)) for n in ("WheelCmd", "Estop", "EstopClear", "ClearErrors",
                                                                    "ClockSync", "Resume", "FvSync"))}

# RFC 4493 section 4 (the examples of NIST SP 800-38B, appendix D.1): AES-128 key, message, tag
RFC4493_KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
RFC4493 = [
    ("", "bb1d6929e95937287fa37d129b756746"),
    ("6bc1bee22e409f96e93d7e117393172a", "070a16b46b4d4144f79bdd9dd04a287c"),
    ("6bc1bee22e409f96e93d7e117393172aae2d8a571e03ac9c9eb76fac45af8e5130c81c46a35ce411",
     "dfa66747de9ae63030ca32611497c827"),
    ("6bc1bee22e409f96e93d7e117393172aae2d8a571e03ac9c9eb76fac45af8e5130c81c46a35ce411e5fbc1191a0a52eff69f2445df4f"
     "9b17ad2b417be66c3710", "51f0bebf7e3b9d92fc49741779363cfe"),
]
# NIST CAVP, SP 800-108 KDF in counter mode (KDFCTR_gen.txt): [PRF=CMAC_AES128]
# [CTRLOCATION=BEFORE_FIXED] [RLEN=32_BITS], COUNT=0, L = 128
SP800_108_KI = bytes.fromhex("c10b152e8c97b77e18704e0f0bd38305")
SP800_108_FIXED = bytes.fromhex("98cd4cbbbebe15d17dc86e6dbad800a2dcbd64f7c7ad0e78e9cf94ffdba89d03e97eadf6c4f7b8"
                                "06caf52aa38f09d0eb71d71f497bcc6906b48d36c4")
SP800_108_KO = bytes.fromhex("26faf61908ad9ee881b8305c221db53f")


def keyring(key: bytes = KEY) -> Keyring:
    return Keyring.from_master(key)


def sender(epoch: int = 0, key: bytes = KEY, fd: bool = False, role: str = "Controller") -> Encoder:
    return Encoder(NODE, Authenticator(keyring(key), role, NODE, epoch), fd=fd)


def receiver(floors=None, key: bytes = KEY, fd: bool = False, threshold=None) -> Decoder:
    verifier = Verifier(keyring(key), NODE, peer_streams("Firmware", ACCEPT), CMDS, floors,
                        **({"threshold": threshold} if threshold else {}))
    return Decoder(NODE, accept=ACCEPT, verifier=verifier, fd=fd)


def move(encoder: Encoder, now: float, speed: float = 1.0) -> list[can.Message]:
    return encoder.frames("WheelCmd", now, Plan=0, Remaining=0, LeftSpeed=speed, RightSpeed=speed, ActAt=1.0)


def feed(decoder: Decoder, frames: list[can.Message], now: float) -> list:
    return [d for d in (decoder.decode(f, now) for f in frames) if d is not None]


def forged_tag(link: int, rng: random.Random) -> can.Message:
    """An AuthController frame for the WheelCmd with E2E counter `link`, its freshness bits and
    MAC guessed."""
    raw = (frame_id("WheelCmd", NODE) & 0x1F) | link << 5 | rng.getrandbits(8) << 12 | rng.getrandbits(MAC_BITS) << 20
    return can.Message(arbitration_id=frame_id("AuthController", NODE), is_extended_id=False,
                       data=raw.to_bytes(8, "little"))


def forged_move(link: int, speed: float = 9.0) -> can.Message:
    """A valid-CRC WheelCmd with E2E counter `link`, from no key."""
    rogue = Encoder(NODE)
    rogue.seed_counter("WheelCmd", link - 1)
    return rogue.encode("WheelCmd", Plan=0, Remaining=0, LeftSpeed=speed, RightSpeed=-speed, ActAt=1.0)


# ----- known answers -------------------------------------------------------------------------
@pytest.mark.parametrize("message, tag", RFC4493)
def test_aes_cmac_gives_rfc_4493_s_tags(message, tag):
    assert aes_cmac(RFC4493_KEY, bytes.fromhex(message)).hex() == tag


def test_the_key_derivation_is_sp_800_108_counter_mode_cmac():
    # the library's KDF against NIST's vector, then the same vector by hand from the CMAC above
    # (one block: CMAC(KI, [1]_32 | fixed input))
    kdf = KBKDFCMAC(algorithm=algorithms.AES, mode=Mode.CounterMode, length=16, rlen=4, llen=None,
                    location=CounterLocation.BeforeFixed, label=None, context=None, fixed=SP800_108_FIXED)
    assert kdf.derive(SP800_108_KI) == SP800_108_KO
    assert aes_cmac(SP800_108_KI, (1).to_bytes(4, "big") + SP800_108_FIXED) == SP800_108_KO
    # our stream keys: fixed input = label | 0x00 | context | L (32 bits), written out here
    context = b"Controller/WheelCmd/node1"
    fixed = KDF_LABEL + b"\0" + context + (128).to_bytes(4, "big")
    assert derive_key(KEY, context) == aes_cmac(KEY, (1).to_bytes(4, "big") + fixed)


def test_a_frozen_authenticator_frame():
    # key 00..0f, epoch 3: the WheelCmd after the stream's sync, and its authenticator, byte for byte
    frames = move(sender(epoch=3), 0.0)
    assert [(f.arbitration_id, bytes(f.data).hex()) for f in frames] == FROZEN_CLASSIC
    fd = move(sender(epoch=3, fd=True), 0.0)
    assert [(f.arbitration_id, bytes(f.data).hex()) for f in fd] == FROZEN_FD


FROZEN_CLASSIC = [(58, "a8d0060000000000"), (33, "1a00a09699dd4c2d"), (45, "dd00001940061027"),
                  (33, "0d10e07ac192de38")]
FROZEN_FD = [(58, "a8d006000000000000002d4cdd9996ab"), (45, "dd00001940061027000138de92c17ae4")]


def test_the_mac_is_aes_cmac_over_id_payload_and_freshness():
    # computed here from the layout the DBC comments give
    frames = move(sender(epoch=3), 0.0)
    sync, sync_tag, cmd, tag = frames
    assert [f.arbitration_id for f in frames] == [frame_id(n, NODE) for n in ("FvSync", "AuthController",
                                                                              "WheelCmd", "AuthController")]
    fv = 3 << 40 | 1  # epoch 3, count 1 (the sync took count 0)
    mac = aes_cmac(derive_key(KEY, b"Controller/WheelCmd/node1"),
                   cmd.arbitration_id.to_bytes(2, "big") + bytes(cmd.data) + fv.to_bytes(8, "big"))
    expected = int.from_bytes(mac[:8], "big") >> (64 - MAC_BITS)
    raw = int.from_bytes(tag.data, "little")
    assert raw & 0x1F == cmd.arbitration_id & 0x1F and (raw >> 5) & 0xF == cmd.data[1] & 0xF
    assert (raw >> 12) & 0xFF == fv & 0xFF and raw >> 20 == expected


def test_the_authenticators_win_arbitration_over_every_frame_their_role_secures():
    # a frame can only be pushed out of its pairing by frames of its own id sent between it and
    # its authenticator; on a bus, a lower id wins arbitration, so none of those can go first
    from rhc_hil.bus.protocol import AUTH_NAMES, SECURED, database

    auth_ids = {database().get_message_by_name(name).senders[0]: frame_id(name, NODE) for name in AUTH_NAMES}
    assert sorted(auth_ids.values()) == [frame_id("AuthOperator", NODE), NODE << 5 | 1, NODE << 5 | 2]
    for message in database().messages:
        if message.name in SECURED:
            for role in message.senders:
                assert auth_ids[role] < frame_id(message.name, NODE), (role, message.name)


def test_keys_differ_per_message_direction_and_node():
    ring = keyring()
    keys = {ring.key(role, name, node) for role in ("Controller", "Firmware", "Operator")
            for name in ("WheelCmd", "Estop", "Heartbeat") for node in (1, 2)}
    assert len(keys) == 18


def test_a_role_s_keys_cannot_make_another_role_s_frames():
    from rhc_hil.bus.keys import role_keys

    firmware = Keyring("id", keys=role_keys(KEY, "Firmware", NODE), role="Firmware")
    controller = Keyring("id", keys=role_keys(KEY, "Controller", NODE), role="Controller")
    assert firmware.holds("Operator", "EstopClear", NODE)  # it verifies the operator's resets ...
    assert not firmware.holds("Operator", "EstopClear", 2)  # ... on its own node only
    assert not controller.holds("Operator", "EstopClear", NODE) and not controller.holds("Operator", "Resume", NODE)
    with pytest.raises(SecOCError):
        Encoder(NODE, Authenticator(controller, "Operator", NODE, 0)).frames("Resume", 0.0, Latch=1)
    # each role's file holds exactly what the DBC says it sends and verifies
    send, verify = role_streams("Controller")
    assert {k.split("/")[1] for k in role_keys(KEY, "Controller", NODE) if k.startswith("Controller/")} == \
        {m for _, m in send}
    assert ("Firmware", "Pose") in verify and ("Operator", "Estop") not in verify


# ----- what verifies and what never does ----------------------------------------------------------
def test_genuine_frames_verify_in_either_order_and_unauthenticated_ones_never():
    encoder, decoder = sender(), receiver()
    out = feed(decoder, move(encoder, 0.0), 0.0)
    assert [d.name for d in out] == ["WheelCmd"]
    sync_free = move(encoder, 0.01)
    assert len(sync_free) == 2
    assert [d.name for d in feed(decoder, sync_free[::-1], 0.01)] == ["WheelCmd"]  # the tag overtook its frame
    plain = Encoder(NODE).encode("WheelCmd", Plan=0, Remaining=0, LeftSpeed=9, RightSpeed=-9, ActAt=1.0)
    assert feed(decoder, [plain] * 5, 0.02) == []
    decoder.verifier.sweep(1.0)
    assert decoder.rejected["unauthenticated"] == 5 and decoder.verifier.intrusion_at is None


def test_a_tampered_frame_or_a_wrong_key_never_verifies_and_counts_as_failures():
    encoder, decoder = sender(), receiver()
    feed(decoder, move(encoder, 0.0), 0.0)
    for i in range(INTRUSION_FAILURES):
        frame, tag = move(encoder, 0.01 * (i + 1))
        assert feed(decoder, [forged_move(frame.data[1] & 0x0F), tag], 0.01 * (i + 1)) == []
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


def test_a_recording_of_an_older_epoch_is_refused_on_a_stream_never_verified():
    """Freshness is ordered per sender: a recorded EstopClear made in the operator's epoch 4,
    never delivered, is refused once the drive verified anything of the operator's epoch 5
    (its Estop), on any stream, even one the drive never verified."""
    older = sender(epoch=4, role="Operator")
    recorded = older.frames("EstopClear", 0.0, Latch=1)
    decoder = receiver()
    assert [d.name for d in feed(decoder, sender(epoch=5, role="Operator").frames("Estop", 1.0, Reason=1), 1.0)] \
        == ["Estop"]
    assert feed(decoder, recorded, 2.0) == []
    # what is refused is only what is older: the persisted floors keep it so across a restart
    restarted = receiver(decoder.verifier.floors())
    assert feed(restarted, recorded, 3.0) == []
    assert decoder.verifier.role_epochs["Operator"] == 5 and restarted.verifier.stale_epochs["Operator"] == 1


def test_late_frames_are_taken_once_and_a_duplicate_never():
    encoder, decoder = sender(), receiver()
    feed(decoder, move(encoder, 0.0), 0.0)
    pairs = [move(encoder, 0.01 * (i + 1)) for i in range(6)]
    order = [pairs[5], pairs[1], pairs[3], pairs[0], pairs[4], pairs[2]]
    taken = [d for p in order for d in feed(decoder, p, 0.1)]
    assert len(taken) == 6 and sum(d.late for d in taken) == 5
    assert feed(decoder, pairs[2] + pairs[5], 0.2) == []
    decoder.verifier.sweep(5.0)
    assert decoder.rejected["freshness"] + decoder.rejected["mac"] == 2


@pytest.mark.parametrize("behind", [LATE_WINDOW, LATE_WINDOW + GUARD_WINDOW - 1])
def test_a_genuine_frame_just_beyond_the_late_window_is_stale_not_a_mac_failure(behind):
    encoder, decoder = sender(), receiver()
    feed(decoder, move(encoder, 0.0), 0.0)
    old = move(encoder, 0.01)  # held back, while `behind` newer frames get through
    for i in range(behind):
        assert len(feed(decoder, move(encoder, 0.02 + 0.001 * i), 0.02 + 0.001 * i)) == 1
    assert feed(decoder, old, 0.09) == []
    decoder.verifier.sweep(5.0)
    assert decoder.rejected["freshness"] == 1 and decoder.verifier.failures_total == 0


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


def test_mac_failures_on_a_stream_out_of_sync_count_unless_its_sync_comes():
    """A receiver restarted on persisted floors: a forger's guesses are evidence once no sync
    came within SUSPECT_HOLD_S; a genuine sender that restarted, whose first frames fail
    before its sync verifies, is forgiven."""
    encoder, decoder = sender(epoch=2), receiver()
    for i in range(5):
        feed(decoder, move(encoder, 0.01 * i), 0.01 * i)
    restarted = receiver(decoder.verifier.floors())
    rng = random.Random(1)
    for i in range(50):
        feed(restarted, [forged_move(i % 15), forged_tag(i % 15, rng)], 10.0 + 0.01 * i)
    restarted.verifier.sweep(11.0)
    assert restarted.verifier.failures_total == 0  # held: the sync may yet come
    restarted.verifier.sweep(10.5 + SUSPECT_HOLD_S + 0.1)
    # each guess whose bits name a new value is a MAC failure; the rest name a value behind
    failures = restarted.verifier.failures_total
    assert failures >= 30 and failures + restarted.rejected["freshness"] == 50
    assert restarted.verifier.intrusion_at is not None
    # a genuine sender, restarted with a big jump in epoch, whose sync was lost: its frames fail
    # against the old epoch until its next sync, and are forgiven then
    again = receiver(decoder.verifier.floors())
    later = sender(epoch=9)
    for i in range(10):
        move(later, 20.0 + 0.01 * i)  # lost
    *_, frame, tag = move(later, 20.2)
    assert feed(again, [frame, tag], 20.2) == []
    resent = move(later, 20.0 + SYNC_PERIOD_S)
    assert len(resent) == 4 and len(feed(again, resent, 20.0 + SYNC_PERIOD_S)) == 1
    again.verifier.sweep(30.0)
    assert again.verifier.failures_total == 0 and again.verifier.suspects_forgiven == 1


# ----- pushing a frame out of its pairing -------------------------------------------------------
def test_rogue_frames_between_a_genuine_frame_and_its_tag_do_not_displace_it_or_are_evidence():
    """Fewer than PENDING_KEPT rogue frames with the genuine link between a frame and its
    authenticator leave the pair to verify; more push it out of the pairing, and each push is
    counted as evidence of an intruder. The pushed frame is kept: its authenticator still
    verifies it, so the genuine move is taken all the same."""
    rng = random.Random(7)
    encoder, decoder = sender(), receiver(threshold=(10_000, 1.0))
    feed(decoder, move(encoder, 0.0), 0.0)
    taken = 0
    for i in range(200):
        *sync, frame, tag = move(encoder, 0.05 * (i + 1))
        spam = [forged_move(frame.data[1] & 0x0F, 10.0) for _ in range(rng.randrange(PENDING_KEPT))]
        forged_tag = can.Message(arbitration_id=tag.arbitration_id, is_extended_id=False,
                                 data=bytes(tag.data[:2]) + rng.randbytes(6))
        out = feed(decoder, [*sync, frame, *spam, forged_tag, tag], 0.05 * (i + 1))
        assert all(d.signals["LeftSpeed"] == 1.0 for d in out)
        taken += len(out)
    assert taken == 200 and decoder.verifier.evictions == 0
    taken = 0
    for i in range(20):
        now = 10.1 + 0.01 * i
        frame, tag = move(encoder, now)
        out = feed(decoder, [frame, *[forged_move(rng.randrange(15)) for _ in range(PENDING_KEPT)], tag], now)
        taken += [d.signals["LeftSpeed"] for d in out] == [1.0]
    assert taken == 20 and decoder.verifier.recovered == 20  # every pushed move still taken
    assert decoder.verifier.evictions >= 20 and decoder.rejected["evicted"] == decoder.verifier.evictions


def test_on_can_fd_a_secured_frame_is_one_frame_and_nothing_can_push_it_out():
    encoder, decoder = sender(fd=True), receiver(fd=True)
    first = move(encoder, 0.0)
    assert [len(f.data) for f in first] == [8 + FD_TRAILER_BYTES] * 2 and all(f.is_fd for f in first)
    assert [d.name for d in feed(decoder, first, 0.0)] == ["WheelCmd"]
    for i in range(50):
        now = 0.01 * (i + 1)
        (frame,) = move(encoder, now)
        spam = [forged_move(k % 15) for k in range(3 * PENDING_KEPT)]
        for s in spam:
            s.is_fd = True
        assert [d.signals["LeftSpeed"] for d in feed(decoder, [*spam, frame, *spam], now)] == [1.0]
    assert decoder.received["WheelCmd"] == 51 and decoder.verifier.evictions == 0
    # a tampered trailer, or the classic layout, never verifies
    (frame,) = move(encoder, 0.9)
    bad = can.Message(arbitration_id=frame.arbitration_id, data=bytes(frame.data[:-1]) + b"\x00", is_fd=True,
                      is_extended_id=False)
    classic = move(sender(epoch=1), 1.0)
    assert feed(decoder, [bad, *classic], 0.9) == [] and decoder.verifier.failures_total == 1


def test_forged_macs_at_random_are_never_accepted():
    rng = random.Random(3)
    encoder, decoder = sender(), receiver()
    feed(decoder, move(encoder, 0.0), 0.0)
    auth_id = frame_id("AuthController", NODE)
    accepted = 0
    for i in range(5000):
        frame = move(Encoder(NODE, Authenticator(keyring(os.urandom(16)), "Controller", NODE, 0)), 0.0)[2]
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


# ----- intrusions ---------------------------------------------------------------------------------
def _burst(decoder: Decoder, encoder: Encoder, at: float, count: int) -> None:
    """`count` forged moves, each with the authenticator of a genuine one, beside the genuine
    traffic (which keeps the stream in sync)."""
    for i in range(count):
        now = at + 0.001 * i
        feed(decoder, move(encoder, now), now)
        *_, frame, tag = move(encoder, now)
        feed(decoder, [forged_move(frame.data[1] & 0x0F), tag], now)
    decoder.verifier.sweep(at + 0.5)


def test_an_intrusion_is_detected_again_only_once_rearmed():
    encoder, decoder = sender(), receiver(threshold=(5, 1.0))
    feed(decoder, move(encoder, 0.0), 0.0)
    verifier = decoder.verifier
    _burst(decoder, encoder, 0.1, 5)
    assert len(verifier.intrusions) == 1
    _burst(decoder, encoder, 0.8, 20)  # a second burst before the operator cleared the first
    assert len(verifier.intrusions) == 1
    verifier.rearm(1.0)  # the operator's EstopClear
    _burst(decoder, encoder, 1.2, 4)
    assert len(verifier.intrusions) == 1  # the threshold counts from the re-arm: 4 < 5
    _burst(decoder, encoder, 1.5, 1)
    assert len(verifier.intrusions) == 2
    verifier.rearm(5.0)  # per window: armed again from a time to come
    _burst(decoder, encoder, 2.0, 10)
    assert len(verifier.intrusions) == 2
    _burst(decoder, encoder, 5.1, 5)
    assert len(verifier.intrusions) == 3


def test_a_receiver_without_the_key_names_a_secured_fd_frame_as_such():
    # what makes a peer's one-line "... authenticates its frames, but this ... has no --key"
    plain = Decoder(NODE, accept=ACCEPT, fd=True)
    assert feed(plain, move(sender(fd=True), 0.0), 0.0) == []
    assert plain.rejected == {"auth_without_key": 2}
