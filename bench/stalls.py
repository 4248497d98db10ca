"""Where the plan buffer stops covering a stalled controller, against the rule: the stall
campaigns (examples/stalls.toml, examples/stalls-delay.toml), each run the controller frozen
with SIGSTOP for S s, and per control period Ts and latency D the longest stall the drive
rode out and the shortest that tripped its watchdog, beside the rule (h - 1) Ts + W + D.

    python -m bench.stalls [--from DIR DIR]   # DIRs: the campaigns' folders, already run

Writes bench/results/stalls.json and its table in docs/protocol.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from rhc_hil.firmware_sim.process import WATCHDOG_S

from bench.docblock import marker, write_block
from rhc_hil.campaign.orchestrate import run_campaign
from rhc_hil.campaign.plan import load_campaign
from rhc_hil.campaign.results import read_rows
from rhc_hil.params import load_params

ROOT = Path(__file__).resolve().parents[1]
CAMPAIGNS = (ROOT / "examples" / "stalls.toml", ROOT / "examples" / "stalls-delay.toml")
RESULTS = Path(__file__).with_name("results") / "stalls.json"
DOC = ROOT / "docs" / "protocol.md"
BEGIN, END = marker("stalls", "python -m bench.stalls", "bench/results/stalls.json")


def stall_row(row: dict, base: dict) -> dict:
    """One run (its fields, else the campaign's base): its period, latency, stall length,
    mid-run trips and max error."""
    def field(name: str):
        value = row.get(name)
        return base[name] if value in (None, "") else value

    (stall,) = json.loads(field("stall")) if isinstance(field("stall"), str) else field("stall")
    return {"ts": float(field("ts")), "delay_s": float(field("delay")), "stall_s": float(stall.rsplit(":", 1)[1]),
            "trips": int(row["watchdog_trips_mid_run"]), "max_last10s_m": float(row["max_position_error_last10s_m"])}


def limits(results: dict) -> list[dict]:
    """Per (Ts, D): the rule's stall, the longest ridden out, the shortest that tripped."""
    out = []
    for ts, delay in sorted({(r["ts"], r["delay_s"]) for r in results["runs"]}):
        runs = [r for r in results["runs"] if (r["ts"], r["delay_s"]) == (ts, delay)]
        ridden = [r["stall_s"] for r in runs if r["trips"] == 0]
        tripped = [r["stall_s"] for r in runs if r["trips"] > 0]
        rule = (results["horizon"] - 1) * ts + results["watchdog_s"] + delay
        out.append({"ts": ts, "delay_s": delay, "rule_s": rule, "runs": len(runs),
                    "longest_ridden_out_s": max(ridden, default=None),
                    "shortest_tripped_s": min(tripped, default=None),
                    "agrees": all((s <= rule + 1e-9) == (s in ridden) for s in (r["stall_s"] for r in runs))})
    return out


def doc_block(results: dict) -> str:
    """The table docs/protocol.md shows."""
    def s(value):
        return "-" if value is None else f"{value:g} s"

    lines = ["| Ts | D | (h - 1) Ts + W + D | runs | longest stall ridden out | shortest that tripped | "
             "the rule holds |", "|---|---|---|---|---|---|---|"]
    for row in limits(results):
        lines.append(f"| {row['ts']:g} s | {row['delay_s']:g} s | {row['rule_s']:.2f} s | {row['runs']} | "
                     f"{s(row['longest_ridden_out_s'])} | {s(row['shortest_tripped_s'])} | "
                     f"{'yes' if row['agrees'] else 'NO'} |")
    lines += ["", f"h = {results['horizon']}, W = {results['watchdog_s']:g} s; stalls of whole periods, "
              f"{results['date']}."]
    return "\n".join(lines)


def write_doc(results: dict, doc: Path = DOC) -> None:
    """Put doc_block(results) between the document's markers."""
    write_block(doc, BEGIN, END, doc_block(results))


def main(argv: list[str] | None = None) -> int:
    """Run the campaigns (or read their folders), write the JSON and the table."""
    parser = argparse.ArgumentParser(prog="python -m bench.stalls", description=__doc__.split("\n\n")[0])
    parser.add_argument("--from", dest="folders", nargs=2, type=Path, default=None, metavar="DIR",
                        help="the two campaigns' folders, already run: read them instead")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "bench-stalls", help="where the campaigns run")
    args = parser.parse_args(argv)
    folders = args.folders or [args.out / path.stem for path in CAMPAIGNS]
    if not args.folders:
        for path, folder in zip(CAMPAIGNS, folders, strict=True):
            result = run_campaign(load_campaign(path), folder, restart=True, figures=False)
            if result.failed or result.interrupted:
                print(f"bench.stalls: {path.name}: {result.failed} runs failed"
                      + (", interrupted" if result.interrupted else ""), file=sys.stderr)
                return 1
    params = load_params()
    results = {"horizon": params.rhc.horizon, "watchdog_s": WATCHDOG_S, "date": time.strftime("%Y-%m-%d"),
               "runs": [stall_row(row, json.loads((folder / "campaign.json").read_text())["file"].get("base", {}))
                        for folder in folders for row in read_rows(folder) if row["status"] == "done"]}
    RESULTS.write_text(json.dumps(results, indent=1) + "\n")
    write_doc(results)
    for row in limits(results):
        print(f"Ts {row['ts']:g} s, D {row['delay_s']:g} s: rule {row['rule_s']:.2f} s, ridden out up to "
              f"{row['longest_ridden_out_s']} s, tripped from {row['shortest_tripped_s']} s"
              + ("" if row["agrees"] else "  <- the rule does not hold"))
    print(f"wrote {RESULTS} and its table in {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
