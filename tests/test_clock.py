"""The controller-to-firmware clock offset from ClockSync/ClockEcho exchanges."""

from __future__ import annotations

import pytest
from rhc_hil.bus.protocol import wrapped_time
from rhc_hil.controller.clock import ClockOffset

OFFSET = 1234.5678  # the firmware's clock runs this far ahead of the controller's


def _exchange(clock: ClockOffset, sent: float, out_s: float, residence_s: float, back_s: float) -> None:
    fw_received = sent + out_s + OFFSET
    fw_sent = fw_received + residence_s
    clock.add_exchange(sent, wrapped_time(fw_received), wrapped_time(fw_sent), fw_sent - OFFSET + back_s)


def test_a_symmetric_link_gives_the_offset_modulo_the_stamps_wrap():
    clock = ClockOffset(shared=False)
    assert not clock.known
    _exchange(clock, 10.0, 0.002, 0.0015, 0.002)
    assert clock.known
    planned = 20.0
    assert wrapped_time(clock.to_firmware(planned)) == pytest.approx(wrapped_time(planned + OFFSET), abs=1e-4)
    assert clock.round_trip_s == pytest.approx(0.004, abs=2e-4)


def test_the_shortest_round_trip_wins_and_asymmetry_costs_half_of_itself():
    clock = ClockOffset(shared=False)
    _exchange(clock, 10.0, 0.030, 0.001, 0.002)  # a queued request: 28 ms of asymmetry
    late = clock.offset_s
    _exchange(clock, 11.0, 0.002, 0.001, 0.002)
    assert clock.round_trip_s == pytest.approx(0.004, abs=2e-4)
    error = lambda offset: (offset - OFFSET + 3.2768) % 6.5536 - 3.2768  # noqa: E731
    assert abs(error(clock.offset_s)) < 2e-4 and error(late) == pytest.approx(0.014, abs=2e-4)


def test_a_shared_clock_needs_no_exchange():
    clock = ClockOffset(shared=True)
    assert clock.known and clock.to_firmware(5.0) == 5.0 and clock.from_firmware(5.0) == 5.0


@pytest.mark.slow
def test_a_drive_with_its_own_clock_over_an_asymmetric_link_tracks_as_on_one_clock(tmp_path):
    """The drive's time base 1234.5 s ahead (--clock-offset), the controller mapping it by
    ClockSync (--clock separate), and a gateway that delays 0.3 s towards the drive and
    0.01 s back. The exchange cannot see the asymmetry, so its offset is off by half of it
    (145 ms), and the latency it reports (drive receive time minus send time, less that
    offset) is half the round trip. Both are off by the same amount, which cancels in the
    prediction: the moves still arrive before they act, and the robot tracks as on one clock."""
    import json
    import subprocess
    import sys

    from rhc_hil.bus.protocol import signed_wrapped

    from bench.spread import SCENARIOS
    from tests.bounds import scenario_bound
    from tests.hil_helpers import tracking_from_log

    forward_s, back_s, offset_s = 0.3, 0.01, 1234.5
    out = tmp_path / "run"
    options = ["--clock", "separate", "--clock-offset", str(offset_s), "--delay", "0", "--duration", "16",
               "--gateway", f"--fwd-delay {forward_s} --back-delay {back_s}"]
    assert options == SCENARIOS["clock_separate"][1]  # the run its bounds were measured on
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", *options, "--no-telemetry", "--out", str(out)],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:] + proc.stdout[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["firmware"]["clock_offset_s"] == offset_s
    half_asymmetry = (forward_s - back_s) / 2
    # known modulo the stamps' period; 20 ms: the gateway's and the host's scheduling
    assert signed_wrapped(summary["clock_offset_s"] - (offset_s + half_asymmetry)) == pytest.approx(0.0, abs=0.02)
    assert summary["latency_measured_s"] == pytest.approx(forward_s - half_asymmetry, abs=0.02)
    tracking = tracking_from_log(out)  # bench.spread's clock_separate
    assert tracking["rms_last10s_m"] <= scenario_bound("clock_separate", "rms_last10s_mm")
    assert tracking["max_last10s_m"] <= scenario_bound("clock_separate", "max_last10s_mm")
    assert summary["watchdog_trips_mid_run"] == 0
