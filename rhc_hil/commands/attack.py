"""`rhc-hil attack`: an attacker process on the bus (rogue sender, flood, forged MACs, replay)."""

from __future__ import annotations

import argparse

from rhc_hil.argtypes import add_bus_arguments, add_fd_argument, burst_size, node_id, nonnegative_seconds, positive_hz


def register(sub: argparse._SubParsersAction) -> None:
    """The attacker's options."""
    from rhc_hil.attack import KINDS

    parser = sub.add_parser("attack", help="attack a rig's bus (rogue sender, flood, forged MACs, replay, evict)")
    parser.add_argument("kind", choices=KINDS)
    add_bus_arguments(parser)
    parser.add_argument("--node", type=node_id, default=1, help="the node attacked")
    parser.add_argument("--after", type=nonnegative_seconds, default=0.0, help="start this long after launch, s")
    parser.add_argument("--duration", type=nonnegative_seconds, default=5.0, help="attack for this long, s")
    parser.add_argument("--rate", type=positive_hz, default=None,
                        help="attacks per second (default: rogue 158, flood and forge 1000)")
    parser.add_argument("--log", default=None, help="replay: the python-can log to play back")
    parser.add_argument("--only", type=lambda text: tuple(n for n in text.split(",") if n), default=(),
                        metavar="NAME,...", help="replay: only these messages' frames (DBC names, any node)")
    parser.add_argument("--plain", action="store_true", help="rogue: send no authenticators")
    parser.add_argument("--message", default="WheelCmd",
                        help="forge: the secured message forged (WheelCmd at the drive; Pose, Heartbeat, "
                             "CmdTiming or ClockEcho at the controller)")
    parser.add_argument("--burst", type=burst_size, default=None,
                        help="evict: frames sent after each genuine one (default: one more than a receiver keeps)")
    add_fd_argument(parser)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--report", default=None, metavar="FILE", help="write what was sent as JSON")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Run the attack."""
    from rhc_hil.attack import EVICT_BURST, AttackPlan, attack

    plan = AttackPlan(args.kind, args.node, args.after, args.duration, args.rate, args.log, args.only, args.plain,
                      args.seed, args.message, args.burst or EVICT_BURST, args.fd)
    return attack(plan, args.interface, args.channel, args.report)
