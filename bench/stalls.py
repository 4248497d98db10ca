"""Where the plan buffer stops covering a stalled controller, against the rule: the stall
campaigns (examples/stalls.toml, stalls-delay.toml, stalls-horizon.toml), each run the
controller frozen with SIGSTOP for S s, and per control period Ts, latency D and horizon h
the longest stall the drive rode out and the shortest that tripped its watchdog, beside the
rule (h - 1) Ts + W + D.

    python -m bench.stalls [--from DIR ...]   # DIRs: campaigns' folders, already run

Writes bench/results/stalls.json (the runs per campaign; --from replaces the campaigns it
reads and keeps the others) and its table in docs/protocol.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from rhc_hil.firmware_sim.process import WATCHDOG_S

from bench.docblock import marker, publish, write_block
from rhc_hil.campaign.orchestrate import run_campaign
from rhc_hil.campaign.plan import load_campaign
from rhc_hil.campaign.results import read_rows
from rhc_hil.params import load_params

ROOT = Path(__file__).resolve().parents[1]
CAMPAIGNS = tuple(ROOT / "examples" / f"{name}.toml" for name in ("stalls", "stalls-delay", "stalls-horizon"))
RESULTS = Path(__file__).with_name("results") / "stalls.json"
DOC = ROOT / "docs" / "protocol.md"
BEGIN, END = marker("stalls", "python -m bench.stalls", "bench/results/stalls.json")


def stall_row(row: dict, base: dict, horizon: int) -> dict:
    """One run (its fields, else the campaign's base, else the default `horizon`): its
    period, latency, horizon, stall length, mid-run trips and max error."""
    def field(name: str, default=None):
        value = row.get(name)
        return base.get(name, default) if value in (None, "") else value

    (stall,) = json.loads(field("stall")) if isinstance(field("stall"), str) else field("stall")
    return {"ts": float(field("ts")), "delay_s": float(field("delay")), "horizon": int(field("rhc.horizon", horizon)),
            "stall_s": float(stall.rsplit(":", 1)[1]),
            "trips": int(row["watchdog_trips_mid_run"]), "max_last10s_m": float(row["max_position_error_last10s_m"])}


def all_runs(results: dict) -> list[dict]:
    """Every campaign's runs."""
    return [run for campaign in results["campaigns"].values() for run in campaign["runs"]]


def limits(results: dict) -> list[dict]:
    """Per (Ts, D, h): the rule's stall, the longest ridden out, the shortest that tripped."""
    out = []
    runs_of = all_runs(results)
    for ts, delay, horizon in sorted({(r["ts"], r["delay_s"], r["horizon"]) for r in runs_of}):
        runs = [r for r in runs_of if (r["ts"], r["delay_s"], r["horizon"]) == (ts, delay, horizon)]
        ridden = [r["stall_s"] for r in runs if r["trips"] == 0]
        tripped = [r["stall_s"] for r in runs if r["trips"] > 0]
        rule = (horizon - 1) * ts + results["watchdog_s"] + delay
        out.append({"ts": ts, "delay_s": delay, "horizon": horizon, "rule_s": rule, "runs": len(runs),
                    "longest_ridden_out_s": max(ridden, default=None),
                    "shortest_tripped_s": min(tripped, default=None),
                    # ridden out up to the rule, tripped beyond a period more; between, by the stall's phase
                    "agrees": all(r["trips"] == 0 for r in runs if r["stall_s"] <= rule + 1e-9)
                    and all(r["trips"] > 0 for r in runs if r["stall_s"] > rule + ts + 1e-9)})
    return out


def doc_block(results: dict) -> str:
    """The table docs/protocol.md shows."""
    def s(value):
        return "-" if value is None else f"{value:g} s"

    lines = ["| Ts | D | h | (h - 1) Ts + W + D | runs | longest stall ridden out | shortest that tripped | "
             "ridden out to the rule, tripped a period beyond |", "|---|---|---|---|---|---|---|---|"]
    for row in limits(results):
        lines.append(f"| {row['ts']:g} s | {row['delay_s']:g} s | {row['horizon']} | {row['rule_s']:.2f} s | "
                     f"{row['runs']} | "
                     f"{s(row['longest_ridden_out_s'])} | {s(row['shortest_tripped_s'])} | "
                     f"{'yes' if row['agrees'] else 'NO'} |")
    dates = ", ".join(f"{name} {campaign['date']}" for name, campaign in sorted(results["campaigns"].items()))
    lines += ["", f"W = {results['watchdog_s']:g} s; stalls of whole periods; examples/*.toml run on {dates}."]
    return "\n".join(lines)


def write_doc(results: dict, doc: Path = DOC) -> None:
    """Put doc_block(results) between the document's markers."""
    write_block(doc, BEGIN, END, doc_block(results))


def main(argv: list[str] | None = None) -> int:
    """Run the campaigns (or read their folders), write the JSON and the table."""
    parser = argparse.ArgumentParser(prog="python -m bench.stalls", description=__doc__.split("\n\n")[0])
    parser.add_argument("--from", dest="folders", nargs="+", type=Path, default=None, metavar="DIR",
                        help="campaigns' folders, already run: read them instead, and keep the other campaigns' "
                             "runs of the results file")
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
    horizon = load_params().rhc.horizon
    kept = json.loads(RESULTS.read_text())["campaigns"] if args.folders and RESULTS.exists() else {}
    results = {"watchdog_s": WATCHDOG_S, "campaigns": dict(kept)}
    for folder in folders:
        file = json.loads((folder / "campaign.json").read_text())["file"]
        results["campaigns"][file["name"]] = {
            "date": time.strftime("%Y-%m-%d"),
            "runs": [stall_row(row, file.get("base", {}), horizon)
                     for row in read_rows(folder) if row["status"] == "done"]}
    for row in limits(results):
        print(f"Ts {row['ts']:g} s, D {row['delay_s']:g} s, h {row['horizon']}: rule {row['rule_s']:.2f} s, "
              f"ridden out up to "
              f"{row['longest_ridden_out_s']} s, tripped from {row['shortest_tripped_s']} s"
              + ("" if row["agrees"] else "  <- the rule does not hold"))
    publish(results, RESULTS, DOC, BEGIN, END, doc_block(results))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
