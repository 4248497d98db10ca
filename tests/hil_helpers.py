"""Helpers for tests that run real processes over a real bus."""

from __future__ import annotations

import csv
import math
import os
import subprocess
import sys
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from rhc_hil.bus.connect import free_port, open_bus, start_fallback_server
from rhc_hil.bus.protocol import frame_id


def processes_mentioning(marker: str) -> list[int]:
    """PIDs of live processes whose command line contains `marker`."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            status = (entry / "status").read_text()
        except OSError:
            continue
        if marker in cmdline and "State:\tZ" not in status:
            found.append(int(entry.name))
    return found


def orphans_mentioning(marker: str) -> list[int]:
    """PIDs of live processes mentioning `marker` whose parent has gone (adopted by init): left
    behind by whoever started them. Other live processes of the same kind on a shared host
    (another test run's servers) are not counted."""
    orphans = []
    for pid in processes_mentioning(marker):
        try:
            status = Path(f"/proc/{pid}/status").read_text()
        except OSError:
            continue
        ppid = next((int(line.split()[1]) for line in status.splitlines() if line.startswith("PPid:")), None)
        if ppid in (0, 1):
            orphans.append(pid)
    return orphans


def rhc_hil(*argv: str, **kwargs) -> subprocess.Popen:
    """Start `rhc-hil ARGV` as a separate OS process."""
    return subprocess.Popen([sys.executable, "-m", "rhc_hil.cli", *argv], **kwargs)


def wait_for_line(proc: subprocess.Popen, prefix: str, timeout_s: float = 30.0) -> str:
    """The first line starting with `prefix` on `proc`'s stdout (a text pipe): a process's
    ready line. AssertionError if none comes within `timeout_s`, or the process ends first."""
    import select

    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0 and select.select([proc.stdout], [], [], left)[0]:
        line = proc.stdout.readline()
        if not line:  # it ended
            break
        if line.startswith(prefix):
            return line
    raise AssertionError(f"no line starting {prefix!r} from {' '.join(map(str, proc.args))}")


@contextmanager
def drive_on_its_own_bus(*firmware_args: str) -> Iterator[tuple[subprocess.Popen, str]]:
    """A fallback bus of its own and `rhc-hil firmware` (node 1) on it, started with
    `firmware_args`; yields (the firmware's process, the bus channel) once the drive's
    heartbeat is on the bus. Both are gone afterwards."""
    port = free_port()
    server = start_fallback_server(port)
    channel = f"127.0.0.1:{port}"
    firmware = rhc_hil("firmware", "--interface", "remote", "--channel", channel, *firmware_args,
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        bus = open_bus("remote", channel)
        try:
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline:
                msg = bus.recv(timeout=0.5)
                if msg is not None and msg.arbitration_id == frame_id("Heartbeat", 1):
                    break
            else:
                raise AssertionError("no heartbeat from the drive")
        finally:
            bus.shutdown()
        yield firmware, channel
    finally:
        if firmware.poll() is None:
            firmware.kill()
            firmware.wait(timeout=10)
        server.kill()
        server.wait(timeout=10)


def eight_reference(t: float) -> tuple[float, float]:
    """The paper's figure-eight in closed form (Section 5): x_r = 0.8 sin(4 pi t / 30),
    y_r = sin(2 pi t / 30); before t = 0 it stands at its start."""
    t = max(t, 0.0)
    return 0.8 * math.sin(4 * math.pi * t / 30), math.sin(2 * math.pi * t / 30)


def tracking_from_log(out: Path, settle_s: float = 10.0, last_s: float = 10.0,
                      offset: tuple[float, float] = (0.0, 0.0)) -> dict:
    """Tracking errors of a run on the eight (moved by `offset`, a fleet's robot), computed
    here from its log.csv: each pose the controller received against the closed-form
    reference at the instant that pose was measured (t - pose_age_s), not against the x_ref
    the controller logged."""
    rows = []
    with (out / "log.csv").open() as handle:
        for r in csv.DictReader(handle):
            if r["stale"] == "0":
                t_pose = float(r["t"]) - float(r["pose_age_s"])
                x_r, y_r = eight_reference(t_pose)
                x_r, y_r = x_r + offset[0], y_r + offset[1]
                rows.append((float(r["t"]), math.hypot(float(r["x"]) - x_r, float(r["y"]) - y_r)))
    return {**window_stats(rows, settle_s, last_s), "run_max_m": max(e for _, e in rows)}


def window_stats(rows: list[tuple[float, float]], settle_s: float, last_s: float) -> dict:
    """RMS and max of the errors in `rows` ((t, error), in time order) over t >= settle_s and
    over the last `last_s` seconds; NaN for a window with no sample."""
    t_end = rows[-1][0]

    def rms_max(since: float) -> tuple[float, float]:
        errors = [e for t, e in rows if t >= since]
        if not errors:  # a run shorter than the window
            return math.nan, math.nan
        return math.sqrt(sum(e * e for e in errors) / len(errors)), max(errors)

    (rms, worst), (rms_last, worst_last) = rms_max(settle_s), rms_max(t_end - last_s)
    return {"rms_m": rms, "max_m": worst, "rms_last10s_m": rms_last, "max_last10s_m": worst_last}


def sample_timed_poses(frames: Iterable[tuple[float, str, dict]]) -> list[tuple[float, float, float]]:
    """(CLOCK_MONOTONIC instant the drive sampled it, x, y) of each Pose paired by counter with
    its PoseTime. `frames` are (monotonic instant near its receipt, message name, signals);
    the 6.5536 s SampleTime stamps (0.1 ms steps) are unwrapped against the receipt."""
    wrap = 6.5536
    pending: dict[int, tuple[float, float]] = {}
    poses = []
    for near, name, signals in frames:
        if name == "Pose":
            pending[int(signals["Counter"])] = (signals["X"], signals["Y"])
        elif name == "PoseTime" and (xy := pending.pop(int(signals["PoseCounter"]), None)) is not None:
            sampled = near + ((float(signals["SampleTime"]) - near % wrap + wrap / 2) % wrap - wrap / 2)
            poses.append((sampled, *xy))
    return sorted(poses)


def tracking_from_bus(capture: Path, start_monotonic_s: float, wall_minus_monotonic_s: float,
                      settle_s: float = 10.0, last_s: float = 10.0, node: int = 1,
                      until_s: float = math.inf) -> dict:
    """Tracking errors from the drive's side: each pose the drive put on the bus (Pose, paired
    by counter with its PoseTime) at the instant the drive sampled it on its own clock, against
    the closed-form eight at that instant less the reference's start (`start_monotonic_s`, the
    controller's t = 0), up to t = `until_s` (the poses after the last move acted are the
    stop's). Nothing the controller computed or logged enters but that start.
    The capture is a python-can log with wall-clock stamps; `wall_minus_monotonic_s` takes
    them to the monotonic clock, to unwrap the 6.5536 s SampleTime stamps (0.1 ms steps)."""
    import can
    from rhc_hil.bus.protocol import database

    db = database()  # the DBC itself, decoded by cantools
    names = {frame_id(n, node): db.get_message_by_name(n) for n in ("Pose", "PoseTime")}
    frames = ((msg.timestamp - wall_minus_monotonic_s, names[msg.arbitration_id].name,
               names[msg.arbitration_id].decode(msg.data, decode_choices=False))
              for msg in can.LogReader(str(capture)) if msg.arbitration_id in names)
    rows = []
    for sampled, x, y in sample_timed_poses(frames):
        t = sampled - start_monotonic_s
        if t > until_s:
            break
        x_r, y_r = eight_reference(t)
        rows.append((t, math.hypot(x - x_r, y - y_r)))
    return {**window_stats(rows, settle_s, last_s), "poses": len(rows)}


def distance_to_path(point: tuple[float, float], path: list[tuple[float, float]]) -> float:
    """The distance from `point` to the polyline through `path`."""
    best = math.inf
    for (ax, ay), (bx, by) in zip(path, path[1:], strict=False):
        dx, dy = bx - ax, by - ay
        span = dx * dx + dy * dy
        f = 0.0 if span == 0 else min(1.0, max(0.0, ((point[0] - ax) * dx + (point[1] - ay) * dy) / span))
        best = min(best, math.hypot(point[0] - ax - f * dx, point[1] - ay - f * dy))
    return best
