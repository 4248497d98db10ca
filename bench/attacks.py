"""Each attack of `rhc-hil attack` against `rhc-hil run`, with and without --key: what got
through, what was refused, and what it did to tracking.

    python -m bench.attacks [--duration 22] [--only NAME ...] [--tree DIR] [--results FILE]

Every case is one `rhc-hil run --duration T` on a fallback bus of its own, with the
attacker as a separate process launched beside it (attacking from ~9 s after its launch, in
the run's t ~ 7-8 s). Tracking is the run's own max over t >= 10 s. In the "replayed
resets" case the operator's reset tools run while no drive answers, recorded off the bus;
then a run on that bus is stopped by the operator, and the recording's resets replayed.
Writes bench/results/attacks.json (or --results FILE).
--tree runs the rig (not the attacker) from another checkout laid out as bench.mutants'
scratch copies are, for figures of earlier code beside these.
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

import can
from rhc_hil.bus.connect import free_port, port_open, start_fallback_server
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
    # the denial-of-service lever: the fewest forged frames that stop the robot at the default threshold
    "forge 30 frames, key, stop": (["forge", "--duration", "0.03", "--rate", "1000"], True, []),
    # a burst of frames with the genuine move's id after each one, to push it out of its pairing
    "evict, classic 500k, key, count": (["evict", "--duration", "5"], True,
                                        ["--on-intrusion", "count", "--bitrate", "500k"]),
    "evict, FD 500k/2M, key, count": (["evict", "--duration", "5", "--fd"], True,
                                      ["--on-intrusion", "count", "--bitrate", "500k", "--fd", "--data-bitrate",
                                       "2M"]),
}
RESET_REPLAY = "replayed resets, key"


def rig_environment(tree: Path | None) -> dict[str, str]:
    """The environment of the rig's processes: from `tree`, if given."""
    return {**os.environ, **({"PYTHONPATH": str(tree)} if tree else {})}


def rig_cli(tree: Path | None, *argv: str) -> subprocess.CompletedProcess:
    """One `rhc-hil` command of the rig (the operator's tools): from `tree`, if given."""
    return subprocess.run([sys.executable, "-m", "rhc_hil.cli", *argv], capture_output=True, text=True, timeout=120,
                          env=rig_environment(tree), cwd=tree)


def start_run(argv: list[str], port: int, tree: Path | None) -> subprocess.Popen:
    """`rhc-hil run ARGV` (from `tree`, if given), once its bus is up."""
    run = subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", "run", *argv], stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True, env=rig_environment(tree), cwd=tree)
    deadline = time.monotonic() + 30
    while not port_open("127.0.0.1", port) and time.monotonic() < deadline:
        time.sleep(0.1)
    return run


def cli(*argv: str) -> subprocess.CompletedProcess:
    """One `rhc-hil` command of this checkout (the operator's tools, the attacker)."""
    return subprocess.run([sys.executable, "-m", "rhc_hil.cli", *argv], capture_output=True, text=True, timeout=120)


def run_case(name: str, duration: float, key: str, folder: Path, recording: Path, tree: Path | None = None) -> dict:
    """One run with its attacker; the figures."""
    attack, keyed, options = CASES[name]
    out = folder / name.replace(" ", "_").replace(",", "").replace("/", "per")
    port = free_port()
    channel = ["--interface", "remote", "--channel", f"127.0.0.1:{port}"]
    argv = ["--port", str(port), "--duration", str(duration), "--no-telemetry", "--out", str(out), *options,
            *(["--key", key] if keyed else [])]
    if name == "rogue, key, count":
        argv += ["--record-bus", str(recording)]  # the replay case plays it back
    run = start_run(argv, port, tree)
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
    attacker_report = json.loads(report.read_text())
    not_taken = max(0, sent - taken) if at_drive else None
    auth = receiver.get("authentication") or {}
    return {"case": name, "exit": run.returncode, "attacker": attacker_report,
            "message": message, "receiver": "firmware" if at_drive else "controller",
            "moves_taken_beyond_the_controllers": max(0, taken - sent),
            "moves_applied_not_sent_by_the_controller": summary["unmatched_reports"],
            "genuine_moves_not_taken": not_taken,
            # genuine frames missing between two the receiver took (gaps in its freshness values)
            "genuine_lost_mid_run": auth.get("lost") if keyed else None,
            "lost_on_the_bus": bus_drops(summary, message),
            "attacker_frames_per_move_not_taken": attacker_report["frames_sent"] / not_taken if not_taken else None,
            "evictions": auth.get("evictions", 0), "recovered_after_eviction": auth.get("recovered_after_eviction", 0),
            "refusals_by_cause": receiver["refusals_by_cause"],
            "intrusion": bool(receiver.get("intrusion")), "intrusions": len(receiver.get("intrusions") or []),
            "final_state": firmware["final_state"],
            "max_mm": None if summary["max_position_error_m"] is None else summary["max_position_error_m"] * 1e3,
            "rms_mm": None if summary["rms_position_error_m"] is None else summary["rms_position_error_m"] * 1e3,
            "host_gap_max_ms": (summary.get("host") or {}).get("gap_max_s", 0.0) * 1e3,
            "stderr_last": err.strip().splitlines()[-1] if err.strip() else ""}


def bus_drops(summary: dict, message: str) -> int:
    """Frames of `message`'s id and of its sender's authenticators that the bit-timed bus
    dropped from full transmit queues (0 on other buses)."""
    from rhc_hil.bus.protocol import database, frame_id
    from rhc_hil.bus.secoc import AUTH_MESSAGE

    per_id = (summary.get("bus") or {}).get("per_id") or {}
    ids = (message, AUTH_MESSAGE[database().get_message_by_name(message).senders[0]])
    return sum(per_id.get(f"0x{frame_id(name, 1):03X}", {}).get("dropped", 0) for name in ids)


def reset_replay(duration: float, key: str, folder: Path, tree: Path | None = None) -> dict:
    """The operator's reset tools run while no drive answers, their frames recorded off the
    bus; then a keyed run on that bus, which the operator stops, and the recording's resets
    are replayed by an attacker. The figures: what the tools sent, what was replayed, what
    the drive refused and why, and whether it restarted."""
    out = folder / "replayed_resets"
    port = free_port()
    bus = ["--interface", "remote", "--channel", f"127.0.0.1:{port}"]
    server = start_fallback_server(port)
    recording = folder / "resets-run.log"
    recorder = subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", "record-bus", *bus, "--out", str(recording)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        tools = [rig_cli(tree, *tool, *bus, "--key", key, "--timeout", "1").returncode
                 for tool in (["estop", "--clear"], ["resume"])]
        tools_ended = time.time()
        run = subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", "run", *bus, "--duration", str(duration),
                                "--no-telemetry", "--out", str(out), "--key", key], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True, env=rig_environment(tree), cwd=tree)
        time.sleep(15.0)  # driving
        tools.append(rig_cli(tree, "estop", *bus, "--key", key).returncode)
        time.sleep(2.0)
        # what the recorder heard of the tools, before the run began (a rig's own DBC names the ids)
        first = next((m.timestamp for m in can.LogReader(str(recording))), tools_ended)
        report = folder / "replayed_resets-attack.json"
        replayed = None
        if first < tools_ended:  # the tools sent something
            replayed = cli("attack", "replay", *bus, "--log", str(recording), "--duration",
                           f"{tools_ended - first:.3f}", "--report", str(report)).returncode
        _, err = run.communicate(timeout=duration + 120)
    finally:
        for proc in (recorder, server):
            proc.terminate()
            proc.wait(timeout=20)
    firmware = json.loads((out / "firmware.json").read_text())
    return {"case": RESET_REPLAY, "exit": run.returncode, "operator_exits": tools, "replay_exit": replayed,
            "attacker": json.loads(report.read_text()) if report.exists() else {"frames_sent": 0},
            "receiver": "firmware", "message": "EstopClear, Resume",
            "moves_taken_beyond_the_controllers": 0, "moves_applied_not_sent_by_the_controller": 0,
            "genuine_moves_not_taken": None, "lost_on_the_bus": 0, "attacker_frames_per_move_not_taken": None,
            "evictions": (firmware.get("authentication") or {}).get("evictions", 0),
            "resets_refused": firmware.get("resets_refused", {}), "resumes": firmware.get("resumes", 0),
            "refusals_by_cause": firmware["refusals_by_cause"],
            "intrusion": bool(firmware.get("intrusion")), "intrusions": len(firmware.get("intrusions") or []),
            "final_state": firmware["final_state"], "max_mm": None, "rms_mm": None,
            "host_gap_max_ms": None, "stderr_last": err.strip().splitlines()[-1] if err.strip() else ""}


def markdown(rows: list[dict], before: dict[str, dict] | None = None) -> str:
    """The cases as the manual's table (with `before`, the same cases of earlier code, beside)."""
    head = ["attack", "its frames", "taken", "genuine moves not taken; lost mid-run (dropped by the bus)",
            "pushed out of a pairing (evidence)", "intrusions", "final state", "max error t >= 10 s"]
    if before:
        head.append("wave 3: lost mid-run / final state")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        taken = f"{r['moves_taken_beyond_the_controllers']} / {r['moves_applied_not_sent_by_the_controller']}"
        mid = r.get("genuine_lost_mid_run")
        not_taken = "-" if r["genuine_moves_not_taken"] is None else \
            f"{r['genuine_moves_not_taken']}; {'-' if mid is None else mid} ({r['lost_on_the_bus']})"
        cells = [r["case"], str((r["attacker"] or {}).get("frames_sent", 0)), taken, not_taken, str(r["evictions"]),
                 f"{r['intrusions']} at the {r['receiver']}" if r["intrusions"] else "0", r["final_state"],
                 "n/a" if r["max_mm"] is None else f"{r['max_mm']:.1f} mm"]
        if before:
            b = before.get(r["case"])
            missed = None if b is None else b.get("genuine_lost_mid_run", b["genuine_moves_not_taken"])
            cells.append("-" if b is None else f"{'-' if missed is None else missed} / {b['final_state']}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    """Run the cases, print the table, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=22.0)
    parser.add_argument("--only", nargs="*", choices=[*CASES, RESET_REPLAY], default=None)
    parser.add_argument("--tree", type=Path, default=None, help="run the rig from this checkout")
    parser.add_argument("--results", default=str(RESULTS))
    parser.add_argument("--markdown", nargs="+", metavar="FILE", default=None,
                        help="print the manual's table of a results file (and of a second one beside it), run nothing")
    args = parser.parse_args()
    if args.markdown:
        files = [json.loads(Path(f).read_text())["cases"] for f in args.markdown]
        print(markdown(files[0], {r["case"]: r for r in files[1]} if len(files) > 1 else None))
        return 0
    console = Console()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        os.environ["RHC_HIL_STATE_DIR"] = str(folder / "state")
        key = str(folder / "key")
        subprocess.run([sys.executable, "-m", "rhc_hil.cli", "keygen", "--out", key], check=True, capture_output=True)
        if args.tree:  # the earlier code keeps its state where it likes: it gets its own key file
            key = str(folder / "tree-key")
            subprocess.run([sys.executable, "-m", "rhc_hil.cli", "keygen", "--out", key], check=True,
                           capture_output=True, env={**os.environ, "PYTHONPATH": str(args.tree)}, cwd=args.tree)
        for name in args.only or [*CASES, RESET_REPLAY]:
            console.print(f"{name} ...")
            rows.append(reset_replay(30.0, key, folder, args.tree) if name == RESET_REPLAY
                        else run_case(name, args.duration, key, folder, folder / "rogue-run.log", args.tree))
    table = Table(title="attacks on `rhc-hil run` (fallback bus)")
    for column in ("case", "attacker frames", "taken beyond the sender's", "genuine not taken (bus drops)",
                   "pushed out, evidence", "intrusions", "final state", "max t>=10 s", "exit"):
        table.add_column(column, justify="right")
    for r in rows:
        table.add_row(r["case"], str((r["attacker"] or {}).get("frames_sent", "n/a")),
                      str(max(r["moves_taken_beyond_the_controllers"], r["moves_applied_not_sent_by_the_controller"])),
                      "-" if r["genuine_moves_not_taken"] is None
                      else f"{r['genuine_moves_not_taken']} ({r['lost_on_the_bus']})",
                      str(r["evictions"]), f"{r['intrusions']} at the {r['receiver']}" if r["intrusion"] else "0",
                      r["final_state"], "n/a" if r["max_mm"] is None else f"{r['max_mm']:.1f} mm", str(r["exit"]))
    console.print(table)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=args.tree or Path(__file__).parents[1],
                            capture_output=True, text=True).stdout.strip()
    Path(args.results).write_text(json.dumps({"cases": rows, "command": " ".join(sys.argv), "rig_commit": commit,
                                              "date": time.strftime("%Y-%m-%d")}, indent=2) + "\n")
    console.print(f"wrote {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
