"""Every bound the tests hold the rig to, in one place, each with the figures it comes from.

Timing-derived bounds are set from the measured spread of repeated runs on this kind of
2-core shared host; a figure that has no honest bound there is a benchmark's (bench/),
not a test's.
"""

from __future__ import annotations

import os

from rhc_hil.controller.config import PLAN_LEAD_S
from rhc_hil.controller.params import load_params



PARAMS = load_params()
EMULATED = bool(os.environ.get("RHC_VM_OUT"))  # inside bus/vm/vcan-vm

# --- offline (deterministic: the law on an exact plant) -----------------------------------
RMS_BOUND_EIGHT_M = 0.005   # RMS over t in [10, 60] s on the eight (measured 0.69-0.75 mm)
CIRCLE_BOUND_M = 0.01       # the paper's claim: circle errors "close to zero" (1 cm) after 5 s
CIRCLE_SETTLE_S = 5.0
MATCH_TOL = 1e-9            # closed-form discretisation vs an integrator at rtol 1e-12
AGREE_TOL = 1e-5            # OSQP at eps 1e-9 vs a dense solve (its own error is ~1e-8)

# --- HIL tracking, RMS over the last 10 s, fallback bus ------------------------------------
# Ten runs in a row of the main job (`python -m bench.repeat --runs 10`, D = 0.56 s) read
# 0.78-0.92 mm RMS, with host stalls of up to 111 ms among them; with two CPU hogs beside it
# 0.84 mm. A fault-free run is held to 5 mm, over 5x the worst of those.
CLEAN_HIL_RMS_BOUND_M = 0.005
# Under injected faults (frame loss, corruption, reordering, a restarted peer) runs have read
# up to 2.6 mm; 2 cm leaves room for a lost plan now and then. A lost track is 0.8 m or more
# (bench/results/injection.json). Inside the VM the same bound holds: its HIL runs read
# 0.75-1.3 mm with 1-18 overruns in 140 periods, the drive following the buffered plan.
HIL_RMS_BOUND_M = 0.02
# Scaled for D: the predictor rolls the pose forward over D, so pose-age and loop-jitter
# errors grow in proportion to the prediction length (rhc_hil.campaign.predictor_rms_bound_m).
predictor_rms_bound_m = None  # replaced below
# After a watchdog trip mid-run the robot stops, then catches up from behind the reference.
TRIPPED_RMS_BOUND_M = 0.05

# --- latency --------------------------------------------------------------------------------
# Natively the estimate sits within +0.0..+3.4 ms of what is injected (bench.injection, every
# D at either place): +-10 ms.
LATENCY_TOL_S = 0.010
# Under emulation a frame also waits for its process to be scheduled: 5-13 ms in quiet VM runs
# and 20 ms in a CI run whose VM was heavily loaded; 40 ms is 2x the worst seen. Below the
# injection it stays 10 ms: a frame cannot arrive before its injected delay.
LATENCY_ABOVE_TOL_S = 0.040 if EMULATED else LATENCY_TOL_S
# A loaded host can starve the VM: with two busy loops beside it the controller overran
# 99-260 of 140 periods and tracked at up to 60 cm; quiet VM runs overran 0-25. Beyond a
# third, the run is reported, not judged on tracking and on the latency's upper bound.
STARVED_OVERRUN_FRACTION = 1 / 3

# --- telemetry ------------------------------------------------------------------------------
RATE_TOL = 0.2              # +-20 %: the rate counted from payload time stamps over ~10 s
LOST_WITHIN_S = 1.0         # a killed process is marked lost within 1 s (liveliness)


# --- stopping -------------------------------------------------------------------------------
# From a watchdog trip or an e-stop to both wheels below 0.05 rad/s. Saturated braking alone
# takes w~max r^2 m / (2 tau_max) = 75 ms from the wheel limit (closed form, tests/test_dynamics);
# the PI loops' linear tail makes the worst over the feasible (v, w) 0.258 s at the defaults
# (firmware_sim.dynamics.worst_stop_time, read once, 2026-12-15). 0.30 s is that + 16 %: a brake
# twice as slow (0.52 s) breaks it.
STOP_TIME_BOUND_S = 0.30


def watchdog_bound_s(watchdog_s: float, host_gap_s: float = 0.0, margin_s: float = 0.05) -> float:
    """From the end of the buffered plan to still wheels: the watchdog's hold of the last move
    + STOP_TIME_BOUND_S + twice the longest stall of the host in that run, as the bare
    sentinel beside it measured (the trip and the stop are each seen one loop late at most,
    and a process that is not scheduled cannot act) + `margin_s` (50 ms: the firmware's own
    2 ms loop, the 100 Hz WheelState frames that show the stop, the bus and the reader)."""
    return watchdog_s + STOP_TIME_BOUND_S + 2 * host_gap_s + margin_s


def plan_buffer_s(delay_s: float, ts: float = PARAMS.rhc.sample_time_s, horizon: int = PARAMS.rhc.horizon,
                  lead_s: float = PLAN_LEAD_S) -> float:
    """How long after its last plan went out a dead controller's plan still drives the wheels:
    the plan's first move acts after the latency and the lead, and it holds h moves Ts apart."""
    return delay_s + lead_s + horizon * ts
