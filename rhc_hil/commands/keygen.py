"""`rhc-hil keygen`: a new random master key for --key, in a file only its owner can read, and
the freshness state of its key here; with --roles, each role's own key file per node."""

from __future__ import annotations

import argparse

from rhc_hil.argtypes import node_list


def register(sub: argparse._SubParsersAction) -> None:
    """The key generator's options."""
    parser = sub.add_parser("keygen", help="make a master key for --key (a 0600 file), or each role's key files")
    made = parser.add_mutually_exclusive_group(required=True)
    made.add_argument("--out", metavar="FILE", help="the master key file to create")
    made.add_argument("--from", dest="source", metavar="FILE", help="an existing master key (with --roles)")
    parser.add_argument("--roles", metavar="DIR",
                        help="also write DIR/nodeN-ROLE.key for each role and node: the keys of just the streams that "
                             "role sends and verifies there (a drive's file cannot make an operator's frame, nor "
                             "another node's)")
    parser.add_argument("--nodes", type=node_list, default=[1], metavar="N[-M],...",
                        help="the nodes of --roles (default 1)")
    parser.add_argument("--force", action="store_true", help="replace FILE (or the role files) if it exists")
    parser.set_defaults(func=main, parser=parser)


def main(args: argparse.Namespace) -> int:
    """Write the key (or derive the role files) and say its id (which reveals nothing of the key)."""
    from rhc_hil.bus.keys import create_key_state, load_master, write_new_key, write_role_keys
    from rhc_hil.bus.secoc import key_id

    if args.out is not None:
        identity = write_new_key(args.out, args.force)
        print(f"wrote {args.out} (mode 0600, key id {identity})")
        if args.roles is None:
            return 0
        master = load_master(args.out)
    else:
        if args.roles is None:
            args.parser.error("--from takes --roles DIR")
        master = load_master(args.source)
        create_key_state(key_id(master))
    written = write_role_keys(master, args.roles, args.nodes, args.force)
    print(f"wrote {len(written)} role key files in {args.roles} (mode 0600, key id {key_id(master)}): "
          + ", ".join(p.name for p in written))
    return 0
