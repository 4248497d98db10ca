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


def test_nothing_is_planned_for_until_the_latency_is_learnt():
    from rhc_hil.controller.latency import LatencyEstimator

    estimate = LatencyEstimator(WINDOW, THRESHOLD, RUN)
    for sample in (0.8, 0.8):
        estimate.add(sample)
        assert estimate.update(0.0) is None and not estimate.learnt and estimate.planned_s is None
    estimate.add(0.8)
    assert estimate.update(0.0) == 0.8 and estimate.learnt and estimate.spread_s == 0.0


def test_the_latency_planned_for_covers_the_jitter():
    from rhc_hil.controller.latency import LatencyEstimator

    rng = random.Random(11)
    estimate = LatencyEstimator(WINDOW, THRESHOLD, RUN)
    late = 0
    for _ in range(2000):
        sample = 0.3 + rng.uniform(-0.02, 0.02)
        if estimate.learnt:
            late += sample > estimate.planned_s  # this move would reach the drive after its instant
        estimate.add(sample)
        estimate.update(0.0)
    # uniform +-20 ms: the median is 0.3 s and the 90th percentile 16 ms above it; a window
    # of 20 estimates it with its own sampling error, so about 1 move in 10 is late, not 1 in 2
    assert 0.005 < estimate.spread_s < 0.03
    assert 0.03 < late / 2000 < 0.2


def test_a_steady_latency_has_no_spread_to_cover():
    from rhc_hil.controller.latency import LatencyEstimator

    estimate = LatencyEstimator(WINDOW, THRESHOLD, RUN)
    for _ in range(30):
        estimate.add(0.5605)
        estimate.update(0.0)
    assert estimate.spread_s == 0.0 and estimate.planned_s == 0.5605
