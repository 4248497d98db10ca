"""The controller's latency estimate: a windowed median that follows a step quickly."""

from __future__ import annotations

import random
from collections import deque

from rhc_hil.bus.protocol import signed_wrapped
from rhc_hil.controller.latency import robust_latency

WINDOW, THRESHOLD, RUN = 20, 0.005, 5  # the controller's defaults


def _feed(samples: list[float]) -> list[float]:
    window: deque[float] = deque(maxlen=WINDOW)
    estimates = []
    for sample in samples:
        window.append(sample)
        estimates.append(robust_latency(window, THRESHOLD, RUN) if len(window) >= 3 else float("nan"))
    return estimates


def test_a_step_is_followed_within_the_change_run():
    estimates = _feed([0.1] * 30 + [0.5] * 30)
    # RUN samples past the step restart the window; a plain median would need WINDOW/2 + 1
    assert estimates[30 + RUN - 2] == 0.1 and estimates[30 + RUN - 1] == 0.5


def test_jitter_alone_never_restarts_the_window():
    rng = random.Random(4)
    window: deque[float] = deque(maxlen=WINDOW)
    restarts = 0
    for _ in range(20_000):  # 2000 s of commands at Ts = 0.1 s with +-20 ms uniform jitter
        window.append(0.3 + rng.uniform(-0.02, 0.02))
        if len(window) == WINDOW:
            robust_latency(window, THRESHOLD, RUN)
            restarts += len(window) < WINDOW
    assert restarts == 0  # the 4-MAD margin (~40 ms here) is beyond the jitter's own +-20 ms


def test_signed_wrap_of_the_firmware_receive_time():
    period = 6.5536
    assert abs(signed_wrapped(0.0003, period) - 0.0003) < 1e-12
    assert abs(signed_wrapped(-0.0002 % period, period) + 0.0002) < 1e-9  # read just before send returned
