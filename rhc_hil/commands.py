"""Subcommands beyond the offline ones: registered here so cli.py stays short."""

from __future__ import annotations

import argparse


def cmd_bench(args: argparse.Namespace) -> int:
    """Run a benchmark module from bench/."""
    import importlib

    module = importlib.import_module(f"bench.{args.name}")
    return int(module.main(args.rest) or 0)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the subcommands of this module to the parser."""
    bench = sub.add_parser("bench", help="run a benchmark from bench/ (needs the bench extra)")
    bench.add_argument("name", choices=["controller"])
    bench.add_argument("rest", nargs=argparse.REMAINDER)
    bench.set_defaults(func=cmd_bench)
