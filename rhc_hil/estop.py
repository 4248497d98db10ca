"""`rhc-hil estop`: the operator's e-stop and its reset, each a deliberate act of its own.

`rhc-hil estop --node N` sends an Estop frame; `rhc-hil estop --clear --node N` sends the
distinct EstopClear request, which is the only way out of ESTOP (no controller sends it).
Both then watch the firmware's heartbeat and succeed only when it shows the new state.
"""

from __future__ import annotations

import argparse
import random
import sys
import time

from bus.connect import open_bus
from bus.protocol import COUNTER_MODULO, STATE_NAMES, Decoder, Encoder, send_frame

REPEATS = 3  # consecutive E2E counters from a random start: one of them is always accepted
OPERATOR_REASON = 1


def cmd_estop(args: argparse.Namespace) -> int:
    """Send Estop (or EstopClear), then wait for the heartbeat to confirm it."""
    from .cli import UsageError

    if not 0 <= args.node < 64:
        raise UsageError(f"--node must be in 0..63, got {args.node}")
    name = "EstopClear" if args.clear else "Estop"
    signals = {} if args.clear else {"Reason": OPERATOR_REASON}
    bus = open_bus(args.interface, args.channel)
    try:
        encoder = Encoder(args.node)
        # the firmware checks each sender's counter; a fresh tool does not know where it stands,
        # and the request is idempotent, so it goes out on REPEATS consecutive counters
        encoder.seed_counter(name, random.randrange(COUNTER_MODULO))
        for _ in range(REPEATS):
            if not send_frame(bus, encoder, name, 0.1, **signals):
                print(f"rhc-hil estop: error: could not send {name} on the bus", file=sys.stderr)
                return 1
        decoder = Decoder(args.node, accept=frozenset({"Heartbeat"}))
        deadline = time.monotonic() + args.timeout
        state = None
        while time.monotonic() < deadline:
            msg = bus.recv(timeout=0.1)
            frame = decoder.decode(msg) if msg is not None else None
            if frame is None or frame.name != "Heartbeat":
                continue
            state = STATE_NAMES.get(int(frame.signals["State"]), "?")
            if (state == "ESTOP") != args.clear:
                what = "cleared: READY, still until a controller sends a new plan" if args.clear else "ESTOP"
                print(f"rhc-hil estop: node {args.node}: {what if state != 'RUNNING' else state}")
                return 0
        seen = f"its state is {state}" if state else "no heartbeat was seen"
        print(f"rhc-hil estop: error: node {args.node} did not confirm {name} within {args.timeout:g} s "
              f"({seen})", file=sys.stderr)
        return 1
    finally:
        bus.shutdown()
