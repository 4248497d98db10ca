"""The fallback bus server: python-can-remote's server. With a bit rate each client is a node
on one bit-timed `rhc-wire` bus (bus/wire_bus.py); without one, on python-can's virtual bus,
which delivers every frame at once. Run by bus/connect.start_fallback_server:

    python -m rhc_hil.bus.wire_server --port P [--bitrate 500000 [--data-bitrate 2000000]
                                      [--tx-queue 32] [--report FILE]]

It serves until SIGTERM or SIGINT, then writes the wire's last report.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from can_remote.server import RemoteServer
from rhc_hil.bus.lifetime import stop_with_parent
from rhc_hil.bus.wire_bus import DEFAULT_TX_QUEUE, hold_wire, release_wire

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
    wire = None
    if args.bitrate is None:
        config = {"interface": "virtual", "channel": CHANNEL}
    else:
        try:
            wire = hold_wire(CHANNEL, args.bitrate, args.data_bitrate, args.tx_queue, args.report)
        except ValueError as error:
            print(f"wire_server: error: {error}", file=sys.stderr)
            return 2
        config = {"interface": "rhc-wire", "channel": CHANNEL, "bitrate": args.bitrate, "tx_queue": args.tx_queue}
        if args.data_bitrate:
            config["data_bitrate"] = args.data_bitrate
    server = RemoteServer(args.host, args.port, **config)
    stop = threading.Event()

    def _stop(*_) -> None:
        stop.set()
        threading.Thread(target=server.shutdown, daemon=True).start()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        server.serve_forever(poll_interval=0.2)
    finally:
        server.server_close()
        if wire is not None:
            release_wire(wire)
    return 0


if __name__ == "__main__":
    sys.exit(main())
