"""A CANopen network on the bus a process was told (python-canopen's `Network` over a
`ReconnectingBus`), and a stop event for SIGTERM and SIGINT: the shell both CiA 402
processes share."""

from __future__ import annotations

import logging
import signal
import sys
import threading

import canopen

from .connect import named_bus_can_be_there, open_bus_or_report


def open_canopen(config, program: str) -> canopen.Network | None:
    """A connected canopen.Network on config's --interface/--channel, or None once one line
    for `program` says why not. python-canopen's warnings are quietened to its errors: what
    goes wrong is ours to say, in one line."""
    logging.getLogger("canopen").setLevel(logging.ERROR)
    if not named_bus_can_be_there(config, program):
        return None
    bus = open_bus_or_report(config, program)
    if bus is None:
        return None
    network = canopen.Network(bus)
    network.connect()  # its notifier, on the bus opened above
    return network


CLOSE_WAIT_S = 3.0  # how long leaving the bus may take at the end


def close_canopen(network: canopen.Network, program: str, timeout_s: float = CLOSE_WAIT_S) -> None:
    """`network.disconnect()` (the PDOs stopped, the notifier's thread joined, the bus shut),
    given `timeout_s`: on a loaded host it has hung past a run's 10 s of grace, and a process
    whose files are written ends on time rather than be killed. One line says so."""
    closer = threading.Thread(target=network.disconnect, daemon=True)
    closer.start()
    closer.join(timeout_s)
    if closer.is_alive():
        print(f"rhc-hil {program}: the bus did not close within {timeout_s:g} s: left open as the process ends",
              file=sys.stderr, flush=True)


def stop_on_signals() -> threading.Event:
    """An event that SIGTERM and SIGINT set (a clean stop on Ctrl-C)."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop
