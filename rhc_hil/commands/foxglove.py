"""`rhc-hil foxglove`: every robot's telemetry served live to Foxglove."""

from __future__ import annotations

import argparse

from rhc_hil.argtypes import UsageError, add_telemetry_arguments, nonnegative_seconds, port_number, robot_name

DEFAULT_PORT = 8765  # Foxglove's own default for a WebSocket connection


def register(sub: argparse._SubParsersAction) -> None:
    """The bridge's options."""
    parser = sub.add_parser("foxglove", help="serve every robot's telemetry live to Foxglove (WebSocket)")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=port_number, default=DEFAULT_PORT,
                        help=f"TCP port (default {DEFAULT_PORT}; 0: a free one)")
    parser.add_argument("--tag", type=robot_name, default=None,
                        help="serve one run's robots only (robotN-TAG), each as robotN, as docs/foxglove-layout.json "
                             "expects (`rhc-hil run --foxglove` passes its own)")
    parser.add_argument("--duration", type=nonnegative_seconds, default=0.0, help="s (0: until Ctrl-C)")
    add_telemetry_arguments(parser, publisher=False)
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Serve until the duration or Ctrl-C; a port that cannot be bound is one line, exit 2."""
    from rhc_hil.telemetry.foxglove_bridge import serve

    try:
        return serve(args.host, args.port, args.zenoh_config, args.duration, args.tag,
                     say=lambda line: print(line, flush=True))
    except RuntimeError as exc:  # the SDK's FoxgloveError: the port is taken, the address not ours
        raise UsageError(f"cannot serve on {args.host}:{args.port}: {str(exc).removeprefix('FoxgloveError: ')}") \
            from None
