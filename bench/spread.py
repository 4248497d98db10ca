"""The spread behind the tests' bounds: each HIL scenario the suite runs, N times in a row.

    python -m bench.spread [--runs 10] [--scenarios clean,step,...] [--results FILE] [--table]

Each scenario is the `rhc-hil run` that a test in tests/ runs, with the same options. Every
run records the figures the tests bound (tracking over t >= 10 s and over the last 10 s,
the whole run's worst error and how far past its start error it got, the latency estimate
against the injected delay, mid-run watchdog trips, solver failures, the host's longest
stall from the sentinel beside it). Prints the spread per scenario and writes
bench/results/spread.json with the bounds of BOUNDS (a stated margin over each scenario's
worst run), and docs/bounds.md, the table of them; tests/bounds.py reads each bound there.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from rhc_hil.run import run_quietly, spec_of

RESULTS = Path(__file__).with_name("results") / "spread.json"
REPO = Path(__file__).resolve().parents[1]  # each run's working folder: scenarios name files from here
BOUNDS_DOC = REPO / "docs" / "bounds.md"
MIN_RUNS = 10      # a scenario's bound needs this many runs of it
MAX_MARGIN = 3.0   # and is at most this many times its worst run
EIGHT_START_ON_PATH = f"0,0,{math.atan2(2 * math.pi / 30, 0.8 * 4 * math.pi / 30):.6f}"  # x_r, y_r, theta_r at t = 0

# name -> (injected delay D, `rhc-hil run` options): the scenarios of tests/test_hil.py,
# tests/test_injection.py, tests/test_faults.py, tests/test_fleet.py, tests/test_codegen.py,
# tests/test_plant.py, tests/test_clock.py and tests/test_realtime_hil.py. Each test whose
# bound comes from here runs its scenario's options as they stand.
SCENARIOS = {
    "clean": (0.56, ["--delay", "0.56", "--duration", "16"]),
    "firmware_d0": (0.0, ["--delay", "0", "--duration", "16"]),
    "firmware_d08": (0.8, ["--delay", "0.8", "--duration", "16"]),  # from the paper's start: start-up too
    "gateway_d08": (0.8, ["--delay", "0", "--duration", "16", f"--start={EIGHT_START_ON_PATH}", "--gateway",
                          "--fwd-delay 0.8"]),  # from on the path: start-up too
    "loss20_corrupt10": (0.56, ["--duration", "16", "--gateway",
                                "--fwd-drop 20 --back-drop 20 --fwd-corrupt 10 --back-corrupt 10 --seed 3"]),
    "duplicate_reorder": (0.56, ["--duration", "16", "--gateway", "--fwd-duplicate 10 --fwd-reorder 5 --seed 7"]),
    "step": (0.5, ["--delay", "0.1", "--delay-step=7:0.5", "--duration", "20"]),
    "fleet3_fd": (0.56, ["--robots", "3", "--fd", "--bitrate", "500k", "--data-bitrate", "2M", "--duration", "16"]),
    # tests/test_codegen.py and tests/test_clock.py
    "codegen_step": (0.56, ["--solver", "codegen", "--delay", "0.56", "--duration", "16"]),
    # the C controller's one thread at SCHED_FIFO as it drives (at normal priority where that is refused)
    "c_controller": (0.3, ["--controller", "c", "--delay", "0.3", "--duration", "16", "--realtime"]),
    # tests/test_plant.py: the robot 5 % off the controller's model (a path from the repository's root)
    "plant_off5": (0.56, ["--delay", "0.56", "--duration", "16", "--plant", "bench/plants/off5.toml"]),
    # the drive 1234.5 s ahead, 0.3 s towards it and 0.01 s back: the latency it sees is 0.155 s
    "clock_separate": (0.155, ["--clock", "separate", "--clock-offset", "1234.5", "--delay", "0", "--duration", "16",
                               "--gateway", "--fwd-delay 0.3 --back-delay 0.01"]),
    # tests/test_realtime_hil.py: every loop at SCHED_FIFO (needs root, as here)
    "realtime": (0.3, ["--delay", "0.3", "--duration", "16", "--realtime"]),
    # tests/test_cia402.py: 4 robots of two CiA 402 drives each under one master, at 500 kbit/s;
    # SYNC every 20 ms and the drives' loops at 250 Hz, as eight drives, a master and the
    # bit-timed bus's server share 2 cores (docs/cia402.md)
    "cia402_fleet4": (0.56, ["--profile", "cia402", "--robots", "4", "--bitrate", "500k", "--sync-divisor", "5",
                             "--firmware-rate", "250", "--delay", "0.56", "--duration", "16"]),
}
FIGURES = ("rms_mm", "max_mm", "rms_last10s_mm", "max_last10s_mm", "run_max_mm", "start_excess_mm", "latency_error_ms",
           "learnt_after_s", "trips_mid_run", "solver_failures", "host_gap_max_ms")

# The bounds the tests hold each scenario to, (scenario, figure) -> (margin over the scenario's
# worst run, the test that holds it). Figures in mm, ms or s; tests/bounds.scenario_bound reads
# each bound from spread.json's "bounds", which the table in docs/bounds.md shows.
_TRACKING = ("rms_last10s_mm", "max_last10s_mm")
BOUNDS: dict[tuple[str, str], tuple[float, str]] = {
    **{("clean", f): (3.0, "test_hil") for f in (*_TRACKING, "latency_error_ms")},
    **{(s, f): (3.0, "test_injection") for s in ("firmware_d0", "firmware_d08", "gateway_d08")
       for f in (*_TRACKING, "latency_error_ms")},
    # start-up at a long unknown delay, from the paper's start and from on the path
    **{(s, "start_excess_mm"): (3.0, "test_injection") for s in ("firmware_d08", "gateway_d08")},
    **{(s, "learnt_after_s"): (4 / 3, "test_injection") for s in ("firmware_d08", "gateway_d08")},
    ("step", "rms_last10s_mm"): (3.0, "test_injection"),
    ("step", "latency_error_ms"): (3.0, "test_injection"),
    **{(s, f): (3.0, "test_faults") for s in ("loss20_corrupt10", "duplicate_reorder") for f in _TRACKING},
    **{("fleet3_fd", f): (3.0, "test_fleet") for f in _TRACKING},
    **{("codegen_step", f): (3.0, "test_codegen") for f in _TRACKING},
    **{("c_controller", f): (3.0, "test_codegen") for f in (*_TRACKING, "latency_error_ms")},
    **{("clock_separate", f): (3.0, "test_clock") for f in _TRACKING},
    ("plant_off5", "rms_last10s_mm"): (3.0, "test_plant"),
    **{("realtime", f): (3.0, "test_realtime_hil") for f in (*_TRACKING, "latency_error_ms")},
    **{("cia402_fleet4", f): (3.0, "test_cia402") for f in (*_TRACKING, "latency_error_ms")},
}



def run_once(out: Path, delay_s: float, options: list[str]) -> dict:
    """One run of a scenario; its figures (of a fleet, each the worst of its robots'), or
    {"error": ...} if it did not complete."""
    with contextlib.chdir(REPO):
        result = run_quietly(spec_of(["--no-telemetry", "--out", str(out), *options]))
    folders = [out] if (out / "summary.json").exists() else sorted(out.glob("robot*"))
    try:
        rows = [robot_figures(folder, delay_s) for folder in folders]
    except (OSError, ValueError, KeyError):
        rows = []
    if not rows:
        return {"error": (list(result.failures) or ["no summary"])[-1], "exit_code": result.exit_code}
    worst = {key: max((r[key] for r in rows if r[key] is not None), default=None) for key in rows[0]}
    return {"exit_code": result.exit_code, **worst}


def robot_figures(folder: Path, delay_s: float) -> dict:
    """The figures of one robot's run, from its summary.json."""
    s = json.loads((folder / "summary.json").read_text())

    def mm(value):
        return None if value is None else value * 1e3

    measured = s.get("latency_measured_s")
    whole, first = s.get("max_position_error_whole_run_m"), s.get("position_error_first_m")
    return {
        "rms_mm": mm(s["rms_position_error_m"]), "max_mm": mm(s["max_position_error_m"]),
        "rms_last10s_mm": mm(s["rms_position_error_last10s_m"]),
        "max_last10s_mm": mm(s["max_position_error_last10s_m"]), "run_max_mm": mm(whole),
        # how much further off the robot ever got than where it started
        "start_excess_mm": None if whole is None or first is None else mm(whole - first),
        "latency_error_ms": None if measured is None else (measured - delay_s) * 1e3,
        "learnt_after_s": s.get("latency_learnt_after_s"), "trips_mid_run": s.get("watchdog_trips_mid_run"),
        "solver_failures": s.get("solver_failures"),
        "host_gap_max_ms": mm((s.get("host") or {}).get("gap_max_s")),
    }


def spread(rows: list[dict]) -> dict:
    """min, max and median of every figure over the runs that have it."""
    result = {}
    for key in FIGURES:
        values = sorted(r[key] for r in rows if r.get(key) is not None)
        if values:
            result[key] = {"min": values[0], "max": values[-1], "median": values[len(values) // 2]}
    return result


def bound_rows(results: dict) -> dict:
    """Each bound of BOUNDS from its scenario's runs: runs, worst, margin, bound (figure units).
    A bound whose scenario has fewer than MIN_RUNS runs of its figure is left out."""
    rows = {}
    for (scenario, figure), (margin, test) in BOUNDS.items():
        runs = results["scenarios"].get(scenario, {}).get("runs", [])
        values = [r[figure] for r in runs if r.get(figure) is not None]
        if len(values) >= MIN_RUNS:
            worst = max(values)
            rows[f"{scenario}/{figure}"] = {"scenario": scenario, "figure": figure, "runs": len(values),
                                            "worst": worst, "margin": margin, "bound": margin * worst, "test": test,
                                            "measured_at": results["scenarios"][scenario].get("measured_at")}
    return rows


def bounds_table(results: dict) -> str:
    """docs/bounds.md: every bound the tests take from a scenario, with the runs it comes from."""
    lines = ["# The tests' bounds", "",
             "Generated by `python -m bench.spread` from bench/results/spread.json; do not edit. Each HIL",
             f"bound is a margin of at most {MAX_MARGIN:g}x over the worst of at least {MIN_RUNS} runs of the test's",
             "own scenario, run one after another on a 2-core shared host. Latency errors are bounded below",
             "by 0 (the bus and the drive only add to a delay). Figures in mm, ms or s.", "",
             "| scenario | figure | runs | worst | margin | bound | held by | measured |",
             "|---|---|---:|---:|---:|---:|---|---|"]
    for row in results.get("bounds", {}).values():
        lines.append(f"| {row['scenario']} | {row['figure']} | {row['runs']} | {row['worst']:.3g} | "
                     f"{row['margin']:.3g}x | {row['bound']:.3g} | tests/{row['test']}.py | {row['measured_at']} |")
    missing = sorted({f"{s}/{f}" for s, f in BOUNDS} - set(results.get("bounds", {})))
    if missing:
        lines += ["", f"Without {MIN_RUNS} runs yet (no bound): " + ", ".join(missing)]
    lines += ["", "## The scenarios", "",
              "Each scenario's runs, min-max; `rhc-hil run --no-telemetry` with the options shown.", "",
              "| scenario | options | runs | RMS last 10 s (mm) | max last 10 s (mm) | worst, whole run (mm) "
              "| latency - injected (ms) | mid-run trips | host's longest stall (ms) |",
              "|---|---|---:|---|---|---|---|---|---|"]

    def span(stats: dict, key: str) -> str:
        return f"{stats[key]['min']:.3g}-{stats[key]['max']:.3g}" if key in stats else "n/a"

    for name, entry in results["scenarios"].items():
        stats = entry["spread"]
        options = " ".join(o if " " not in o else repr(o) for o in entry["options"])
        spans = " | ".join(span(stats, key) for key in ("rms_last10s_mm", "max_last10s_mm", "run_max_mm",
                                                        "latency_error_ms", "trips_mid_run", "host_gap_max_ms"))
        lines.append(f"| {name} | `{options}` | {len(entry['runs'])} | {spans} |")
    return "\n".join(lines) + "\n"


def write_results(results: dict, path: Path, doc: Path = BOUNDS_DOC) -> None:
    """spread.json with its bounds, and docs/bounds.md from it."""
    results["bounds"] = bound_rows(results)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2) + "\n")
    if path.resolve() == RESULTS.resolve():
        doc.write_text(bounds_table(results))


def main(argv: list[str] | None = None) -> int:
    """Run every scenario N times, print the spread, write the JSON (merged into an existing one)."""
    parser = argparse.ArgumentParser(prog="python -m bench.spread", description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--scenarios", default=",".join(SCENARIOS))
    parser.add_argument("--results", default=str(RESULTS))
    parser.add_argument("--table", action="store_true", help="run nothing: write the bounds and docs/bounds.md")
    args = parser.parse_args(argv)
    names = args.scenarios.split(",")
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown or args.runs < 1:
        parser.error(f"unknown scenarios {unknown}; known: {', '.join(SCENARIOS)}" if unknown else "--runs >= 1")
    results_path = Path(args.results)
    results = json.loads(results_path.read_text()) if results_path.exists() else {"scenarios": {}}
    if args.table:
        write_results(results, results_path)
        print(f"wrote {results_path} and {BOUNDS_DOC}" if results_path.resolve() == RESULTS.resolve()
              else f"wrote {results_path}")
        return 0
    console = Console(width=max(150, Console().width))
    began = time.monotonic()
    try:
        with Progress(console=console, transient=True) as progress, tempfile.TemporaryDirectory() as tmp:
            task = progress.add_task("spread", total=len(names) * args.runs)
            for name in names:
                delay_s, options = SCENARIOS[name]
                rows = []
                for run in range(args.runs):
                    progress.update(task, description=f"{name} {run + 1}/{args.runs}")
                    rows.append(run_once(Path(tmp) / f"{name}-{run}", delay_s, options))
                    progress.advance(task)
                results["scenarios"][name] = {"options": options, "injected_delay_s": delay_s, "runs": rows,
                                              "spread": spread(rows), "measured_at": time.strftime("%Y-%m-%d")}
                write_results(results, results_path)  # kept as each scenario ends
    except KeyboardInterrupt:
        console.print("interrupted: the scenarios finished so far are written")
    table = Table(title=f"spread over {args.runs} runs per scenario ({time.monotonic() - began:.0f} s): min / max")
    table.add_column("scenario")
    for key in FIGURES:
        table.add_column(key, justify="right")
    for name in names:
        stats = results["scenarios"].get(name, {}).get("spread", {})
        table.add_row(name, *[f"{stats[k]['min']:.3g} / {stats[k]['max']:.3g}" if k in stats else "n/a"
                              for k in FIGURES])
    console.print(table)
    failed = {n: sum(1 for r in results["scenarios"].get(n, {}).get("runs", []) if "error" in r) for n in names}
    console.print(f"wrote {results_path}" + (f"; runs that did not complete: {failed}" if any(failed.values()) else ""))
    return 1 if any(failed.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
