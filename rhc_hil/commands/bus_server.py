"""`rhc-hil bus-server`: host the loopback fallback CAN bus (for python-can's remote interface)."""

from __future__ import annotations

import argparse
import sys
import time

from rhc_hil.argtypes import add_wire_arguments, check_wire_arguments, port_number


def register(sub: argparse._SubParsersAction) -> None:
    """The server's options."""
    from rhc_hil.bus.connect import FALLBACK_PORT

    parser = sub.add_parser("bus-server", help="host the loopback fallback CAN bus (for python-can's remote interface)")
    parser.add_argument("--port", type=port_number, default=FALLBACK_PORT)
    add_wire_arguments(parser)
    parser.add_argument("--report", default=None, metavar="FILE",
                        help="with --bitrate: write the bus's load and queueing delays here (JSON, each second)")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Host the bus until Ctrl-C or SIGTERM."""
    from rhc_hil.bus.connect import start_fallback_server

    check_wire_arguments(args, "rhc-hil bus-server")
    if args.report and args.bitrate is None:
        print("rhc-hil bus-server: error: --report needs --bitrate (an untimed bus has no load to report)",
              file=sys.stderr)
        return 2
    server = start_fallback_server(args.port, bitrate=args.bitrate, data_bitrate=args.data_bitrate,
                                   tx_queue=args.tx_queue, report=args.report)
    timed = f", timed at {args.bitrate} bit/s" if args.bitrate else ""
    print(f"fallback bus on 127.0.0.1:{args.port}{timed}: use --interface remote --channel 127.0.0.1:{args.port}",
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
