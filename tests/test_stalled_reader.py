"""A reader that the host stalls between an authentic frame and its authenticator, both
already waiting in its socket, still pairs them: pairing and expiry go by when each frame
reached the bus, not by when the reader got to it."""

from __future__ import annotations

import json
import signal
import time

import pytest
from rhc_hil.bus.connect import open_bus
from rhc_hil.bus.keys import Security, create_key_state
from rhc_hil.bus.protocol import Decoder, Encoder, arrival_time, wrapped_time
from rhc_hil.bus.secoc import PENDING_S, READ_LAG_MAX_S, Keyring, key_id
from rhc_hil.firmware_sim.process import ACCEPTED

from tests.hil_helpers import drive_on_its_own_bus

KEY = bytes(range(16))
STALL_S = 0.5  # past PENDING_S, within READ_LAG_MAX_S
assert PENDING_S < STALL_S < READ_LAG_MAX_S


def test_the_arrival_is_the_read_less_the_frames_age_held_to_the_lag_bound():
    assert arrival_time(1000.0, 50.0, 1000.3) == pytest.approx(49.7)
    assert arrival_time(1000.5, 50.0, 1000.3) == 50.0  # a stamp ahead of our clock: age 0
    # a stamp from a clock far behind ours: held to the bound, the same shift for every frame
    assert arrival_time(1.0, 50.0, 1000.0) == arrival_time(2.0, 51.0, 1001.0) - 1.0 == 50.0 - READ_LAG_MAX_S


def test_housekeeping_during_a_stall_leaves_a_frame_whose_authenticator_is_still_unread(tmp_path, monkeypatch):
    monkeypatch.setenv("RHC_HIL_STATE_DIR", str(tmp_path))
    create_key_state(key_id(KEY))
    controller = Security(Keyring.from_master(KEY), 1, "Controller", frozenset())
    drive = Security(Keyring.from_master(KEY), 1, "Firmware", ACCEPTED)
    decoder = Decoder(1, accept=ACCEPTED, verifier=drive.verifier)
    encoder = Encoder(1, controller.authenticator)
    *sync, frame, tag = encoder.frames("WheelCmd", 10.0, Plan=0, Remaining=0, LeftSpeed=1.0, RightSpeed=1.0,
                                       ActAt=1.0)
    for msg in sync:
        decoder.decode(msg, 10.0)
    assert decoder.decode(frame, 10.0) is None  # waits for its authenticator
    drive.housekeeping(10.0 + STALL_S)  # the reader's loop, run late: the tag is still in the socket
    released = decoder.decode(tag, 10.001)
    assert released is not None and released.name == "WheelCmd"


@pytest.mark.slow
def test_a_keyed_drive_stopped_between_a_move_and_its_authenticator_takes_every_move(tmp_path, monkeypatch):
    """The drive, a process of its own, is stopped (SIGSTOP) for STALL_S just after it read
    a move's frame; the authenticator, sent 30 ms after the frame, waits in its socket until
    it runs again. Every move verifies. (A drive that the host delayed past those 30 ms
    reads both after the stop, and the test then passes whichever clock the pairing uses.)"""
    monkeypatch.setenv("RHC_HIL_STATE_DIR", str(tmp_path / "state"))
    key = tmp_path / "key"
    key.write_text(KEY.hex() + "\n")
    key.chmod(0o600)
    create_key_state(key_id(KEY))
    moves = 5
    with drive_on_its_own_bus("--key", str(key), "--watchdog", "30", "--no-telemetry",
                              "--out", str(tmp_path)) as (firmware, channel):
        bus = open_bus("remote", channel)
        try:
            encoder = Encoder(1, Security(Keyring.from_master(KEY), 1, "Controller", frozenset()).authenticator)
            for plan in range(moves):
                now = time.monotonic()
                *rest, tag = encoder.frames("WheelCmd", now, Plan=plan, Remaining=0, LeftSpeed=1.0,
                                            RightSpeed=1.0, ActAt=wrapped_time(now))
                for msg in rest:
                    bus.send(msg)
                time.sleep(0.03)  # the drive, idle, reads the frame; the two stay within PAIR_WINDOW_S
                firmware.send_signal(signal.SIGSTOP)
                bus.send(tag)
                time.sleep(STALL_S)
                firmware.send_signal(signal.SIGCONT)
                time.sleep(0.3)
        finally:
            bus.shutdown()
        firmware.send_signal(signal.SIGTERM)
        _, err = firmware.communicate(timeout=60)
        assert firmware.returncode == 0, err
    report = json.loads((tmp_path / "firmware.json").read_text())
    auth = report["authentication"]
    assert auth["verified"].get("WheelCmd", 0) == moves, json.dumps(auth)
    assert auth["unpaired_authenticators"] == 0 and report["refusals_by_cause"].get("unauthenticated", 0) == 0, auth
