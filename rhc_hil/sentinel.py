"""A bare timing sentinel: how late this host lets a plain Python loop run.

It runs beside a HIL run as its own OS process, with nothing of ours in it. It wakes on
absolute deadlines t0 + k Ts, exactly as the controller does, and in between at least every
`POLL_S`, so a host stall shows even in the middle of a long period. A reader can then tell
a stall of the host from a fault of ours: the controller's lateness and overruns are judged
against the sentinel's in the same run.

`python -m rhc_hil.sentinel --ts 0.1 --out sentinel.json` runs until SIGTERM or SIGINT. With
`--status FILE` it also rewrites FILE once a second with the last second's worst lateness and
gap (a plain file: the run publishes it on Zenoh for the monitor and Foxglove, so that no
Zenoh thread runs in here).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from rhc_hil.bus.lifetime import stop_with_parent
from rhc_hil.controller.runlog import Window
from rhc_hil.runtime.periods import overrun_fraction
from rhc_hil.runtime.realtime import RealtimeRefused, enter_realtime, request_of

POLL_S = 0.002            # the longest sleep between two wake-ups
STALL_S = 0.020           # a gap this much longer than asked for is a host stall
STATUS_EVERY_S = 1.0      # the status file's window


@dataclass
class SentinelStats:
    """Lateness at each deadline and gaps between wake-ups, kept in bounded memory."""

    ts: float
    periods: int = 0                   # deadlines served
    overruns: int = 0                  # deadlines skipped: a whole period or more had passed them
    stalls: int = 0                    # gaps more than STALL_S longer than the sleep asked for
    gap_max_s: float = 0.0
    # the controller's own window, so both percentiles are computed the same way
    lateness_s: Window = field(default_factory=Window)
    window_lateness_max_s: float = 0.0  # since the last status
    window_gap_max_s: float = 0.0

    def note_deadline(self, lateness: float) -> None:
        """One deadline served, `lateness` seconds late."""
        self.periods += 1
        self.lateness_s.add(lateness)
        self.window_lateness_max_s = max(self.window_lateness_max_s, lateness)

    def note_gap(self, gap: float, asked: float) -> None:
        """A wake-up `gap` seconds after the one before, when `asked` was asked for."""
        self.gap_max_s = max(self.gap_max_s, gap)
        self.window_gap_max_s = max(self.window_gap_max_s, gap)
        self.stalls += gap - asked > STALL_S

    def status(self, t: float) -> dict:
        """The status at monotonic `t`: the window's worst lateness and gap (the window then
        starts again) and the counts so far."""
        out = {"t": t, "sample_time_s": self.ts, "lateness_s_max": self.window_lateness_max_s,
               "gap_s_max": self.window_gap_max_s, "periods": self.periods, "overruns": self.overruns,
               "stalls_over_20ms": self.stalls}
        self.window_lateness_max_s = self.window_gap_max_s = 0.0
        return out

    def summary(self) -> dict:
        """The figures every run summary carries."""
        return {"sample_time_s": self.ts, "periods": self.periods, "overruns": self.overruns,
                "overrun_fraction": overrun_fraction(self.periods, self.overruns),
                "lateness_s_p50": self.lateness_s.percentile(50), "lateness_s_p99": self.lateness_s.percentile(99),
                "gap_max_s": self.gap_max_s,
                "stalls_over_20ms": self.stalls}


def run_sentinel(ts: float, duration: float, stop, on_status=None) -> SentinelStats:
    """Wake at t0 + k ts (and at least every POLL_S) until `duration` (0: on) or stop();
    every STATUS_EVERY_S, on_status(SentinelStats.status) if given."""
    stats = SentinelStats(ts)
    start = time.monotonic()
    k = 1
    last = start
    status_due = start + STATUS_EVERY_S
    while not stop() and (not duration or last - start < duration):
        deadline = start + k * ts
        asked = max(0.0, min(deadline, last + POLL_S) - last)
        time.sleep(asked)
        now = time.monotonic()
        stats.note_gap(now - last, asked)
        last = now
        if now >= deadline:
            # as the controller's loop core does: the deadlines a whole period or more behind
            # are skipped, each an overrun, and the latest is served
            behind = math.floor((now - start) / ts + 1e-9) - k
            if behind > 0:
                stats.overruns += behind
                k += behind
            stats.note_deadline(now - (start + k * ts))
            k += 1
        if on_status is not None and now >= status_due:
            on_status(stats.status(now))
            status_due = now + STATUS_EVERY_S
    return stats


def write_status(path: Path, status: dict) -> None:
    """Replace `path` with `status` at once (a reader never sees half a file)."""
    part = path.with_name(path.name + ".part")
    part.write_text(json.dumps(status))
    os.replace(part, path)


def main(argv: list[str] | None = None) -> int:
    """Run until --duration, SIGTERM or SIGINT; write the summary to --out (or stdout)."""
    stop_with_parent()
    parser = argparse.ArgumentParser(prog="python -m rhc_hil.sentinel", description=__doc__.splitlines()[0])
    parser.add_argument("--ts", type=float, default=0.1, help="period, s")
    parser.add_argument("--duration", type=float, default=0.0, help="s (0: until stopped)")
    parser.add_argument("--out", default=None)
    parser.add_argument("--status", default=None, help="a file rewritten each second with the last second's worst")
    parser.add_argument("--realtime", default=None, metavar="PRIORITY|require",
                        help="at SCHED_FIFO, as the loops beside it (rhc_hil.runtime.realtime)")
    args = parser.parse_args(argv)
    if not (math.isfinite(args.ts) and 0 < args.ts <= 10) or not (math.isfinite(args.duration) and args.duration >= 0):
        print("rhc_hil.sentinel: error: --ts must be in (0, 10] s and --duration >= 0", file=sys.stderr)
        return 2
    try:
        request = request_of(args.realtime, None)
        line = enter_realtime(request)
    except (ValueError, RealtimeRefused) as exc:
        print(f"rhc_hil.sentinel: error: {exc}", file=sys.stderr)
        return 2
    if line:
        print(f"rhc_hil.sentinel: {line}", file=sys.stderr, flush=True)
    stopped = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stopped.append(True))
    on_status = (lambda status: write_status(Path(args.status), status)) if args.status else None
    stats = run_sentinel(args.ts, args.duration, lambda: bool(stopped), on_status)
    text = json.dumps(stats.summary(), indent=2) + "\n"
    if args.out:
        Path(args.out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
