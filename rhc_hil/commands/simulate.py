"""`rhc-hil simulate`: the offline closed loop with an exact input delay."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rhc_hil.argtypes import (
    UsageError,
    add_figures_argument,
    add_solver_argument,
    nonnegative_seconds,
    parse_pose,
    positive_seconds,
    wants_figures,
)
from rhc_hil.params import MODES


def register(sub: argparse._SubParsersAction) -> None:
    """The simulation's options."""
    sim = sub.add_parser("simulate", help="offline closed loop with an exact input delay")
    sim.add_argument("--trajectory", default="eight", help="eight, circle, line or a CSV of t,x,y")
    sim.add_argument("--reverse", action="store_true", help="drive the trajectory backwards (Eq. 19 sign)")
    sim.add_argument("--delay", type=nonnegative_seconds, default=0.0, help="input delay D, seconds")
    sim.add_argument("--plant-delay", type=nonnegative_seconds, default=None,
                     help="delay of the simulated plant if not D (e.g. gamma, for the paper's figures)")
    sim.add_argument("--mode", choices=MODES, default="robust")
    sim.add_argument("--duration", type=positive_seconds, default=60.0)
    sim.add_argument("--start", default=None, help="X,Y,THETA (default: the trajectory's paper start pose)")
    sim.add_argument("--wheel-dynamics", action="store_true", help="plant with Eq. 10 dynamics and PI wheel loops")
    sim.add_argument("--config", default=None, help="TOML parameter file")
    sim.add_argument("--out", default="out/simulate")
    add_figures_argument(sim)
    add_solver_argument(sim)
    sim.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Offline closed loop: log.csv, summary.json and figures in --out."""
    import sys

    from rhc_hil.sim_spec import SimSpec, SpecError, run_simulation
    from rhc_hil.simulate import write_outputs

    try:
        spec = SimSpec(trajectory=args.trajectory, reverse=args.reverse, mode=args.mode, delay_s=args.delay,
                       plant_delay_s=args.plant_delay, duration_s=args.duration,
                       start=parse_pose(args.start) if args.start else None, wheel_dynamics=args.wheel_dynamics,
                       config=args.config, solver=args.solver)
    except SpecError as exc:
        raise UsageError(str(exc)) from None
    result = run_simulation(spec, lambda line: print(line, file=sys.stderr))
    write_outputs(result, Path(args.out), figures=wants_figures(args))
    print(json.dumps(result.summary, indent=2))
    return 0
