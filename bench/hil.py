"""HIL timing beside the host's own: `rhc-hil run` at Ts = 0.01 s (and any other --ts), with
each solver, several runs, the solvers alternating, each run with its bare timing sentinel.

    python -m bench.hil [--runs 3] [--ts 0.01] [--solver osqp --solver codegen] [--duration 20]

A run's timing is only judged against the sentinel that ran beside it: the host stalls, and
how badly changes by the hour. Each run is held to three bounds:

* overruns: the controller's share of periods that overran within OVERRUN_EXCESS of the
  sentinel's (a deadline the controller missed, against one the bare loop missed);
* wake-up lateness p99 within LATENESS_MARGIN_S of the sentinel's;
* tracking: RMS position error over t >= 10 s within RMS_BOUND_M.

Each run is one injection case (rhc_hil/campaign/injection.py). Prints one row per run
and writes bench/results/hil.json. A run that fails to complete is a row with its error,
and the bench exits 1.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from rich.console import Console
from rich.table import Table

from bench.fleet import OVERRUN_EXCESS
from rhc_hil.campaign.injection import CaseFailed, run_case

RESULTS = Path(__file__).with_name("results") / "hil.json"
LATENESS_MARGIN_S = 0.001
RMS_BOUND_M = 0.001
SOLVERS = ("osqp", "codegen")


def run_once(ts: float, solver: str, duration: float, delay: float) -> dict:
    """One `rhc-hil run` (the campaign engine's); its figures against its sentinel's, and the
    three verdicts."""
    row = {"ts": ts, "solver": solver}
    with tempfile.TemporaryDirectory() as tmp:
        try:
            summary = run_case(Path(tmp), delay, "firmware", duration_s=duration,
                               extra=("--ts", str(ts), "--solver", solver, "--no-figures"))
        except CaseFailed as failure:
            return {**row, "error": str(failure).splitlines()[-1]}
    host = summary.get("host")
    if not host:
        return {**row, "error": "the run has no sentinel figures"}
    overrun_share = summary["overruns"] / max(summary["periods"], 1)
    row.update({
        "periods": summary["periods"], "overruns": summary["overruns"],
        "sentinel_periods": host["periods"], "sentinel_overruns": host["overruns"],
        "overrun_share_over_sentinel": overrun_share - (host["overrun_fraction"] or 0.0),
        "lateness_p99_s": summary["lateness_s_p99"], "sentinel_lateness_p99_s": host["lateness_s_p99"],
        "host_stalls_over_20ms": host["stalls_over_20ms"], "host_gap_max_s": host["gap_max_s"],
        "step_time_us_p50": summary["step_time_us_p50"], "step_time_us_p99": summary["step_time_us_p99"],
        "identify_time_us_p99": summary.get("identify_time_us_p99"),
        "rms_position_error_m": summary["rms_position_error_m"], "capped_solves": summary["capped_solves"],
    })
    row["overruns_met"] = row["overrun_share_over_sentinel"] <= OVERRUN_EXCESS
    row["lateness_met"] = row["lateness_p99_s"] <= row["sentinel_lateness_p99_s"] + LATENESS_MARGIN_S
    row["rms_met"] = row["rms_position_error_m"] is not None and row["rms_position_error_m"] <= RMS_BOUND_M
    return row


def _mm(metres: float | None) -> str:
    """A length in mm, or n/a (a run too short for the RMS over t >= 10 s)."""
    return "n/a" if metres is None else f"{metres * 1e3:.2f}"


def main(argv: list[str] | None = None) -> int:
    """Run the solvers in turn, --runs times at each --ts; tabulate; write the JSON."""
    parser = argparse.ArgumentParser(prog="python -m bench.hil")
    parser.add_argument("--runs", type=int, default=3, help="runs per solver and period")
    parser.add_argument("--ts", type=float, action="append", help="control period, s (repeatable; default 0.01)")
    parser.add_argument("--solver", action="append", choices=SOLVERS, help="repeatable; default both")
    parser.add_argument("--duration", type=float, default=20.0, help="s per run")
    parser.add_argument("--delay", type=float, default=0.56, help="injected actuation delay, s")
    args = parser.parse_args(argv)
    if args.runs < 1 or not 0 < args.duration <= 3600:
        parser.error("--runs must be >= 1 and --duration in (0, 3600] s")
    periods, solvers = args.ts or [0.01], args.solver or list(SOLVERS)
    console = Console(width=max(Console().width, 120))  # the table is wide; a pipe gets 120 columns
    rows = []
    total = len(periods) * len(solvers) * args.runs
    try:
        for ts in periods:
            for run in range(args.runs):
                for solver in solvers:
                    console.print(f"run {len(rows) + 1} of {total}: Ts = {ts} s, {solver}, {args.duration:g} s",
                                  style="dim")
                    rows.append({"run": run + 1, **run_once(ts, solver, args.duration, args.delay)})
    except KeyboardInterrupt:
        console.print("interrupted: nothing written")
        return 130
    table = Table(title=f"HIL timing beside the sentinel, D = {args.delay} s, {args.duration:g} s per run")
    for col in ("Ts, s", "solver", "run", "overruns (sentinel)", "share over sentinel", "lateness p99, ms "
                "(sentinel)", "step p50 / p99, us", "RMS, mm", "bounds met"):
        table.add_column(col, justify="right")
    for r in rows:
        if "error" in r:
            table.add_row(str(r["ts"]), r["solver"], str(r["run"]), r["error"], "", "", "", "", "no")
            continue
        met = [name for name in ("overruns", "lateness", "rms") if r[f"{name}_met"]]
        table.add_row(str(r["ts"]), r["solver"], str(r["run"]),
                      f"{r['overruns']}/{r['periods']} ({r['sentinel_overruns']}/{r['sentinel_periods']})",
                      f"{r['overrun_share_over_sentinel'] * 100:+.2f} %",
                      f"{r['lateness_p99_s'] * 1e3:.2f} ({r['sentinel_lateness_p99_s'] * 1e3:.2f})",
                      f"{r['step_time_us_p50']:.0f} / {r['step_time_us_p99']:.0f}",
                      _mm(r["rms_position_error_m"]), "all" if len(met) == 3 else ", ".join(met) or "none")
    console.print(table)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"duration_s": args.duration, "delay_s": args.delay,
                                   "bounds": {"overrun_share_over_sentinel": OVERRUN_EXCESS,
                                              "lateness_p99_over_sentinel_s": LATENESS_MARGIN_S,
                                              "rms_position_error_m": RMS_BOUND_M},
                                   "rows": rows}, indent=2) + "\n")
    print(f"wrote {RESULTS}")
    return 1 if any("error" in r for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
