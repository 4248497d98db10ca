"""`rhc-hil bench NAME`: a benchmark from the repository's bench/ folder (not installed)."""

from __future__ import annotations

import argparse

from rhc_hil.argtypes import UsageError


def register(sub: argparse._SubParsersAction) -> None:
    """The bench's options."""
    parser = sub.add_parser("bench", help="run a benchmark from bench/ (from the repository; needs the bench extra)")
    parser.add_argument("name", choices=["controller", "hil", "telemetry", "repeat", "soak", "injection", "gateway"])
    parser.add_argument("rest", nargs=argparse.REMAINDER)
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run bench/NAME.py's main with the rest of the arguments."""
    import importlib

    try:
        module = importlib.import_module(f"bench.{args.name}")
    except ModuleNotFoundError as exc:
        raise UsageError(f"bench/ is not importable here ({exc}): run it from the repository") from None
    return int(module.main(args.rest) or 0)
