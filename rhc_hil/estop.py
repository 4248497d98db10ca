"""`rhc-hil estop`: the operator's e-stop and its reset, each a deliberate act of its own.

`rhc-hil estop --node N` sends an Estop frame; `rhc-hil estop --clear --node N` sends the
distinct EstopClear request, which is the only way out of ESTOP (no controller sends it).
Both then watch the firmware's heartbeat and succeed only when it shows the new state.
"""

from __future__ import annotations

import random
import sys
import time

from rhc_hil.bus.connect import open_bus
from rhc_hil.bus.protocol import COUNTER_MODULO, STATE_NAMES, Decoder, Encoder, send_frame

REPEATS = 3  # consecutive E2E counters from a random start: one of them is always accepted
OPERATOR_REASON = 1


def estop(interface: str | None, channel: str | None, node: int, clear: bool, timeout: float) -> int:
    """Send Estop (or with `clear` EstopClear) to `node`, then wait up to `timeout` for the
    heartbeat to confirm it: 0 when it does, 1 (and one line) when it does not."""
    name = "EstopClear" if clear else "Estop"
    signals = {} if clear else {"Reason": OPERATOR_REASON}
    bus = open_bus(interface, channel)
    try:
        encoder = Encoder(node)
        # the firmware checks each sender's counter; a fresh tool does not know where it stands,
        # and the request is idempotent, so it goes out on REPEATS consecutive counters
        encoder.seed_counter(name, random.randrange(COUNTER_MODULO))
        for _ in range(REPEATS):
            if not send_frame(bus, encoder, name, 0.1, **signals):
                print(f"rhc-hil estop: error: could not send {name} on the bus", file=sys.stderr)
                return 1
        decoder = Decoder(node, accept=frozenset({"Heartbeat"}))
        deadline = time.monotonic() + timeout
        state = None
        while time.monotonic() < deadline:
            msg = bus.recv(timeout=0.1)
            frame = decoder.decode(msg) if msg is not None else None
            if frame is None or frame.name != "Heartbeat":
                continue
            state = STATE_NAMES.get(int(frame.signals["State"]), "?")
            if (state == "ESTOP") != clear:
                what = "cleared: READY, still until a controller sends a new plan" if clear else "ESTOP"
                print(f"rhc-hil estop: node {node}: {what if state != 'RUNNING' else state}")
                return 0
        seen = f"its state is {state}" if state else "no heartbeat was seen"
        print(f"rhc-hil estop: error: node {node} did not confirm {name} within {timeout:g} s "
              f"({seen})", file=sys.stderr)
        return 1
    finally:
        bus.shutdown()
