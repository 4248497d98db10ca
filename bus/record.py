"""Record a bus to a python-can log file (candump .log, .asc or .blf)."""

from __future__ import annotations

import signal
import time

import can

from .connect import BusError, ReconnectingBus

FORMATS = (".log", ".asc", ".blf")
READY = "recording "  # how the line that says the recorder hears the bus begins


def record(interface: str | None, channel: str | None, out: str, duration: float) -> int:
    """Write every frame seen until --duration or Ctrl-C/SIGTERM. Prints a line once the bus is
    open and the log with it (from then on every frame is recorded), and the count at the end.

    The recording survives the bus going away and coming back (it reopens it)."""
    if not out.endswith(FORMATS):
        raise BusError(f"--out must end in one of {', '.join(FORMATS)}, got {out}")
    try:
        logger = can.Logger(out)
    except OSError as exc:
        raise BusError(f"--out {out}: {exc.strerror or exc}") from None
    bus = ReconnectingBus(interface, channel)
    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    frames = 0
    end = time.monotonic() + duration if duration else None
    with logger:
        print(f"{READY}{interface or 'configured'}:{channel or ''} to {out}", flush=True)
        try:
            while not stop["now"] and (end is None or time.monotonic() < end):
                msg = bus.recv(timeout=0.1)
                if msg is not None:
                    logger(msg)
                    frames += 1
        except KeyboardInterrupt:
            pass
        finally:
            bus.shutdown()
    outages = f", {bus.outages} bus outage(s)" if bus.outages else ""
    print(f"recorded {frames} frames to {out}{outages}")
    return 0
