"""Soak: the main job at Ts = 0.01 s until stopped, watching memory and CPU.

    python -m bench.soak [--minutes 30] [--warmup-minutes 2] [--sample-s 10]

Runs `rhc-hil run --ts 0.01 --delay 0.56 --duration 0` (firmware and controller as separate
processes over the fallback bus, telemetry on), samples each process's resident memory
(VmRSS) and CPU time from /proc every --sample-s, stops the run with SIGTERM after
--minutes, and checks the streamed log. Prints a table and writes bench/results/soak.json.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

RESULTS = Path(__file__).with_name("results") / "soak.json"
CLOCK_TICKS = 100  # /proc/PID/stat times are in USER_HZ


def find_child(out: Path, role: str) -> int | None:
    """PID of the `rhc-hil <role>` process writing to `out`."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        words = [a.decode(errors="replace") for a in argv]
        if role in words and str(out) in words and "rhc_hil.cli" in words:
            return int(entry.name)
    return None


def sample(pid: int) -> tuple[float, float] | None:
    """(RSS in MB, CPU seconds so far) of a process, or None if it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    rss_kb = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:"))
    return rss_kb / 1024, (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def main(argv: list[str] | None = None) -> int:
    """Run, sample, stop, tabulate."""
    parser = argparse.ArgumentParser(prog="python -m bench.soak", description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--warmup-minutes", type=float, default=2.0)
    parser.add_argument("--sample-s", type=float, default=10.0)
    parser.add_argument("--results", default=str(RESULTS))
    args = parser.parse_args(argv)
    if not (args.minutes > args.warmup_minutes >= 0 and args.sample_s > 0):
        print("bench.soak: error: need --minutes > --warmup-minutes >= 0 and --sample-s > 0", file=sys.stderr)
        return 2
    console = Console()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        run = subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", "run", "--ts", "0.01", "--delay", "0.56",
                                "--duration", "0", "--out", str(out)], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
        pids: dict[str, int | None] = {"controller": None, "firmware": None}
        samples: list[dict] = []
        began = time.monotonic()
        try:
            while time.monotonic() - began < args.minutes * 60 and run.poll() is None:
                for role in pids:
                    pids[role] = pids[role] or find_child(out, role)
                row = {"t_s": time.monotonic() - began}
                for role, pid in pids.items():
                    got = sample(pid) if pid else None
                    if got:
                        row[f"{role}_rss_mb"], row[f"{role}_cpu_s"] = got
                samples.append(row)
                if len(samples) % max(1, round(60 / args.sample_s)) == 0:
                    console.print(f"{row['t_s'] / 60:.1f} min: " + ", ".join(
                        f"{k}={v:.1f}" for k, v in row.items() if k != "t_s"))
                time.sleep(args.sample_s)
        finally:
            if run.poll() is None:
                run.send_signal(signal.SIGTERM)
            code = run.wait(timeout=120)
        log_rows = sum(1 for _ in (out / "log.csv").open()) - 1 if (out / "log.csv").exists() else 0
        try:
            summary = json.loads((out / "summary.json").read_text())
        except (OSError, ValueError):
            summary = {}
    result = {"minutes": args.minutes, "warmup_minutes": args.warmup_minutes, "exit_code": code,
              "log_rows": log_rows, "periods": summary.get("periods"), "samples": samples}
    table = Table(title=f"soak: rhc-hil run --ts 0.01 --duration 0, {args.minutes:g} min, stopped by SIGTERM")
    table.add_column("process")
    for heading in ("RSS at warm-up end (MB)", "RSS max after (MB)", "growth (MB)", "CPU first third (%)",
                    "CPU last third (%)"):
        table.add_column(heading, justify="right")
    warm = [s for s in samples if s["t_s"] >= args.warmup_minutes * 60]
    for role in pids:
        rss = [s[f"{role}_rss_mb"] for s in warm if f"{role}_rss_mb" in s]
        cpu = [(s["t_s"], s[f"{role}_cpu_s"]) for s in warm if f"{role}_cpu_s" in s]
        if len(rss) < 3 or len(cpu) < 6:
            continue
        third = len(cpu) // 3

        def pct(part):
            return 100 * (part[-1][1] - part[0][1]) / (part[-1][0] - part[0][0])

        figures = {"rss_start_mb": rss[0], "rss_max_mb": max(rss), "growth_mb": max(rss) - rss[0],
                   "cpu_first_third_pct": pct(cpu[:third]), "cpu_last_third_pct": pct(cpu[-third:])}
        result[role] = figures
        table.add_row(role, *[f"{v:.1f}" for v in figures.values()])
    console.print(table)
    console.print(f"exit code {code} (130: stopped by SIGTERM as asked); log.csv rows {log_rows} of "
                  f"{summary.get('periods')} periods")
    Path(args.results).parent.mkdir(parents=True, exist_ok=True)
    Path(args.results).write_text(json.dumps(result, indent=2) + "\n")
    console.print(f"wrote {args.results}")
    return 0 if code == 130 else 1


if __name__ == "__main__":
    sys.exit(main())
