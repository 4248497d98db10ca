"""Each attack of `rhc-hil attack` against `rhc-hil run`, with and without --key: what got
through, what was refused, and what it did to tracking.

    python -m bench.attacks [--duration 22] [--only NAME ...]

Every case is one `rhc-hil run --duration T` on a fallback bus of its own, with the
attacker as a separate process launched beside it (attacking from ~9 s after its launch, in
the run's t ~ 7-8 s). Tracking is the run's own max over t >= 10 s. Writes
bench/results/attacks.json (or --results FILE).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rhc_hil.bus.connect import free_port, port_open
from rich.console import Console
from rich.table import Table

RESULTS = Path(__file__).with_name("results") / "attacks.json"
AFTER = "9"
CASES = {  # name: (attack argv, keyed, run options)
    "rogue, no key": (["rogue", "--duration", "5"], False, []),
    "rogue, key, count": (["rogue", "--duration", "5"], True, ["--on-intrusion", "count"]),
    "rogue, key, stop": (["rogue", "--duration", "5"], True, []),
    "forge 1000/s, key, count": (["forge", "--duration", "10", "--rate", "1000"], True, ["--on-intrusion", "count"]),
    "flood 1000/s, no key": (["flood", "--duration", "8", "--rate", "1000"], False, []),
    "flood 1000/s, key": (["flood", "--duration", "8", "--rate", "1000"], True, ["--on-intrusion", "count"]),
    "replay, key, count": (["replay", "--duration", "10"], True, ["--on-intrusion", "count"]),
    "forged feedback 1000/s, key, stop": (["forge", "--message", "Pose", "--duration", "5", "--rate", "1000"], True,
                                          []),
}


def run_case(name: str, duration: float, key: str, folder: Path, recording: Path) -> dict:
    """One run with its attacker; the figures."""
    attack, keyed, options = CASES[name]
    out = folder / name.replace(" ", "_").replace(",", "").replace("/", "per")
    port = free_port()
    channel = ["--interface", "remote", "--channel", f"127.0.0.1:{port}"]
    argv = [sys.executable, "-m", "rhc_hil.cli", "run", "--port", str(port), "--duration", str(duration),
            "--no-telemetry", "--out", str(out), *options, *(["--key", key] if keyed else [])]
    if name == "rogue, key, count":
        argv += ["--record-bus", str(recording)]  # the replay case plays it back
    run = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while not port_open("127.0.0.1", port) and time.monotonic() < deadline:
        time.sleep(0.1)
    report = folder / f"{out.name}-attack.json"
    extra = ["--log", str(recording)] if attack[0] == "replay" else []
    attacker = subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", "attack", *attack, "--after", AFTER, *extra,
                                 *channel, "--report", str(report)], stdout=subprocess.DEVNULL)
    _, err = run.communicate(timeout=duration + 120)
    attacker.wait(timeout=60)
    summary = json.loads((out / "summary.json").read_text())
    firmware = summary["firmware"]
    message = attack[attack.index("--message") + 1] if "--message" in attack else "WheelCmd"
    # the receiver under attack: the drive for the controller's frames, the controller for the drive's
    at_drive = message == "WheelCmd"
    sender, receiver = (summary, firmware) if at_drive else (firmware, summary)
    sent = sender["frames_sent"][message]
    taken = ((receiver.get("authentication") or {}).get("verified", {}).get(message)
             or receiver["frames_received"].get(message, 0))
    return {"case": name, "exit": run.returncode, "attacker": json.loads(report.read_text()),
            "message": message, "receiver": "firmware" if at_drive else "controller",
            "moves_taken_beyond_the_controllers": max(0, taken - sent),
            "moves_applied_not_sent_by_the_controller": summary["unmatched_reports"],
            "genuine_moves_not_taken": max(0, sent - taken) if at_drive else None,
            "refusals_by_cause": receiver["refusals_by_cause"],
            "intrusion": bool(receiver.get("intrusion")), "final_state": firmware["final_state"],
            "max_mm": None if summary["max_position_error_m"] is None else summary["max_position_error_m"] * 1e3,
            "rms_mm": None if summary["rms_position_error_m"] is None else summary["rms_position_error_m"] * 1e3,
            "host_gap_max_ms": (summary.get("host") or {}).get("gap_max_s", 0.0) * 1e3,
            "stderr_last": err.strip().splitlines()[-1] if err.strip() else ""}


def main() -> int:
    """Run the cases, print the table, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=22.0)
    parser.add_argument("--only", nargs="*", choices=list(CASES), default=None)
    parser.add_argument("--results", default=str(RESULTS))
    args = parser.parse_args()
    console = Console()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        os.environ["RHC_HIL_STATE_DIR"] = str(folder / "state")
        key = str(folder / "key")
        subprocess.run([sys.executable, "-m", "rhc_hil.cli", "keygen", "--out", key], check=True, capture_output=True)
        for name in args.only or list(CASES):
            console.print(f"{name} ...")
            rows.append(run_case(name, args.duration, key, folder, folder / "rogue-run.log"))
    table = Table(title="attacks on `rhc-hil run` (fallback bus)")
    for column in ("case", "attacker frames", "taken beyond the sender's", "genuine not taken", "intrusion",
                   "final state", "max t>=10 s", "exit"):
        table.add_column(column, justify="right")
    for r in rows:
        table.add_row(r["case"], str(r["attacker"]["frames_sent"]),
                      str(max(r["moves_taken_beyond_the_controllers"], r["moves_applied_not_sent_by_the_controller"])),
                      "-" if r["genuine_moves_not_taken"] is None else str(r["genuine_moves_not_taken"]),
                      f"at the {r['receiver']}" if r["intrusion"] else "no",
                      r["final_state"],
                      "n/a" if r["max_mm"] is None else f"{r['max_mm']:.1f} mm", str(r["exit"]))
    console.print(table)
    Path(args.results).write_text(json.dumps({"cases": rows, "command": " ".join(sys.argv)}, indent=2) + "\n")
    console.print(f"wrote {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
