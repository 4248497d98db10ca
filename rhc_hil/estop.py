"""The operator's requests, each a deliberate act of its own: `rhc-hil estop --node N` sends an
Estop; `rhc-hil estop --clear` the distinct EstopClear, the only way out of ESTOP (to HELD,
still); `rhc-hil resume` the Resume that restarts a HELD drive. No controller sends the last
two. Each then watches the firmware's heartbeat and succeeds only when it shows the new state.

With a key the operator is a sender of its own (role Operator, its own stream keys and a new
freshness epoch each time), and it believes only an authenticated heartbeat.
"""

from __future__ import annotations

import random
import sys
import time

from rhc_hil.bus.connect import open_bus
from rhc_hil.bus.keys import open_security
from rhc_hil.bus.protocol import COUNTER_MODULO, ESTOP_REASON_OPERATOR, STATE_NAMES, Decoder, Encoder, send_frame

REPEATS = 3  # consecutive E2E counters from a random start: one of them is always accepted
# what the heartbeat shows once the request took effect
CONFIRMED = {"Estop": ("ESTOP",), "EstopClear": ("HELD", "READY", "RUNNING"), "Resume": ("READY", "RUNNING")}
SAID = {"Estop": "ESTOP", "EstopClear": "cleared: HELD, still until `rhc-hil resume`",
        "Resume": "resumed: READY, a controller's next plan drives it"}
PROGRAM = {"Estop": "rhc-hil estop", "EstopClear": "rhc-hil estop", "Resume": "rhc-hil resume"}


def operator_request(interface: str | None, channel: str | None, node: int, name: str, timeout: float,
                     key: str | None = None) -> int:
    """Send `name` (Estop, EstopClear or Resume) to `node`, then wait up to `timeout` for the
    heartbeat to confirm it: 0 when it does, 1 (and one line) when it does not."""
    program = PROGRAM[name]
    signals = {"Reason": ESTOP_REASON_OPERATOR} if name == "Estop" else {}
    security = open_security(key, node, "Operator", frozenset({"Heartbeat"}))
    bus = open_bus(interface, channel)
    try:
        encoder = Encoder(node, security.authenticator if security else None)
        # the firmware checks each sender's counter; a fresh tool does not know where it stands,
        # and the request is idempotent, so it goes out on REPEATS consecutive counters
        encoder.seed_counter(name, random.randrange(COUNTER_MODULO))
        for _ in range(REPEATS):
            if not send_frame(bus, encoder, name, 0.1, **signals):
                print(f"{program}: error: could not send {name} on the bus", file=sys.stderr)
                return 1
        decoder = Decoder(node, accept=frozenset({"Heartbeat"}), verifier=security.verifier if security else None)
        deadline = time.monotonic() + timeout
        state = None
        while time.monotonic() < deadline:
            msg = bus.recv(timeout=0.1)
            now = time.monotonic()
            frame = decoder.decode(msg, now) if msg is not None else None
            if frame is None or frame.name != "Heartbeat":
                continue
            state = STATE_NAMES.get(int(frame.signals["State"]), "?")
            if state in CONFIRMED[name]:
                print(f"{program}: node {node}: {SAID[name] if state == CONFIRMED[name][0] else state}")
                return 0
        seen = f"its state is {state}" if state else (
            "no authenticated heartbeat was seen" if security else "no heartbeat was seen")
        if security is None and decoder.rejected["auth_without_key"]:
            seen = "the firmware authenticates its frames: give --key"
        print(f"{program}: error: node {node} did not confirm {name} within {timeout:g} s ({seen})", file=sys.stderr)
        return 1
    finally:
        bus.shutdown()
        if security is not None:
            security.housekeeping(time.monotonic(), final=True)
