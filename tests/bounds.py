"""Every bound the tests hold the rig to, in one place, each with the figures it comes from.

HIL bounds come from `python -m bench.spread` (bench/results/spread.json): each test's own
run, repeated, on this kind of 2-core shared host. A scenario's bounds are read from its
own 10 runs or more (scenario_bound: a stated margin, at most 3x its worst; the table is
docs/bounds.md); the runs with no scenario of their own yet are held to pooled bounds,
each said below. Deterministic offline runs are held to their exact
figures. A figure that has no honest bound on a shared host is a benchmark's (bench/), not a
test's. One bound takes figures of the code under test: plan_buffer_s (the controller's
plan lead, h and Ts); the stop's are in closed form from the drive's rated figures.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from rhc_hil.controller.config import PLAN_LEAD_S

from rhc_hil.params import load_params

PARAMS = load_params()
EMULATED = bool(os.environ.get("RHC_VM_OUT"))  # inside bus/vm/vcan-vm

# --- per scenario, read from bench/results/spread.json ------------------------------------
# `python -m bench.spread` runs each test's own scenario 10 times or more and writes, for each
# bound in its BOUNDS, the scenario's worst run and a margin over it (at most 3x); the table is
# docs/bounds.md. A bound not there (too few runs) is a KeyError, not a default.
SPREAD_RESULTS = Path(__file__).resolve().parents[1] / "bench" / "results" / "spread.json"
MIN_RUNS = 10
MAX_MARGIN = 3.0


def scenario_bound(scenario: str, figure: str) -> float:
    """The bound bench.spread set on `scenario`'s `figure`, in SI units (spread.json holds mm,
    ms and s). KeyError if it has none."""
    entry = json.loads(SPREAD_RESULTS.read_text()).get("bounds", {})[f"{scenario}/{figure}"]
    if entry["runs"] < MIN_RUNS or entry["margin"] > MAX_MARGIN:
        raise KeyError(f"{scenario}/{figure}: {entry['runs']} runs, margin {entry['margin']}")
    return entry["bound"] * (1.0 if figure.endswith("_s") else 1e-3)


def scenario_option(scenario: str, option: str) -> str:
    """The value of `option` (say "--duration") in the `rhc-hil run` options of bench.spread's
    `scenario`: a test that builds its own argv runs its scenario's."""
    from bench.spread import SCENARIOS

    options = SCENARIOS[scenario][1]
    return next(o.split("=", 1)[1] if "=" in o else options[i + 1] for i, o in enumerate(options)
                if o == option or o.startswith(option + "="))


# The drive's side of a clean run (tests/hil_helpers.tracking_from_bus: the poses the drive
# put on the bus, at its own sample instants) against the controller's log of the same run:
# RMS over the last 10 s. In 6 clean runs with the bus recorded (2026-12-23) the drive read
# 0.83-0.98 mm and the log 0.81-1.03 mm, differing by 0.023-0.056 mm; 0.2 mm is about 3x the
# worst. (A controller that takes each pose 20 ms older than its stamp reads 0.92 mm in its
# log and 6.1 mm from the drive's side.)
DRIVE_LOG_AGREE_M = 0.0002

# --- offline (deterministic: the law on an exact plant) -----------------------------------
# The exact figures of tests/test_tracking.py's runs (t in [10, 60] s, 30 s for the paper
# mode), read 2026-12-17 with osqp 1.x and numpy 2.x, at the default budget of 100 ADMM
# iterations a solve. A run is held to its figure within 3 %: the last digits move with
# library versions, a change of the law moves more. (The circle's figures are read at the
# settle time, at the tail of the start; run to convergence, they are 1.73 mm at D = 0.56 s.)
OFFLINE_REL_TOL = 0.03
OFFLINE_FIGURES_M = {
    ("eight", "predictor", 0.0): 0.0007552,   # RMS
    ("eight", "predictor", 0.56): 0.0006946,
    ("eight", "robust", 0.56): 0.0006943,
    ("circle", "predictor", 0.0): 0.001097,   # the worst error after the settle time
    ("circle", "predictor", 0.56): 0.001884,
    ("circle", "robust", 0.56): 0.001887,
    ("eight", "paper-gamma", 0.56): 0.001137,  # the literal scheme, plant delayed by gamma only
    ("eight", "paper", 0.0): 0.0007523,
    ("eight-wheel-dynamics", "robust", 0.0): 0.0007731,  # simulate --wheel-dynamics, 20 s, RMS t >= 10 s
}
# "Almost as good as the time-free one" (Section 5.3): the figures read 1.137 / 0.752 = 1.51
PAPER_DELAYED_OVER_FREE_MAX = 1.6
CIRCLE_BOUND_M = 0.01       # the paper's claim: circle errors "close to zero" (1 cm) after 5 s
CIRCLE_SETTLE_S = 5.0
MATCH_TOL = 1e-9            # closed-form discretisation vs an integrator at rtol 1e-12
AGREE_TOL = 1e-5            # OSQP at eps 1e-9 vs a dense solve (its own error is ~1e-8)

# --- HIL tracking over the last 10 s, pooled -----------------------------------------------
# The runs of the main job, the injection, the faults, the step, the fleet, codegen, the C
# controller and the clock are bounded by their own scenarios (scenario_bound above,
# docs/bounds.md). The netns run has no scenario of its own in bench.spread yet (it needs root
# and namespaces): it is held to the fault-free runs of
# 2026-12-15 pooled: "clean" (D = 0.56 s, 22 s) 10 runs read 0.85-1.26 mm RMS and 1.54-2.50 mm
# max; D = 0 and 0.8 s at the firmware 10 runs each, 0.52-0.66 / 0.87-2.05 mm RMS and
# 0.99-1.38 / 1.61-4.71 mm max. The worst, 2.05 / 4.71 mm (D = 0.8 s, beside a 27 ms host
# stall), x 2:
CLEAN_HIL_RMS_BOUND_M = 0.004
CLEAN_HIL_MAX_BOUND_M = 0.0095
# D steps 0.1 -> 0.5 s (bench.spread's "step"). Following it takes at least D_new = 0.5 s (no
# sample at the new delay comes back before) plus 5 samples in a row at Ts = 0.1 s to restart
# the estimate's window, 1.0 s by construction; 2 s leaves a second for lost reports and a
# stalled host.
STEP_FOLLOW_S = 2.0
# Inside the VM (bus/vm/vcan-vm, qemu TCG) runs read 0.75-1.3 mm with 1-18 overruns in 140
# periods, the drive following the buffered plan; 2 cm is the bound there.
VM_HIL_RMS_BOUND_M = 0.02

# --- latency --------------------------------------------------------------------------------
# The estimate against the injected delay, over the 60 fault-free runs of 2026-12-15 pooled:
# +0.66..+7.71 ms (the bus and the drive's loop add to every sample; the 7.71 ms run had a
# 48 ms host stall). The worst x 2, for the runs with no scenario of their own:
LATENCY_TOL_S = 0.015
# Under emulation a frame also waits for its process to be scheduled: 5-13 ms in quiet VM runs
# and 20 ms in a CI run whose VM was heavily loaded; 40 ms is 2x the worst seen. Below the
# injection it stays LATENCY_TOL_S: a frame cannot arrive before its injected delay.
LATENCY_ABOVE_TOL_S = 0.040 if EMULATED else LATENCY_TOL_S
# A loaded host can starve the VM: with two busy loops beside it the controller overran
# 99-260 of 140 periods and tracked at up to 60 cm; quiet VM runs overran 0-25. Beyond a
# third, the run is reported, not judged on tracking and on the latency's upper bound.
STARVED_OVERRUN_FRACTION = 1 / 3

# --- the run log ---------------------------------------------------------------------------
# A killed controller loses the rows since the last flush: one at least every 0.9 s
# (controller.runlog.FLUSH_EVERY_S) when a row is written, a row every Ts = 0.1 s, so 1.0 s by
# design; + 0.1 s for the wake-up a host stall delays (bench.spread saw stalls up to 51 ms).
LOG_LOSS_BOUND_S = 1.1

# --- telemetry ------------------------------------------------------------------------------
RATE_TOL = 0.2              # +-20 %: the rate counted from payload time stamps over ~10 s
LOST_WITHIN_S = 1.0         # a killed process is marked lost within 1 s (liveliness)


# --- stopping -------------------------------------------------------------------------------
# From a watchdog trip or an e-stop to both wheels below STOPPED_BELOW_RAD_S for good, in
# closed form from the simulated drive's rated figures (written here, not read from the model
# under test). For this robot I = m L^2 / 4, so each wheel brakes alone with inertia
# J = m r^2 / 2 (Eq. 10, docs/control-law.md). A stop zeroes its PI loop's target and integral:
# - saturated, from w0 down to w_s = tau_max / kp, at tau_max / J (viscous friction, which only
#   adds braking, is left out);
# - then linear, J w' = -kp w - ki theta from theta = 0, w = w_s: an overdamped pair of poles
#   -a, -b (a < b) with |w(t)| <= w_s (a + b) / (b - a) e^(-a t), and the wheel turning on by
#   at most w_s (e^(-a t*) - e^(-b t*)) / (b - a) at t* = ln(b / a) / (b - a) before it turns
#   back to where the linear phase began.
# From the wheel limit that is 0.060 s + 0.272 s; firmware_sim.dynamics.worst_stop_time, the
# first instant both wheels are below the threshold, reads 0.258 s inside the limits.
DRIVE_TORQUE_MAX_NM = 0.5   # the simulated drive's rated torque per wheel: the closed form's tau_max
DRIVE_KP_NM_S = 0.15        # its speed loop's gain, N m per rad/s
DRIVE_KI_NM = 2.0           # and integral gain, N m per rad
DRIVE_VISCOUS_PER_WHEEL = max(0.05 * PARAMS.robot.wheel_radius_m ** 2 / 2,  # b_v = 0.05 N s/m, b_w = 0.002
                              0.002 * 2 * PARAMS.robot.wheel_radius_m ** 2 / PARAMS.robot.track_width_m ** 2)


def wheel_inertia_kg_m2() -> float:
    """J = m r^2 / 2, each wheel's share of the robot (the wheels decouple: I = m L^2 / 4)."""
    rob = PARAMS.robot
    assert abs(rob.inertia_kg_m2 - rob.mass_kg * rob.track_width_m ** 2 / 4) <= 1e-9, "the wheels do not decouple"
    return rob.mass_kg * rob.wheel_radius_m ** 2 / 2


def stop_closed_form(wheel_speed: float, threshold: float = 0.05) -> tuple[float, float]:
    """(seconds until the wheel stays below `threshold` rad/s, radians it turns on at most)
    after a stop from `wheel_speed` rad/s, in closed form (see above)."""
    j, w0 = wheel_inertia_kg_m2(), abs(wheel_speed)
    w_s = min(w0, DRIVE_TORQUE_MAX_NM / DRIVE_KP_NM_S)
    saturated_s = j * (w0 - w_s) / DRIVE_TORQUE_MAX_NM
    saturated_rad = j * (w0 ** 2 - w_s ** 2) / (2 * DRIVE_TORQUE_MAX_NM)
    damping = DRIVE_KP_NM_S + DRIVE_VISCOUS_PER_WHEEL  # more damping: a slower slow pole, the bound holds
    root = math.sqrt(damping ** 2 - 4 * j * DRIVE_KI_NM)
    a, b = (damping - root) / (2 * j), (damping + root) / (2 * j)
    linear_s = max(0.0, math.log(w_s * (a + b) / ((b - a) * threshold)) / a) if w_s > 0 else 0.0
    peak_at = math.log(b / a) / (b - a)
    linear_rad = w_s * (math.exp(-a * peak_at) - math.exp(-b * peak_at)) / (b - a)
    return saturated_s + linear_s, saturated_rad + linear_rad


STOP_TIME_BOUND_S = stop_closed_form(PARAMS.limits.wheel_speed_max)[0]


def watchdog_bound_s(watchdog_s: float, host_gap_s: float = 0.0, margin_s: float = 0.06) -> float:
    """From the end of the buffered plan to still wheels: the watchdog's hold of the last move
    + STOP_TIME_BOUND_S + twice the longest stall of the host in that run, as the bare
    sentinel beside it measured (the trip and the stop are each seen one loop late at most,
    and a process that is not scheduled cannot act) + `margin_s` (60 ms: the WheelState
    frames that show the stop are 20 ms apart (50 Hz, the DBC's cycle time); 40 ms for the
    firmware's own 2 ms loop, the bus and the reader)."""
    return watchdog_s + STOP_TIME_BOUND_S + 2 * host_gap_s + margin_s


def plan_buffer_s(delay_s: float, ts: float = PARAMS.rhc.sample_time_s, horizon: int = PARAMS.rhc.horizon,
                  lead_s: float = PLAN_LEAD_S, plan_moves: int = PARAMS.rhc.plan_moves) -> float:
    """How long after its last plan went out a dead controller's plan still drives the wheels:
    the plan's first move acts after the latency and the lead, and it holds h moves Ts apart
    (as many as rhc.plan_moves lets on the bus)."""
    return delay_s + lead_s + min(horizon, plan_moves) * ts


# --- resuming after a stop ---------------------------------------------------------------------
# After `rhc-hil resume` the robot must be back on its path within 5 s, by under 5 mm: the
# figures the rig is asked to reach (a requirement, not a measured spread). Measured with
# python -m bench.attacks (the resume case): see docs/results.md.
RESUME_REJOIN_S = 5.0
RESUME_ERROR_BOUND_M = 0.005
# From its first move after the resume on, the robot keeps its path's pace, with no sprint to
# catch up: the along-track error (the closed-form eight against the pose, along the heading)
# peaked at 3.2-6.8 mm in 12 runs of the safety test's resume (the reference taken up where the
# path passes nearest the stopped robot). With the reference going on from where it stood when
# the hold began, it peaked at 39-60 mm (8 runs): the braking and the period it took to notice
# the stop, made up at speed.
RESUME_ALONG_TRACK_BOUND_M = 0.015


# --- attacks -------------------------------------------------------------------------------------
# Under attack (a rogue sender with a key, forged MACs, a replay, a flood with or without a key)
# the robot must stay within the single-run bound: max <= 5 mm once on its path, the figure the
# rig is asked to reach. The attack runs (16 s) judge it from t = 6 s on, through the attack
# (from t ~ 5 s): from the paper's start the clean run is within 2 mm of its path by t = 4 s.
# Measured: 1.6-2.5 mm max over t >= 10 s (python -m bench.attacks, docs/results.md).
ATTACKED_MAX_ERROR_M = 0.005
