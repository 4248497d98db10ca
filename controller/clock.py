"""The offset between the controller's clock and the firmware's, from ClockSync/ClockEcho
exchanges (the NTP on-wire computation with a minimum-delay filter). Pure: the four time
stamps come in as arguments.

Stamps travel modulo TIME_WRAP_S, so the offset is known modulo it too, which is all that
mapping a time onto a wrapped stamp needs. With both ends on one host (--clock shared) the
offset is zero and no exchange is needed.
"""

from __future__ import annotations

from collections import deque

from rhc_hil.bus.protocol import signed_wrapped

FILTER = 8  # exchanges kept; the one with the shortest round trip gives the offset


class ClockOffset:
    """firmware time - controller time, from the exchange with the shortest round trip."""

    def __init__(self, shared: bool) -> None:
        self.shared = shared
        self._exchanges: deque[tuple[float, float]] = deque(maxlen=FILTER)  # (round trip, offset)
        self.offset_s: float | None = 0.0 if shared else None
        self.round_trip_s: float | None = None

    @property
    def known(self) -> bool:
        """Whether times can be mapped onto the firmware's clock yet."""
        return self.offset_s is not None

    def add_exchange(self, sent: float, fw_received: float, fw_sent: float, received: float) -> None:
        """One exchange: our send time, the firmware's receive and send times (wrapped stamps),
        our receive time."""
        if self.shared:
            return
        outward = signed_wrapped(fw_received - sent)
        back = signed_wrapped(received - fw_sent)
        round_trip = outward + back
        if round_trip < 0:
            return  # not one exchange: stamps from two different requests
        self._exchanges.append((round_trip, (outward - back) / 2))
        self.round_trip_s, self.offset_s = min(self._exchanges)

    def to_firmware(self, t: float) -> float:
        """A controller time on the firmware's clock (modulo TIME_WRAP_S where not shared)."""
        return t + self.offset_s

    def from_firmware(self, t_fw: float) -> float:
        """A firmware time (or wrapped stamp) on the controller's clock, modulo TIME_WRAP_S."""
        return t_fw - self.offset_s
