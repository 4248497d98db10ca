"""How a fleet scales on one bit-timed bus: N robots, classic CAN and CAN FD.

    python -m bench.fleet [--robots 1,2,4,8,16] [--duration 30] [--variants classic,fd]
                          [--bitrate 500k] [--data-bitrate 2M] [--keep DIR] [-- RUN_OPTIONS]

Each case is one `rhc-hil run --robots N --bitrate B [--fd --data-bitrate D]` on the
fallback bus, with the bare sentinel beside it (the run starts one). Per case: the bus's
measured load (whole run, and the 100 ms windows' median and maximum), the frames it
dropped, the worst node's latency p99, CPU seconds per robot (controller + drive, per
second of run), overruns against the sentinel's, tracking (the worst robot's RMS and max,
t >= 10 s) and mid-run watchdog trips.

The knee is the first N where a robot misses the single-run bounds (2 mm RMS, 5 mm max), a
mid-run trip happens, or the controllers overrun more than 0.1 % of periods beyond the
sentinel; the table says whether the CPU or the bus was the limit there. Prints a table
and writes bench/results/fleet.json (or --results FILE).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from rich.console import Console
from rich.table import Table

from bench.docblock import marker, write_block
from rhc_hil.run import run_quietly, spec_of
from rhc_hil.runtime.periods import overrun_fraction

RESULTS = Path(__file__).with_name("results") / "fleet.json"
DOC = Path(__file__).resolve().parents[1] / "docs" / "operations.md"
BEGIN, END = marker("fleet", "python -m bench.fleet", "bench/results/fleet.json")
RMS_BOUND_M, MAX_BOUND_M = 0.002, 0.005
OVERRUN_EXCESS = 0.001   # controller overruns beyond the sentinel's, as a fraction of periods
BUS_LIMIT_PCT = 70.0


def one_case(robots: int, fd: bool, args: argparse.Namespace, out: Path) -> dict:
    """Run one fleet and read its fleet.json."""
    argv = ["--robots", str(robots), "--duration", str(args.duration), "--bitrate", args.bitrate, "--no-telemetry",
            "--out", str(out), *args.run_options]
    if fd:
        argv += ["--fd", "--data-bitrate", args.data_bitrate]
    result = run_quietly(spec_of(argv))
    if not result.summary:
        return {"robots": robots, "fd": fd, "exit": result.exit_code, "error": "; ".join(result.failures)[-400:]}
    # a single run's summary is not a fleet's: it is made one of one
    fleet = _fleet_of_one(result.summary, out) if robots == 1 else result.summary
    bots, bus, host = fleet["robots"], fleet.get("bus") or {}, fleet.get("host") or {}
    duration = max(1e-9, args.duration)
    periods = sum(r["periods"] or 0 for r in bots)
    overruns = sum(r["overruns"] or 0 for r in bots)
    cpu = [sum(r["cpu_run_s"].values()) / duration for r in bots if r.get("cpu_run_s")]
    return {
        "robots": robots, "fd": fd, "exit": result.exit_code,
        "load_pct": bus.get("load_pct"), "load_pct_window_p50": bus.get("load_pct_window_p50"),
        "load_pct_window_max": bus.get("load_pct_window_max"), "dropped": bus.get("dropped"),
        "frames_per_s": bus.get("frames", 0) / max(1e-9, bus.get("elapsed_s", 0) or 1e-9),
        "worst_latency_p99_s": max((r["latency_s_p99"] or 0.0) for r in bots),
        "worst_rms_m": max((r["rms_position_error_m"] or 0.0) for r in bots),
        "worst_max_m": max((r["max_position_error_m"] or 0.0) for r in bots),
        "trips_mid_run": sum(r["watchdog_trips_mid_run"] or 0 for r in bots),
        "overrun_fraction": overrun_fraction(periods, overruns),
        "sentinel_overrun_fraction": host.get("overrun_fraction"),
        "cpu_per_robot_per_s": sum(cpu) / len(cpu) if cpu else None,
        "bus_server_cpu_per_s": (fleet["bus_server_cpu_run_s"] / duration
                                 if fleet.get("bus_server_cpu_run_s") is not None else None),
        "start_up_s": fleet.get("start_up_s"),
        "failures": [f for r in bots for f in r["failures"]],
    }


def _fleet_of_one(summary: dict, out: Path) -> dict:
    """A single run's summary in fleet.json's shape (its CPU is not measured)."""
    robot = {"robot": 1, "rms_position_error_m": summary.get("rms_position_error_m"),
             "max_position_error_m": summary.get("max_position_error_m"),
             "latency_s_p99": summary.get("latency_s_p99"), "overruns": summary.get("overruns"),
             "periods": summary.get("periods"), "watchdog_trips_mid_run": summary.get("watchdog_trips_mid_run"),
             "cpu_s": {}, "failures": []}
    return {"robots": [robot], "bus": summary.get("bus"), "host": summary.get("host")}


def within(case: dict) -> bool:
    """Whether the case meets the fleet's bounds."""
    if "error" in case or case["failures"]:
        return False
    excess = (case["overrun_fraction"] or 0.0) - (case["sentinel_overrun_fraction"] or 0.0)
    return (case["worst_rms_m"] <= RMS_BOUND_M and case["worst_max_m"] <= MAX_BOUND_M
            and case["trips_mid_run"] == 0 and excess <= OVERRUN_EXCESS
            and (case["load_pct_window_max"] or 0.0) <= 100.0)


def limit_of(case: dict) -> str:
    """What set the limit of a case that missed: the bus when its load passed 70 % over the
    run or in half its 100 ms windows; else the CPU (frames dropped below that load are bursts
    from processes that the host had stalled, not a full bus)."""
    if max(case.get("load_pct") or 0.0, case.get("load_pct_window_p50") or 0.0) > BUS_LIMIT_PCT:
        return "bus"
    return "CPU"


def _sig(value: float) -> str:
    """A length in mm: two decimals below 10 mm, whole mm above."""
    return f"{value:.2f}" if value < 10 else f"{value:.0f}"


def doc_block(results: dict) -> str:
    """The table docs/operations.md shows: a row per case."""
    lines = ["| variant | robots | load % (run / 100 ms p50 / max) | dropped | worst latency p99 | CPU per robot | "
             "bus server CPU | overruns % (sentinel) | worst RMS / max | within |", "|" + "---|" * 10]
    for case in results["cases"]:
        variant = "fd" if case["fd"] else "classic"
        if "error" in case:
            lines.append(f"| {variant} | {case['robots']} | | | | | | | | exit {case['exit']} |")
            continue
        trips = f", {case['trips_mid_run']} trips" if case["trips_mid_run"] else ""
        cpu, server = case["cpu_per_robot_per_s"], case.get("bus_server_cpu_per_s")
        lines.append(
            f"| {variant} | {case['robots']} | {case['load_pct']:.1f} / {case['load_pct_window_p50']:.3g} / "
            f"{case['load_pct_window_max']:.3g} | {case['dropped']} | {case['worst_latency_p99_s'] * 1e3:.0f} ms | "
            f"{'-' if cpu is None else f'{cpu:.3f}'} | {'-' if server is None else f'{server:.3f}'} | "
            f"{100 * (case['overrun_fraction'] or 0):.2f} ({100 * (case['sentinel_overrun_fraction'] or 0):.2f}) | "
            f"{_sig(case['worst_rms_m'] * 1e3)} / {_sig(case['worst_max_m'] * 1e3)} mm{trips} | "
            f"{'yes' if within(case) else 'no'} |")
    return "\n".join(lines)


def render(cases: list[dict], bitrate: str, duration: float, run_options: list[str]) -> dict:
    """Print the table and the knee of each variant; returns the knees."""
    extra = f", {' '.join(run_options)}" if run_options else ""
    table = Table(title=f"fleet on a {bitrate} bit-timed bus ({duration:g} s runs{extra})")
    for column in ("variant", "robots", "load % (run / window p50 / max)", "dropped", "worst latency p99 ms",
                   "CPU s/s per robot (run)", "server CPU s/s", "overruns % (sentinel)", "worst RMS / max mm",
                   "trips", "within"):
        table.add_column(column, justify="right")
    knee: dict = {}
    for case in cases:
        variant = "fd" if case["fd"] else "classic"
        if "error" in case:
            table.add_row(variant, str(case["robots"]), "-", "-", "-", "-", "-", "-", "-", "-", f"exit {case['exit']}")
            continue
        ok = within(case)
        overruns = f"{100 * (case['overrun_fraction'] or 0):.2f} ({100 * (case['sentinel_overrun_fraction'] or 0):.2f})"
        if not ok and variant not in knee:
            knee[variant] = {"robots": case["robots"], "limit": limit_of(case)}
        table.add_row(variant, str(case["robots"]),
                      f"{case['load_pct']:.1f} / {case['load_pct_window_p50']:.1f} / {case['load_pct_window_max']:.1f}",
                      str(case["dropped"]), f"{case['worst_latency_p99_s'] * 1e3:.1f}",
                      "n/a" if case["cpu_per_robot_per_s"] is None else f"{case['cpu_per_robot_per_s']:.3f}",
                      "n/a" if case.get("bus_server_cpu_per_s") is None else f"{case['bus_server_cpu_per_s']:.3f}",
                      overruns, f"{case['worst_rms_m'] * 1e3:.2f} / {case['worst_max_m'] * 1e3:.2f}",
                      str(case["trips_mid_run"]), "yes" if ok else "no")
    Console(width=160).print(table)
    for variant in sorted({"fd" if c["fd"] else "classic" for c in cases}):
        if variant in knee:
            print(f"{variant}: the knee is at {knee[variant]['robots']} robots, set by the {knee[variant]['limit']}")
        else:
            print(f"{variant}: every count run stayed within the bounds")
    return knee


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.fleet", description=__doc__.splitlines()[0])
    parser.add_argument("--robots", default="1,2,4,8,16")
    parser.add_argument("--variants", default="classic,fd")
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--bitrate", default="500k")
    parser.add_argument("--data-bitrate", default="2M")
    parser.add_argument("--keep", default=None, help="keep each run's folder under this folder")
    parser.add_argument("--results", default=str(RESULTS))
    parser.add_argument("--render", default=None, metavar="FILE",
                        help="print the table of a results file again (with this version's verdicts), run nothing")
    parser.add_argument("run_options", nargs="*", help="more `rhc-hil run` options, after --")
    args = parser.parse_args(argv)
    if args.render:
        try:
            saved = json.loads(Path(args.render).read_text())
        except (OSError, ValueError) as error:
            print(f"bench.fleet: error: cannot read {args.render}: {error}", file=sys.stderr)
            return 2
        saved["knee"] = render(saved["cases"], saved["bitrate"], saved["duration_s"], saved.get("run_options", []))
        Path(args.render).write_text(json.dumps(saved, indent=2) + "\n")
        return 0
    counts = [int(n) for n in args.robots.split(",")]
    variants = [v.strip() for v in args.variants.split(",")]
    if not set(variants) <= {"classic", "fd"} or not all(1 <= n <= 16 for n in counts):
        print("bench.fleet: error: --variants is classic and/or fd, --robots counts are 1..16", file=sys.stderr)
        return 2
    keep = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-fleet-"))
    cases = []
    total = len(counts) * len(variants)
    try:
        for variant in variants:
            for robots in counts:
                print(f"case {len(cases) + 1} of {total}: {robots} robots, {variant}", flush=True)
                cases.append(one_case(robots, variant == "fd", args, keep / f"{variant}-{robots}"))
    except KeyboardInterrupt:
        print("interrupted: the cases so far follow", file=sys.stderr)
    knee = render(cases, args.bitrate, args.duration, args.run_options)
    result = {"bitrate": args.bitrate, "data_bitrate": args.data_bitrate, "duration_s": args.duration,
              "run_options": args.run_options,
              "cases": cases, "knee": knee, "kept": str(keep)}
    Path(args.results).parent.mkdir(parents=True, exist_ok=True)
    Path(args.results).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.results}")
    if Path(args.results) == RESULTS:
        write_block(DOC, BEGIN, END, doc_block(result))
        print(f"wrote its table into {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
