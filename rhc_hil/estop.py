"""The operator's requests, each a deliberate act of its own: `rhc-hil estop --node N` sends an
Estop; `rhc-hil estop --clear` the distinct EstopClear, the only way out of ESTOP (to HELD,
still); `rhc-hil resume` the Resume that restarts a HELD drive. No controller sends the last
two. Each then watches the firmware's heartbeat and succeeds only when it shows the new state.

A stop goes out at once. A reset names the latch it resets (the heartbeat's Latch), so it is
sent only once a heartbeat has shown the drive's state and latch: one made for another stop
is refused by the drive. With a key the operator is a sender of its own (role Operator, its
own stream keys and a new freshness epoch each time), it believes only an authenticated
heartbeat, and it sends each request once: no spare valid frame is left on the bus.
"""

from __future__ import annotations

import random
import sys
import time

from rhc_hil.bus.connect import open_bus
from rhc_hil.bus.keys import open_security
from rhc_hil.bus.protocol import COUNTER_MODULO, ESTOP_REASON_OPERATOR, STATE_NAMES, Decoder, Encoder, send_frame

REPEATS = 3  # without a key: consecutive E2E counters from a random start, one of which is always taken
# what the heartbeat shows once the request took effect
CONFIRMED = {"Estop": ("ESTOP",), "EstopClear": ("HELD", "READY", "RUNNING"), "Resume": ("READY", "RUNNING")}
# the states a reset acts on
RESETS = {"EstopClear": ("ESTOP",), "Resume": ("HELD", "FAULT")}
SAID = {"Estop": "ESTOP", "EstopClear": "cleared: HELD, still until `rhc-hil resume`",
        "Resume": "resumed: READY, a controller's next plan drives it"}
VERB = {"EstopClear": "clear", "Resume": "resume"}
PROGRAM = {"Estop": "rhc-hil estop", "EstopClear": "rhc-hil estop", "Resume": "rhc-hil resume"}


class _Heartbeats:
    """The node's heartbeats as the operator believes them (authenticated, with a key)."""

    def __init__(self, bus, decoder: Decoder) -> None:
        self.bus, self.decoder = bus, decoder
        self.state: str | None = None
        self.latch: int | None = None

    def next(self, deadline: float) -> bool:
        """Read until a heartbeat or the deadline; whether one came."""
        while time.monotonic() < deadline:
            msg = self.bus.recv(timeout=0.1)
            frame = self.decoder.decode(msg, time.monotonic()) if msg is not None else None
            if frame is not None and frame.name == "Heartbeat":
                self.state = STATE_NAMES.get(int(frame.signals["State"]), "?")
                self.latch = int(frame.signals["Latch"])
                return True
        return False


def operator_request(interface: str | None, channel: str | None, node: int, name: str, timeout: float,
                     key: str | None = None, new_state: bool = False) -> int:
    """Send `name` (Estop, EstopClear or Resume) to `node`, then wait up to `timeout` for the
    heartbeat to confirm it: 0 when it does, 1 (and one line) when it does not."""
    program = PROGRAM[name]
    security = open_security(key, node, "Operator", frozenset({"Heartbeat"}), new_state=new_state)
    bus = open_bus(interface, channel)
    try:
        encoder = Encoder(node, security.authenticator if security else None)
        decoder = Decoder(node, accept=frozenset({"Heartbeat"}), verifier=security.verifier if security else None)
        heartbeats = _Heartbeats(bus, decoder)
        deadline = time.monotonic() + timeout
        signals = {"Reason": ESTOP_REASON_OPERATOR}
        if name != "Estop":
            if not heartbeats.next(deadline):
                return _fail(program, node, name, timeout, security, decoder, None, sent=False)
            if heartbeats.state in CONFIRMED[name]:
                print(f"{program}: node {node}: {heartbeats.state} (no stop to {VERB[name]})")
                return 0
            if heartbeats.state not in RESETS[name]:
                print(f"{program}: error: node {node} is {heartbeats.state}: {name} acts on "
                      f"{' or '.join(RESETS[name])} only; nothing sent", file=sys.stderr)
                return 1
            signals = {"Latch": heartbeats.latch}
        # without a key the firmware checks each sender's E2E counter, and a fresh tool does not
        # know where it stands: the request goes out on REPEATS consecutive counters. With a key
        # the freshness value is the check, and the request goes out once.
        encoder.seed_counter(name, random.randrange(COUNTER_MODULO))
        for _ in range(1 if security else REPEATS):
            if not send_frame(bus, encoder, name, 0.1, **signals):
                print(f"{program}: error: could not send {name} on the bus", file=sys.stderr)
                return 1
        while heartbeats.next(deadline):
            if heartbeats.state in CONFIRMED[name]:
                state = heartbeats.state
                print(f"{program}: node {node}: {SAID[name] if state == CONFIRMED[name][0] else state}")
                return 0
        return _fail(program, node, name, timeout, security, decoder, heartbeats.state, sent=True)
    finally:
        bus.shutdown()
        if security is not None:
            security.housekeeping(time.monotonic(), final=True)


def _fail(program: str, node: int, name: str, timeout: float, security, decoder: Decoder, state: str | None,
          sent: bool) -> int:
    """The one line of a request the drive did not confirm; 1."""
    seen = f"its state is {state}" if state else (
        "no authenticated heartbeat was seen" if security else "no heartbeat was seen")
    if security is None and decoder.rejected["auth_without_key"]:
        seen = "the firmware authenticates its frames: give --key"
    if not sent:
        seen += "; nothing sent: a reset names the stop it resets, which only the drive's heartbeat tells"
    print(f"{program}: error: node {node} did not confirm {name} within {timeout:g} s ({seen})", file=sys.stderr)
    return 1
