"""The subcommands of `rhc-hil`, one module each. Each module's `register(sub)` adds its
parser; its `main(args)` turns the parsed options into the typed values the layer below
takes. argparse lives only here, in rhc_hil.argtypes and in rhc_hil.cli."""

from __future__ import annotations

import argparse

from . import (
    attack,
    bench,
    bus_load,
    bus_server,
    campaign,
    codegen,
    controller,
    estop,
    firmware,
    foxglove,
    inject,
    keygen,
    monitor,
    paper,
    plot,
    record,
    record_bus,
    resume,
    run,
    simulate,
    zenoh_router,
)

SUBCOMMANDS = (simulate, paper, run, campaign, estop, resume, keygen, inject, monitor, foxglove, record, plot, firmware,
               controller, bus_server, bus_load, record_bus, bench, attack, zenoh_router, codegen)


def register_all(sub: argparse._SubParsersAction) -> None:
    """Add every subcommand's parser."""
    for module in SUBCOMMANDS:
        module.register(sub)
