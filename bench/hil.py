"""HIL timing benchmark: `rhc-hil run` at Ts = 0.1 s and Ts = 0.01 s, in one run.

    python -m bench.hil [--duration 15]

Reports loop period jitter, overruns, the time from a pose frame's arrival to the command
frame sent, and the bus round trip (controller -> firmware -> controller, less the
firmware's hold), all from the controller's monotonic clock. Prints a table and writes
bench/results/hil.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from rich.console import Console
from rich.table import Table

RESULTS = Path(__file__).with_name("results") / "hil.json"
FIELDS = ("period_jitter_us_p50", "period_jitter_us_p99", "overruns", "pose_to_command_us_p50",
          "pose_to_command_us_p99", "report_delay_us_p50", "report_delay_us_p99", "rms_position_error_m")


def main(argv: list[str] | None = None) -> int:
    """Run both periods back to back and tabulate."""
    parser = argparse.ArgumentParser(prog="python -m bench.hil")
    parser.add_argument("--duration", type=float, default=15.0)
    parser.add_argument("--delay", type=float, default=0.1)
    args = parser.parse_args(argv)
    rows = []
    for ts in (0.1, 0.01):
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--ts", str(ts), "--delay", str(args.delay),
                            "--duration", str(args.duration), "--out", tmp], check=True, capture_output=True)
            summary = json.loads((Path(tmp) / "summary.json").read_text())
        rows.append({"ts": ts, **{k: summary.get(k) for k in FIELDS}})
    table = Table(title=f"HIL timing on the fallback bus, {args.duration:g} s each, D = {args.delay} s")
    table.add_column("quantity")
    for row in rows:
        table.add_column(f"Ts = {row['ts']} s", justify="right")
    for key in FIELDS:
        table.add_row(key, *[f"{row[key]:.4g}" if isinstance(row[key], float) else str(row[key]) for row in rows])
    Console().print(table)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps({"duration_s": args.duration, "rows": rows}, indent=2) + "\n")
    print(f"wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
