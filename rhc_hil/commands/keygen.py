"""`rhc-hil keygen`: a new random master key for --key, in a file only its owner can read."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    """The key generator's options."""
    parser = sub.add_parser("keygen", help="make a master key for --key (a 0600 file)")
    parser.add_argument("--out", required=True, metavar="FILE", help="the key file to create")
    parser.add_argument("--force", action="store_true", help="replace FILE if it exists")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Write the key and say its id (which reveals nothing of the key)."""
    from rhc_hil.bus.keys import write_new_key

    print(f"wrote {args.out} (mode 0600, key id {write_new_key(args.out, args.force)})")
    return 0
