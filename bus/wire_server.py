"""The fallback bus server: a python-can-remote server (bus/remote_hub.py) on one bus, in one
thread. With a bit rate its clients are the nodes of one bit-timed bus (bus/arbiter.py);
without one, every frame reaches the others at once, as on python-can's virtual bus. Run by
bus/connect.start_fallback_server:

    python -m rhc_hil.bus.wire_server --port P [--bitrate 500000 [--data-bitrate 2000000]
                                      [--tx-queue 32] [--report FILE]]

It serves until SIGTERM or SIGINT, then writes the bus's last report.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from rhc_hil.bus.arbiter import Arbiter
from rhc_hil.bus.lifetime import stop_with_parent
from rhc_hil.bus.remote_hub import RemoteHub
from rhc_hil.bus.wire_bus import DEFAULT_TX_QUEUE, write_report_file

CHANNEL = "rhc-hil"


def main(argv: list[str] | None = None) -> int:
    """Serve the bus until SIGTERM or SIGINT."""
    stop_with_parent()
    parser = argparse.ArgumentParser(prog="python -m rhc_hil.bus.wire_server")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--bitrate", type=int, default=None)
    parser.add_argument("--data-bitrate", type=int, default=None)
    parser.add_argument("--tx-queue", type=int, default=DEFAULT_TX_QUEUE)
    parser.add_argument("--report", default=None)
    args = parser.parse_args(argv)
    arbiter = None
    if args.bitrate is None:
        info = f"{CHANNEL}: every frame at once (no bit timing)"
    else:
        try:
            arbiter = Arbiter(args.bitrate, args.data_bitrate, args.tx_queue)
        except ValueError as error:
            print(f"wire_server: error: {error}", file=sys.stderr)
            return 2
        data = f", data {args.data_bitrate}" if args.data_bitrate else ""
        info = f"rhc-wire {CHANNEL} at {args.bitrate} bit/s{data}"

    def report(figures: dict) -> None:
        if args.report:
            write_report_file(args.report, {"channel": CHANNEL, **figures})

    try:
        hub = RemoteHub(args.host, args.port, info, arbiter, fd=arbiter is None or args.data_bitrate is not None,
                        on_report=report if args.report else None)
    except OSError as error:
        print(f"wire_server: error: cannot listen on {args.host}:{args.port}: {error.strerror}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        hub.serve(stop.is_set)
    finally:
        hub.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
