"""An e-stop, its reset and a resume, driven from outside over a real bus, and the checks on
the controller's log.csv that the robot then rejoined its path within its limits. Shared by
the Python controller's test (keyed) and the C controller's (unkeyed)."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
import time
from pathlib import Path

from rhc_hil.bus.connect import open_bus
from rhc_hil.bus.protocol import STATE_NAMES, Decoder
from rhc_hil.firmware_sim.dynamics import STOPPED_BELOW_RAD_S

from tests.bounds import RESUME_ALONG_TRACK_BOUND_M, RESUME_ERROR_BOUND_M, RESUME_REJOIN_S, STOP_TIME_BOUND_S
from tests.fault_checks import PARAMS
from tests.hil_helpers import eight_reference

RESUME_WATCH_S = 7.0   # how long the robot is watched after the resume: 2 s past RESUME_REJOIN_S
RESUME_SLACK_S = 1.5   # the resume tool's own start-up and the controller's first plan after it


class Listener:
    """Heartbeats and wheel speeds of node 1, as an independent bus client sees them."""

    def __init__(self, channel: str) -> None:
        self.bus = open_bus("remote", channel)
        self.decoder = Decoder(1, accept=frozenset({"Heartbeat", "WheelState"}))
        self.state: str | None = None   # the latest heartbeat's
        self.latch: int | None = None

    def drain(self) -> None:
        """Drop what queued up while nobody read (the frames from before the last request)."""
        while self.bus.recv(timeout=0) is not None:
            pass

    def samples(self, seconds: float, until=None) -> list[tuple[float, str | None, float, set[str]]]:
        """(time, state, fastest wheel, states seen since the sample before) of each WheelState
        over `seconds`, or until until(state, speed)."""
        out, states = [], set()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.bus.recv(timeout=0.1)
            frame = self.decoder.decode(msg) if msg is not None else None
            if frame is None:
                continue
            if frame.name == "Heartbeat":
                self.state = STATE_NAMES[int(frame.signals["State"])]
                self.latch = int(frame.signals["Latch"])
                states.add(self.state)
                continue
            speed = max(abs(frame.signals["LeftSpeed"]), abs(frame.signals["RightSpeed"]))
            out.append((time.monotonic(), self.state, speed, states))
            states = set()
            if until and until(self.state, speed):
                break
        if states:
            out.append((time.monotonic(), self.state, 0.0, states))
        return out

    def watch(self, seconds: float, until=None) -> tuple[set[str], float]:
        """(states seen, fastest wheel speed seen) over `seconds`, or until until(state, speed)."""
        samples = self.samples(seconds, until)
        return set().union(*(s[3] for s in samples)), max((s[2] for s in samples), default=0.0)


def shut_down(listener: Listener, *procs: subprocess.Popen) -> None:
    """Close the listener's bus; kill whichever of `procs` still runs."""
    listener.bus.shutdown()
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def rhc_cli(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rhc_hil.cli", *argv], capture_output=True, text=True, timeout=60)


def estop_reset_and_resume(listener: Listener, bus_args: list[str], while_stopped=None) -> float:
    """With the robot well on its way round the eight: an e-stop, which brakes it; a reset,
    which holds it still though its controller waits to drive; `rhc-hil resume`, after which
    it drives again within its wheel limits. `while_stopped()`, if given, runs once the robot
    stopped, before the reset (a controller restarted, say). Returns how long it was watched
    after the resume began (s)."""
    _, fastest = listener.watch(20.0, until=lambda state, speed: speed > 1.0)
    assert fastest > 1.0, "the robot never moved"
    time.sleep(2.5)  # well on its way round the eight (on its path from t ~ 4 s)
    stopped = rhc_cli("estop", *bus_args, "--node", "1")
    assert stopped.returncode == 0 and "ESTOP" in stopped.stdout, stopped.stderr
    listener.drain()
    listener.watch(STOP_TIME_BOUND_S + 0.2)  # the drive brakes
    states, fastest = listener.watch(1.0)
    assert states == {"ESTOP"} and fastest < STOPPED_BELOW_RAD_S
    if while_stopped is not None:
        while_stopped()
        listener.drain()
    cleared = rhc_cli("estop", *bus_args, "--node", "1", "--clear")
    assert cleared.returncode == 0 and "HELD" in cleared.stdout, cleared.stderr
    listener.drain()
    # reset, not restarted: still, though a controller is waiting to drive (it plans every 0.1 s)
    states, fastest = listener.watch(2.0)
    assert states == {"HELD"} and fastest < STOPPED_BELOW_RAD_S
    resumed_at = time.monotonic()
    resumed = rhc_cli("resume", *bus_args, "--node", "1")
    assert resumed.returncode == 0, resumed.stderr
    states, fastest = listener.watch(RESUME_WATCH_S)
    assert "RUNNING" in states and fastest > 1.0  # it drives again
    assert fastest <= PARAMS.limits.wheel_speed_max  # with no sprint to catch up
    return time.monotonic() - resumed_at


def assert_rejoined_after_the_resume(log_csv: Path, watched: float) -> None:
    """From the controller's log: every move after the resume within the wheel limits; the
    reference clock running at the wall clock's pace again; the robot neither behind nor ahead
    of the closed-form eight from its first move on; and back on its path within 5 s."""
    with log_csv.open() as handle:
        everything = list(csv.DictReader(handle))
    # from the resume on (a controller started while the drive was stopped logs from there)
    held = max((i for i, r in enumerate(everything) if r["stale"] == "1" and i > 10), default=-1)
    rows = [r for r in everything[held + 1:] if r["stale"] == "0"]
    assert max(max(abs(float(r["wheel_left"])), abs(float(r["wheel_right"]))) for r in rows) \
        <= PARAMS.limits.wheel_speed_max + 1e-9  # every commanded move within the limits
    # the reference went on after the resume at the pace of the wall clock, not frozen
    ran = float(rows[-1]["t"]) - float(rows[0]["t"])
    assert 0.8 * (watched - RESUME_SLACK_S) <= ran <= watched
    # at the path's pace from its first move after the resume on: neither behind nor ahead of
    # the closed-form eight along the robot's heading
    first = float(rows[0]["t"])
    acted = [r for r in rows if float(r["t"]) - float(r["pose_age_s"]) >= first + float(r["delay_s"])]
    assert max(abs(along_track(r)) for r in acted) <= RESUME_ALONG_TRACK_BOUND_M
    # and the robot is back on its path (the closed-form eight, at each pose's instant) within 5 s
    errors = [(float(r["t"]) - float(rows[0]["t"]),
               math.dist((float(r["x"]), float(r["y"])), eight_reference(float(r["t"]) - float(r["pose_age_s"]))))
              for r in rows]
    assert max(e for t, e in errors if t >= RESUME_REJOIN_S) <= RESUME_ERROR_BOUND_M


def along_track(row: dict) -> float:
    """How far the closed-form eight, at the instant the row's pose was measured, is ahead of
    the robot along its heading (m)."""
    x_ref, y_ref = eight_reference(float(row["t"]) - float(row["pose_age_s"]))
    heading = float(row["theta"])
    return math.cos(heading) * (x_ref - float(row["x"])) + math.sin(heading) * (y_ref - float(row["y"]))
