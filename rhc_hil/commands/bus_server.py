"""`rhc-hil bus-server`: host the loopback fallback CAN bus (python-can-remote)."""

from __future__ import annotations

import argparse
import signal
import time

from rhc_hil.argtypes import port_number, raise_interrupt


def register(sub: argparse._SubParsersAction) -> None:
    """The server's options."""
    from rhc_hil.bus.connect import FALLBACK_PORT

    parser = sub.add_parser("bus-server", help="host the loopback fallback CAN bus (python-can-remote)")
    parser.add_argument("--port", type=port_number, default=FALLBACK_PORT)
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Host the bus until Ctrl-C or SIGTERM."""
    from rhc_hil.bus.connect import start_fallback_server

    signal.signal(signal.SIGTERM, raise_interrupt)  # so the finally below stops the server process too
    server = start_fallback_server(args.port)
    print(f"fallback bus on 127.0.0.1:{args.port}: use --interface remote --channel 127.0.0.1:{args.port}",
          flush=True)
    try:
        while server.poll() is None:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        server.terminate()
        server.wait(timeout=5)
    return 0
