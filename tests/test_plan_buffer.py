"""The drive's plan buffer under a lossy, jittery link: a property test over its pure logic
(firmware_sim.driver with firmware_sim.schedule), with random loss, duplication,
reordering and arrival jitter of the moves of consecutive plans.

The invariants are stated from what was delivered, not from the buffer's own state:
- the move in force comes from the newest plan received that covers now (its first move
  received is due, and its end, known from any of its moves, is still ahead);
- the watchdog never trips while a plan received covers now.
"""

from __future__ import annotations

from dataclasses import dataclass

from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from rhc_hil.bus.protocol import wrapped_time
from rhc_hil.firmware_sim.driver import BOOT_TIME_S, Driver, DriverConfig
from rhc_hil.firmware_sim.dynamics import DifferentialDrive

T0 = 50.0
TICK = 0.002          # the firmware's 500 Hz loop
WATCHDOG_S = 0.1


@dataclass(frozen=True)
class Frame:
    plan: int          # which plan (0, 1, ...), sent in this order
    index: int         # its place in the plan
    moves: int         # the plan's length
    act_at: float
    arrives: float


def _on_the_wire(t: float) -> float:
    """An instant as a frame carries it: to the stamp's 0.1 ms."""
    return round(t / 1e-4) * 1e-4


@st.composite
def links(draw):
    """Consecutive plans, and what a lossy, jittery link does to each of their frames."""
    ts = draw(st.sampled_from([0.01, 0.02, 0.05, 0.1]))
    horizon = draw(st.integers(1, 6))
    latency = draw(st.floats(0.0, 0.3))
    lead = draw(st.floats(0.0, 0.03))
    plans = draw(st.integers(2, 40))
    jitter = draw(st.floats(0.0, 3 * ts))
    loss = draw(st.sampled_from([0.0, 0.1, 0.3]))
    duplicate = draw(st.sampled_from([0.0, 0.1]))
    # plan 0 is the controller's still plan (max(2, h) moves), delivered whole: the drive
    # learns the plan step from it, as it does from the still plans of the learning phase
    frames = [Frame(0, j, max(2, horizon), _on_the_wire(T0 + 1.0 + latency + lead + j * ts), T0 + 1.0 + latency)
              for j in range(max(2, horizon))]
    for k in range(1, plans):
        sent = T0 + 1.0 + k * ts + draw(st.floats(0.0, 0.3 * ts))  # a late wake-up
        first_at = sent + latency + lead
        for j in range(horizon):
            if draw(st.floats(0, 1)) < loss:
                continue
            copies = 2 if draw(st.floats(0, 1)) < duplicate else 1
            for _ in range(copies):
                arrives = sent + latency + draw(st.floats(0.0, jitter))
                frames.append(Frame(k, j, horizon, _on_the_wire(first_at + j * ts), arrives))
    return ts, sorted(frames, key=lambda f: f.arrives)  # a stable sort: plan 0's frames stay in order


def _signals(frame: Frame) -> dict:
    speed = frame.plan * 100.0 + frame.index  # names the move it came from
    return {"Plan": frame.plan % 16, "Remaining": frame.moves - 1 - frame.index, "LeftSpeed": speed,
            "RightSpeed": speed, "ActAt": wrapped_time(frame.act_at)}


def _covering_plan(extents: dict[int, list[float]], now: float) -> int | None:
    """The newest plan received whose first move received is due and whose end is ahead."""
    for plan in sorted(extents, reverse=True):
        first, end = extents[plan]
        if first <= now < end - 1e-4:  # the end less 0.1 ms: the step is learnt from stamps
            return plan
    return None


# Plans 1-10 lost (the number wrapped), then 12 before 11: 11 acts from its instant until 12 begins
WRAPPED_AND_REORDERED = (0.01, [Frame(0, 0, 2, 51.0156, 51.0), Frame(0, 1, 2, 51.0256, 51.0),
                                Frame(12, 0, 1, 51.1356, 51.12), Frame(11, 0, 1, 51.1256, 51.125625)])


@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(links())
@example(WRAPPED_AND_REORDERED)
def test_the_newest_plan_received_is_in_force_and_the_watchdog_waits_for_it(params, link):
    ts, frames = link
    driver = Driver(DifferentialDrive(params, (0.0, 0.0, 0.0)), DriverConfig(watchdog_s=WATCHDOG_S), started=T0)
    driver.tick(T0 + BOOT_TIME_S, TICK)
    extents: dict[int, list[float]] = {}  # plan -> [first instant received, end], from what was delivered
    now, pending = T0 + BOOT_TIME_S, list(frames)
    end = max(f.act_at for f in frames) + 2 * WATCHDOG_S if frames else now
    while now < end and driver.state in ("READY", "RUNNING"):
        now += TICK
        while pending and pending[0].arrives <= now:
            frame = pending.pop(0)
            driver.receive_move(_signals(frame), now)
            extent = extents.setdefault(frame.plan, [frame.act_at, 0.0])
            extent[0] = min(extent[0], frame.act_at)
            extent[1] = max(extent[1], frame.act_at + (frame.moves - frame.index) * ts)
        driver.tick(now, TICK)
        covering = _covering_plan(extents, now)
        if covering != _covering_plan(extents, now - 1e-6) or covering != _covering_plan(extents, now + 1e-6):
            continue  # an instant falls on this tick to within float rounding: either answer is right
        if driver.state == "FAULT":
            assert covering is None, f"the watchdog tripped at {now - T0:.3f} s while plan {covering} covers it"
            break
        if covering is not None:
            in_force = driver.in_force
            assert in_force is not None and in_force.plan == covering % 16, (
                f"at {now - T0:.3f} s plan {covering} covers now, but the move in force is "
                f"{None if in_force is None else (in_force.left // 100, in_force.left % 100)}")
            assert in_force.act_at <= now + 1e-9
