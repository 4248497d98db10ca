"""`rhc-hil bench NAME`: a benchmark from the repository's bench/ folder (not installed)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rhc_hil.argtypes import UsageError

BENCHES = ("attacks", "controller", "fleet", "gateway", "hil", "injection", "mutants", "repeat", "robustness",
           "secoc", "soak", "spread", "telemetry")


def register(sub: argparse._SubParsersAction) -> None:
    """The bench's options."""
    parser = sub.add_parser("bench", help="run a benchmark from bench/ (from the repository; needs the bench extra)")
    parser.add_argument("name", choices=BENCHES)
    parser.add_argument("rest", nargs=argparse.REMAINDER)
    parser.set_defaults(func=main)


def repository_root() -> Path | None:
    """The checkout that holds bench/: the working directory or one above it, else the one this
    (editable) install runs from."""
    here = Path.cwd().resolve()
    for folder in (here, *here.parents, Path(__file__).resolve().parents[2]):
        if (folder / "bench" / "__init__.py").is_file():
            return folder
    return None


def main(args: argparse.Namespace) -> int:
    """Run bench/NAME.py's main with the rest of the arguments."""
    import importlib

    root = repository_root()
    if root is None:
        raise UsageError("bench/ is not here: run it from a checkout of the repository (pip install -e)")
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    try:
        module = importlib.import_module(f"bench.{args.name}")
    except ModuleNotFoundError as exc:
        raise UsageError(f"bench/{args.name}.py needs what is not installed ({exc}): "
                         'pip install -e ".[bench]"') from None
    return int(module.main(args.rest) or 0)
