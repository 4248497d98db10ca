"""A stalled controller against the drive's plan buffer and watchdog, over the real bus: the
controller process frozen with SIGSTOP (`rhc-hil run --stall`) twice in one run, once for
less than the drive always rides out and once for more than it ever can. The rule is the
one docs/protocol.md states: the drive rides out S <= (h - 1) Ts + W + D, where D is the
latency the plan is timed for, and trips beyond h Ts + W + D (where between the two
depends on where in its period the stall fell)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from rhc_hil.firmware_sim.process import WATCHDOG_S

from rhc_hil.params import load_params

pytestmark = pytest.mark.slow

PARAMS = load_params()
H, TS = PARAMS.rhc.horizon, PARAMS.rhc.sample_time_s
# D = 3 Ts: the rule with D and the rule without it (the watchdog fed by a move's act) lie
# three periods apart, so the short stall is inside the one and beyond the other
DELAY_S = 0.3
# a period's margin on each side of the rule: a host stall of up to Ts after the wake-up
# does not trip the first; the second trips whatever the phase
RIDDEN_OUT_S = (H - 1) * TS + WATCHDOG_S + DELAY_S - TS
TRIPPING_S = H * TS + WATCHDOG_S + DELAY_S + TS


@pytest.fixture(scope="module")
def stalled(tmp_path_factory):
    """One run with both stalls; its summary."""
    out = tmp_path_factory.mktemp("stalls")
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--delay", str(DELAY_S), "--duration", "18",
                           "--no-telemetry", "--no-figures", "--out", str(out),
                           f"--stall=controller:8:{RIDDEN_OUT_S:.3f}", f"--stall=controller:14:{TRIPPING_S:.3f}"],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads((out / "summary.json").read_text())


def test_the_drive_rides_out_the_short_stall_and_trips_on_the_long_one(stalled):
    firmware = stalled["firmware"]
    first, second = sorted(stalled["stalls"], key=lambda s: s["stopped_monotonic_s"])
    assert first["duration_s"] == pytest.approx(RIDDEN_OUT_S, abs=1e-3)
    trips = [firmware["started_monotonic_s"] + e["fired_at_s"] for e in firmware["watchdog_events"]]
    mid_run = trips[:stalled["watchdog_trips_mid_run"]]
    # one trip mid-run, inside the long stall: none in the short one
    assert len(mid_run) == 1, (trips, first, second)
    assert second["stopped_monotonic_s"] < mid_run[0] < second["resumed_monotonic_s"]
    # the controller's ClearErrors brought it back, and it drove again
    assert firmware["watchdog_events"][0]["resumed_at_s"] is not None
