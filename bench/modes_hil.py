"""The plain predictor against the robust mode over CAN, side by side: HIL runs of each
case, the two modes alternated so that each pair shares the host's hour.

    python -m bench.modes_hil [--runs 5] [--duration 20]

Cases (each `rhc-hil run ARGS --mode M`, called as rhc_hil.run.run):
- nominal: `--delay 0.56`, `--runs` times: RMS and max over t >= 10 s;
- start-up at D = 0.8 s with the latency still unknown, on the path
  (`--start=0,0,0.5586`) and from the paper's start pose: the whole run's max;
- 20 % of frames lost each way at the gateway, seeds 1-3: RMS over the last 10 s.
Writes bench/results/modes_hil.json and its table in docs/results.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from bench.docblock import marker, publish, write_block
from rhc_hil.argtypes import positive_count, positive_seconds
from rhc_hil.run import run_quietly, spec_of

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).with_name("results") / "modes_hil.json"
DOC = ROOT / "docs" / "results.md"
BEGIN, END = marker("modes_hil", "python -m bench.modes_hil", "bench/results/modes_hil.json")
MODES = ("predictor", "robust")
ON_PATH = "--start=0,0,0.5586"
SEEDS = (1, 2, 3)


def cases(runs: int) -> list[tuple[str, list[str]]]:
    """(case, run options) in the order run; each is run once per mode."""
    return ([("nominal", ["--delay", "0.56"])] * runs
            + [("start_on_path", ["--delay", "0.8", ON_PATH]), ("start_paper", ["--delay", "0.8"])]
            + [(f"drop_seed{seed}", ["--delay", "0.56", "--gateway", f"--fwd-drop 20 --back-drop 20 --seed {seed}"])
               for seed in SEEDS])


def run_case(options: list[str], mode: str, duration_s: float, out: Path) -> dict:
    """One run; its figures, or its failure."""
    result = run_quietly(spec_of([*options, "--mode", mode, "--duration", f"{duration_s:g}", "--out", str(out)]))
    if not result.summary:
        return {"error": (list(result.failures) or ["no summary"])[-1]}
    return {"exit_code": result.exit_code, "rms_m": result.rms_m, "max_m": result.max_m,
            "rms_last10s_m": result.rms_last10s_m,
            "max_whole_run_m": result.summary.get("max_position_error_whole_run_m"),
            "solver_failures": result.solver_failures, "failures": list(result.failures)}


def _mm(metres: float) -> str:
    return f"{metres:.2f} m" if metres >= 0.1 else f"{metres * 1e3:.{0 if metres >= 0.01 else 2}f} mm"


def doc_block(results: dict) -> str:
    """The side-by-side table."""
    by = {mode: [r for r in results["runs"] if r["mode"] == mode] for mode in MODES}

    def of(mode: str, case: str) -> list[dict]:
        return [r for r in by[mode] if r["case"] == case]

    def spread(mode: str, key: str, median: bool) -> str:
        values = [r[key] for r in of(mode, "nominal")]
        text = f"{min(values) * 1e3:.2f}-{max(values) * 1e3:.2f} mm"
        return f"{text} (median {statistics.median(values) * 1e3:.2f})" if median else text

    def one(mode: str, case: str, key: str) -> str:
        return _mm(of(mode, case)[0][key])

    nominal = len(of(MODES[0], "nominal"))
    rows = [
        (f"`rhc-hil run --delay 0.56 --duration {results['duration_s']:g}`, {nominal} runs each: RMS t >= 10 s",
         lambda m: spread(m, "rms_m", True)),
        ("same, max t >= 10 s", lambda m: spread(m, "max_m", False)),
        (f"start-up at D = 0.8 s, latency unknown (`--delay 0.8 {ON_PATH}`, on the path): max error",
         lambda m: one(m, "start_on_path", "max_whole_run_m")),
        ("same from the paper's start pose: max error", lambda m: one(m, "start_paper", "max_whole_run_m")),
        ("solver failures in those start-ups",
         lambda m: str(sum(r["solver_failures"] for r in by[m] if r["case"].startswith("start")))),
        ("20 % frames lost each way (`--gateway \"--fwd-drop 20 --back-drop 20 --seed N\"`, "
         f"N = {', '.join(map(str, SEEDS))}): RMS last 10 s",
         lambda m: ", ".join(f"{of(m, f'drop_seed{s}')[0]['rms_last10s_m'] * 1e3:.1f}" for s in SEEDS) + " mm"),
    ]
    lines = ["| | " + " | ".join(f"{'plain ' if m == 'predictor' else ''}{m}" for m in MODES) + " |",
             "|---|" + "---|" * len(MODES)]
    lines += [f"| {name} | " + " | ".join(cell(m) for m in MODES) + " |" for name, cell in rows]
    return "\n".join(lines + ["", f"Fallback bus, the modes alternated run by run (`python -m bench.modes_hil`, "
                                  f"{results['date']})."])


def write_doc(results: dict, doc: Path = DOC) -> None:
    """Put doc_block(results) between the document's markers."""
    write_block(doc, BEGIN, END, doc_block(results))


def main(argv: list[str] | None = None) -> int:
    """Run every case in both modes; write the JSON and the table."""
    parser = argparse.ArgumentParser(prog="python -m bench.modes_hil", description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=positive_count, default=5, help="nominal runs per mode")
    parser.add_argument("--duration", type=positive_seconds, default=20.0, help="s per run")
    args = parser.parse_args(argv)
    planned = [(case, options, mode) for case, options in cases(args.runs) for mode in MODES]
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for index, (case, options, mode) in enumerate(planned):
            row = {"case": case, "mode": mode, **run_case(options, mode, args.duration, Path(tmp) / str(index))}
            print(f"[{index + 1}/{len(planned)}] {case} {mode}: "
                  + (row.get("error") or f"RMS {row['rms_m'] * 1e3:.2f} mm, max {row['max_whole_run_m'] * 1e3:.1f} mm"),
                  flush=True)
            if "error" in row:
                print(f"python -m bench.modes_hil: {case} {mode}: {row['error']}", file=sys.stderr)
                return 1
            runs.append(row)
    results = {"date": time.strftime("%Y-%m-%d"), "duration_s": args.duration, "runs": runs}
    print(doc_block(results))
    publish(results, RESULTS, DOC, BEGIN, END, doc_block(results))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
