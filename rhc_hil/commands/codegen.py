"""`rhc-hil codegen`: the robust step as embedded C (generated QP, static memory), built,
sized, and checked against the Python step on a recorded closed-loop run."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rhc_hil.argtypes import nonnegative_seconds, positive_count


def register(sub: argparse._SubParsersAction) -> None:
    """The code generator's options."""
    parser = sub.add_parser("codegen", help="generate and build the embedded C step, and check it against Python")
    parser.add_argument("--out", default=None,
                        help="folder for c/ (the standalone tree) and build/ (default: the cache that --solver "
                             "codegen and --controller c use, ~/.cache/rhc-hil/codegen or $RHC_HIL_CODEGEN_CACHE)")
    parser.add_argument("--config", default=None, help="TOML parameter file (its horizon, weights, OSQP settings)")
    parser.add_argument("--horizon", type=positive_count, default=None, help="h, over the config's")
    parser.add_argument("--record-steps", type=positive_count, default=1000,
                        help="closed-loop steps of the Python step to record and replay (default 1000)")
    parser.add_argument("--passes", type=positive_count, default=100,
                        help="replay passes for the timing (default 100: 10^5 steps at 1000 a pass)")
    parser.add_argument("--target-flags", default=None, metavar="FLAGS",
                        help="the compiler's code-generation flags for the target CPU (default: -march=x86-64-v3 "
                             "where this CPU has it; \"\" for the compiler's baseline)")
    parser.add_argument("--delay", type=nonnegative_seconds, default=0.56, help="D of the recorded run, s")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Generate, build, record, replay (rhc_hil.codegen.checked_build); print the figures.
    Exit 1 if the C step disagrees with the Python step on the recording."""
    from rich.console import Console
    from rich.table import Table

    from rhc_hil.codegen import checked_build, default_dir
    from rhc_hil.params import load_params

    params = load_params(args.config)
    if args.horizon is not None:
        params = params.replace("rhc", horizon=args.horizon)
    console = Console(stderr=True)
    out = Path(args.out) if args.out else default_dir(params, args.target_flags)
    report = checked_build(params, out, record_steps=args.record_steps, passes=args.passes,
                           target_flags=args.target_flags, delay_s=args.delay,
                           progress=lambda line: console.print(line, style="dim"))
    replay = report["replay_check"]
    table = Table(title=f"embedded step, h = {params.rhc.horizon}")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for name, value in (("target flags", report["target_flags"] or "(the compiler's baseline)"),
                        ("code (text), bytes", report["code_bytes"]),
                        ("static memory (data + bss), bytes", report["static_bytes"]),
                        ("  of which the solver's workspace", report["workspace_static_bytes"]),
                        ("  of which the step's own buffers", report["step_static_bytes"]),
                        ("recorded steps", replay["steps"]),
                        ("max |u_C - u_Python|", f"{replay['max_abs_diff']:.2e}"),
                        ("status mismatches", replay["status_mismatches"]),
                        (f"C step over {replay['timed_steps']} steps: p50 / p99 / max, us",
                         f"{replay['step_us_p50']:.1f} / {replay['step_us_p99']:.1f} / {replay['step_us_max']:.1f}")):
        table.add_row(name, str(value))
    Console().print(table)
    print(json.dumps({"dir": str(out), "library": report["library"], "agree": replay["agree"]}))
    if not replay["agree"]:
        print(f"rhc-hil: the C step disagrees with Python on {replay['disagreeing_steps']} of {replay['steps']} "
              f"steps (first: {replay['first_disagreeing_step']})", file=sys.stderr)
        return 1
    return 0
