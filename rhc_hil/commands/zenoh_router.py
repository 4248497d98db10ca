"""`rhc-hil zenoh-router`: a Zenoh router in this process (eclipse-zenoh has no zenohd on
PyPI), for telemetry between hosts: each process then joins it with a client config."""

from __future__ import annotations

import argparse
import json
import threading

from rhc_hil.argtypes import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    """The router's options."""
    parser = sub.add_parser("zenoh-router", help="run a Zenoh router (telemetry across hosts)")
    parser.add_argument("--listen", default="tcp/127.0.0.1:7447", help="endpoint, e.g. tcp/10.77.0.2:7447")
    parser.add_argument("--client-config", default=None, metavar="FILE",
                        help="write a json5 client config that joins this router, for --zenoh-config")
    parser.set_defaults(func=main)


def client_config(endpoint: str) -> dict:
    """A Zenoh client's config that joins the router at `endpoint`, multicast scouting off."""
    return {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}}


def main(args: argparse.Namespace) -> int:
    """Serve until Ctrl-C or SIGTERM."""
    import zenoh

    if not args.listen.startswith("tcp/") or ":" not in args.listen[4:]:
        raise UsageError(f"--listen is tcp/HOST:PORT, not {args.listen!r}")
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps([args.listen]))
    session = zenoh.open(config)
    if args.client_config:
        with open(args.client_config, "w") as handle:
            json.dump(client_config(args.listen), handle, indent=2)
    print(f"zenoh router on {args.listen}", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    return 0
