"""The load that recorded frames put on a bus of a given bit rate: pure, frames in, figures
out.

A capture (candump -L, .asc, .blf: anything python-can's LogReader reads) holds each frame's
receive time, which is the instant of its last bit. Each frame is counted on the wire for its
exact bit count (bus/wire.py: stuff bits on its own bits, interframe space included) just
before that instant. This is the figure can-utils' `canbusload -e` gives for classic frames,
computed the same way, so either can check the other.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable

import can
from rhc_hil.bus.arbiter import add_busy, percentile, window_loads
from rhc_hil.bus.wire import frame_bits


def capture_load(messages: Iterable[can.Message], bitrate: float, data_bitrate: float | None = None,
                 window_s: float = 1.0) -> dict:
    """The load of `messages` (each stamped with its last bit, in s) on a bus of `bitrate`
    (and `data_bitrate` for FD frames with bit rate switching): over the span from the first
    frame's first bit to the last frame's last bit, and per `window_s` window, in %; frames
    and bits in all and per identifier."""
    if not bitrate > 0 or (data_bitrate is not None and not data_bitrate > 0) or not window_s > 0:
        raise ValueError("the load needs bitrate > 0, data_bitrate > 0 and window_s > 0")
    windows: dict[int, float] = defaultdict(float)
    per_id: dict[int, dict] = {}
    frames = bits_nominal = bits_data = 0
    busy_s = 0.0
    first = last = None
    for msg in messages:
        if msg.is_error_frame:
            continue
        bits = frame_bits(msg)
        seconds = bits.seconds(bitrate, data_bitrate)
        start = msg.timestamp - seconds
        add_busy(windows, start, msg.timestamp, window_s)
        first = start if first is None else min(first, start)
        last = msg.timestamp if last is None else max(last, msg.timestamp)
        frames += 1
        busy_s += seconds
        bits_nominal += bits.nominal
        bits_data += bits.data
        counts = per_id.setdefault(msg.arbitration_id, {"frames": 0, "bits": 0})
        counts["frames"] += 1
        counts["bits"] += bits.total
    span = (last - first) if frames else 0.0
    loads = window_loads(windows, window_s, int(last / window_s) + 1) if frames else []
    return {"bitrate": bitrate, "data_bitrate": data_bitrate, "frames": frames, "bits_nominal": bits_nominal,
            "bits_data": bits_data, "busy_s": busy_s, "span_s": span,
            "load_pct": 100.0 * busy_s / span if span > 0 else 0.0,
            "load_window_s": window_s, "load_pct_windows": loads,
            "load_pct_window_p50": percentile(loads, 50), "load_pct_window_max": max(loads, default=None),
            "per_id": {f"0x{ident:03X}": counts for ident, counts in sorted(per_id.items())}}
