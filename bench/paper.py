"""The paper's scenarios (Section 5), offline: `rhc-hil paper`'s table, kept and shown.

    python -m bench.paper

Writes bench/results/paper.json and its table in docs/results.md.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

from bench.docblock import marker, publish, write_block
from rhc_hil.paper import run_paper
from rhc_hil.params import load_params

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).with_name("results") / "paper.json"
DOC = ROOT / "docs" / "results.md"
BEGIN, END = marker("paper", "python -m bench.paper", "bench/results/paper.json")
LOST_M = 0.5  # an RMS this large is a robot that has left the track


def _rms(metres: float) -> str:
    if metres < 1e-5:
        return "< 0.01 mm"
    if metres < 0.1:
        return f"{metres * 1e3:.2f} mm"
    return f"{metres:.1f} m" + (", lost" if metres > LOST_M else "")


def doc_block(results: dict) -> str:
    """A row per scenario: RMS over t >= 10 s and when the error stays below 1 cm."""
    lines = ["| trajectory | D | mode (plant delay) | RMS | settles below 1 cm at |", "|---|---|---|---|---|"]
    for row in results["scenarios"]:
        settle = row["settle_time_1cm_s"]
        lines.append(f"| {row['trajectory']} | {row['controller_delay_s']:g} | {row['mode']} "
                     f"({row['plant_delay_s']:g}) | {_rms(row['rms_position_error_m'])} | "
                     f"{'never' if settle is None or math.isinf(settle) else f'{settle:.1f} s'} |")
    return "\n".join(lines + ["", f"`python -m bench.paper` ({results['date']})."])


def write_doc(results: dict, doc: Path = DOC) -> None:
    """Put doc_block(results) between the document's markers."""
    write_block(doc, BEGIN, END, doc_block(results))


def main(argv: list[str] | None = None) -> int:
    """Run the scenarios; write the JSON and the table."""
    argparse.ArgumentParser(prog="python -m bench.paper", description=__doc__.split("\n\n")[0]).parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        table = run_paper(load_params(), Path(tmp), figures=False)
    rows = [{**row, "settle_time_1cm_s": None if math.isinf(row["settle_time_1cm_s"]) else row["settle_time_1cm_s"]}
            for row in table]
    results = {"date": time.strftime("%Y-%m-%d"), "scenarios": rows}
    publish(results, RESULTS, DOC, BEGIN, END, doc_block(results))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
