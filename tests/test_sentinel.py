"""The bare sentinel loop's status file: its last second's worst, for the run to publish."""

from __future__ import annotations

import json
import subprocess
import sys

from rhc_hil.sentinel import SentinelStats, write_status


def test_a_status_holds_its_window_s_worst_and_then_the_window_starts_again():
    stats = SentinelStats(ts=0.1)
    stats.note_deadline(0.003)
    stats.note_deadline(0.001)
    stats.note_gap(0.009, 0.002)
    first = stats.status(5.0)
    assert (first["t"], first["lateness_s_max"], first["gap_s_max"], first["periods"]) == (5.0, 0.003, 0.009, 2)
    stats.note_deadline(0.0005)
    second = stats.status(6.0)
    assert (second["lateness_s_max"], second["gap_s_max"], second["periods"]) == (0.0005, 0.0, 3)


def test_the_status_file_is_replaced_whole(tmp_path):
    path = tmp_path / "status.json"
    write_status(path, {"t": 1.0})
    write_status(path, {"t": 2.0})
    assert json.loads(path.read_text()) == {"t": 2.0} and sorted(p.name for p in tmp_path.iterdir()) == ["status.json"]


def test_the_sentinel_process_rewrites_its_status_each_second(tmp_path):
    status, out = tmp_path / "status.json", tmp_path / "sentinel.json"
    done = subprocess.run([sys.executable, "-m", "rhc_hil.sentinel", "--ts", "0.05", "--duration", "2.5",
                           "--status", str(status), "--out", str(out)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    last, summary = json.loads(status.read_text()), json.loads(out.read_text())
    # the last status came at 2 s (statuses at 1 s and 2 s): about 40 of the run's 50 periods
    assert 30 <= last["periods"] <= summary["periods"] and last["sample_time_s"] == 0.05
    assert 0.0 <= last["lateness_s_max"] <= summary["gap_max_s"]  # a deadline is no later than the gap it fell in


class _StallingClock:
    """time for rhc_hil.sentinel: a sleep takes what it asks, and the first sleep past
    `stall_at` s takes `stall_s` more, as a host stall would."""

    def __init__(self, stall_at: float, stall_s: float) -> None:
        self.now, self.stall_at, self.stall_s = 100.0, 100.0 + stall_at, stall_s

    def monotonic(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds
        if self.stall_s and self.now >= self.stall_at:
            self.now, self.stall_s = self.now + self.stall_s, 0.0


def test_a_stalled_sentinel_skips_the_deadlines_it_passed_and_counts_each_as_it_counts_them_due(monkeypatch):
    """As the controller's loop core does: a wake-up a whole period or more behind skips the
    deadlines passed (each an overrun) and serves the latest, so that the two loops' overrun
    fractions are of the same deadlines."""
    from rhc_hil import sentinel
    from rhc_hil.runtime.periods import overrun_fraction

    clock = _StallingClock(stall_at=1.0, stall_s=0.55)
    monkeypatch.setattr(sentinel, "time", clock)
    stats = sentinel.run_sentinel(0.1, 3.0, lambda: False)
    # the stall began at the 1.0 s deadline's wake-up and ended at 1.55 s: 1.1 .. 1.5 s passed
    assert stats.overruns == 5
    assert stats.periods + stats.overruns == 30  # every deadline of 3 s, served or skipped
    assert stats.lateness_s.percentile(100) < 0.1  # the one served after the stall is less than a period late
    assert overrun_fraction(stats.periods, stats.overruns) == stats.summary()["overrun_fraction"] == 5 / 30
