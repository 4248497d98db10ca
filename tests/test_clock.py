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
