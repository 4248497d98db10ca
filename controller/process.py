"""`rhc-hil controller`: the RHC as its own OS process, talking to the firmware over CAN.

Start-up waits for the firmware's heartbeat (and, with --clock separate, for the clock
offset). Then, every Ts on absolute monotonic deadlines: take the freshest time-stamped
pose, run the law at the actual wake-up instant, and stream the whole plan u_0 .. u_{h-1}
as time-stamped moves, u_0 to act at now + D. The drive follows the buffered plan, so a
late period costs nothing until it runs out. D is the measured latency (send -> the frame
reached the drive, from the firmware's reports) plus a lead for the step's own time. The
prediction integrates through the moves at the instants the drive reports they acted, and
through the plan after that. No pose for N periods: a still plan (zero moves), and hold until fresh
feedback returns.
"""

from __future__ import annotations

import enum
import json
import math
import signal
import statistics
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from rhc_hil.bus.connect import BusError, ReconnectingBus, named_bus_can_be_there, open_bus_or_report, start_receiver
from rhc_hil.bus.keys import open_security, stale_epoch_hint
from rhc_hil.bus.protocol import (
    ESTOP_REASON_INTRUSION,
    MAX_PLAN_MOVES,
    OBSERVER_FEEDBACK,
    Decoder,
    Encoder,
    accepted_frames,
    node_filters,
    refusals_by_cause,
    unwrap_time,
    wrapped_time,
)
from rhc_hil.bus.secoc import SYNC_PERIOD_S

from rhc_hil.params import load_params
from rhc_hil.runtime.heap import freeze_start_up_heap
from rhc_hil.runtime.periods import came_due
from rhc_hil.runtime.realtime import RealtimeLoop, request_of

from .base import timed_step
from .clock import ClockOffset
from .config import ControllerConfig
from .feedback import FeedbackListener
from .firmware_policy import FirmwarePolicy
from .kinematics import wheel_speeds
from .latency import LatencyEstimator
from .link import SENT_KEPT, CommandLink
from .report import controller_state_payload
from .runlog import LogWriter, Window
from .trajectory import Shifted
from .trajectory_file import make_trajectory

CLOCK_SYNC_EVERY_S = 1.0
FIRMWARE_POLL_S = 0.05     # how often the loop looks for the drive's heartbeat before it drives
SWITCH_INTERVAL_S = 0.001  # the GIL hand-over: the loop waits at most this for the receive thread
DOUBT_STEP_S = 0.02        # a move of D beyond this is a latency step, not a drift
ESTIMATE_LOG_RESOLUTION_S = 0.0005  # the estimate_log notes each move of the estimate beyond this
DOUBT_AFTER_S = 1.0        # after a move the timeline did not hold acted, what acted is unsure this long
REJOIN_WINDOW_S = 1.0      # after a hold, the path is searched this far either side of where it stood for the robot
# a controller that found its drive stopped knows nothing of where on its path the robot
# stood: the path is searched over its first REJOIN_SPAN_S (a period of the eight and circle)
REJOIN_SPAN_S = 30.0
FOUND_AWAY_FROM_START = ("ESTOP", "HELD", "FAULT", "RUNNING")
MAX_LATENCY_S = 5.0        # the largest latency the learning phase waits out (rhc.delay_s's range)
UNAUTHENTICATED_PEER_AFTER = 20  # frames without authenticators, and none with: the firmware has no key
STALE_EPOCH_HINT_AFTER = 3  # verified frames of the drive below its epoch before the one-line error
LOST_STATE_HINT = (" (with --key: a drive refuses a sender whose freshness state was lost, and says so in its "
                   "output)")
# what the controller reads of its drive's frames; the bus filter leaves OBSERVER_FEEDBACK out
ACCEPTED = frozenset({"Heartbeat", "Pose", "PoseTime", "PoseSample", "CmdTiming", "ClockEcho"})


class Phase(enum.Enum):
    """Where the loop core is in a controller's life."""

    FIRMWARE = "waiting for the drive's heartbeat"
    LEARNING = "holding still while the latency is learnt"
    GO = "holding still until SIGUSR1"
    DRIVING = "driving"
    ENDED = "ended"


class ControllerProcess:
    """The controller: its loop core (`step(now) -> next due`), its receive thread's
    listener and its measurements. `stopwatch` times the law's step and `send_clock` stamps
    each plan as it goes out (both CLOCK_MONOTONIC-like, s); the core reads no clock itself."""

    def __init__(self, config: ControllerConfig, stopwatch: Callable[[], float] = time.perf_counter,
                 send_clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.stopwatch = stopwatch
        self.send_clock = send_clock
        self.phase = Phase.FIRMWARE
        self._waiting_since: float | None = None  # the first look for the drive
        self._first_state: str | None = None      # the drive's state when first heard
        self._learning_deadline = 0.0
        self._learning_moves_from = 0  # the link's moves_sent as learning began
        self._said_ready = False
        self.driving_began: float | None = None   # the first driving period's instant: deadlines from here
        self._end_at: float | None = None
        self._k = 0                               # the period due next
        self._previous_tick: float | None = None
        self._published_k = -1                    # the period whose telemetry went out last
        self._held_since: float | None = None     # while the robot is held, the reference clock stands still
        self.reference_t = 0.0                    # the reference's instant in the last period driven
        self.bus: ReconnectingBus | None = None  # opened once the slow set-up is done (see main)
        params = load_params(config.config).replace("rhc", sample_time_s=config.ts,
                                                    delay_s=config.initial_delay + config.plan_lead)
        self.params = params
        self.trajectory = make_trajectory(config.trajectory)
        if config.offset != (0.0, 0.0):
            self.trajectory = Shifted(self.trajectory, *config.offset)
        # imported here: the solver stack is slow to import, and every command parses our flags
        from .factory import make_controller

        if config.compiled_library:
            from .compiled import CompiledRhc, StepLibrary

            library = StepLibrary(Path(config.compiled_library), params.rhc.horizon)
            self.controller = CompiledRhc(params, self.trajectory, library, config.mode)
        else:
            self.controller = make_controller(params, self.trajectory, config.mode)
        self.controller.history.reports_expected = True  # a move is confirmed by the drive's report
        self.security = open_security(config.key, config.node, "Controller", ACCEPTED, new_state=config.new_state,
                                      threshold=config.intrusion_threshold)
        security = self.security
        self.encoder = Encoder(config.node, security.authenticator if security else None, fd=config.fd)
        self.decoder = Decoder(config.node, accept=ACCEPTED, verifier=security.verifier if security else None,
                               fd=config.fd)
        self.intrusions: list[dict] = []
        self._said_stale_epoch = False
        self.found_stopped = False  # the drive was stopped (ESTOP, HELD, FAULT) before this controller drove it
        self.reference_paused_s = 0.0  # how long the reference clock stood still while the robot was held
        self.clock = ClockOffset(shared=config.clock == "shared")
        self.feedback = FeedbackListener(shared_clock=config.clock == "shared")
        self.link: CommandLink | None = None
        self.stop_event = threading.Event()
        self.go_event = threading.Event()  # with --begin-on-signal: SIGUSR1 came
        self.latency = LatencyEstimator(config.latency_window, config.latency_threshold, config.latency_change_run)
        self.delay_updates = 0
        self.delay_log: list[dict] = []  # each move of D, on CLOCK_MONOTONIC
        self.estimate_log: list[dict] = []  # each move of the latency estimate, to 0.5 ms
        self.realtime = RealtimeLoop(request_of(config.realtime, config.cpu),
                                     lambda line: print(f"rhc-hil controller: {line}", file=sys.stderr, flush=True))
        self.resyncs_handled = 0
        self.overruns = 0
        self.periods = 0
        self.stale_periods = 0
        self.retimed = 0
        self.moves_not_on_timeline = 0  # moves the drive reported acting that the timeline had superseded
        self.start_monotonic = 0.0
        self.stats = {name: Window() for name in ("latency", "lateness", "period", "pose_to_cmd", "report_delay",
                                                   "pose_age", "feedback_one_way", "act_late", "step_time",
                                                   "identify_time")}
        self.log = LogWriter(Path(config.out) / "log.csv" if config.out else None)
        from rhc_hil.telemetry.publisher import Telemetry

        self.telemetry = Telemetry(config.robot or f"robot{config.node}", "controller", config.zenoh_config,
                                   enabled=not config.no_telemetry, queryables={"config": self.active_config})
        self.telemetry_every = max(1, round(1.0 / (config.ts * config.telemetry_rate))) if config.telemetry_rate else 1
        self.health_every = max(1, round(1.0 / config.ts))  # periods: the health sample and progress, 1 Hz
        self._clock_sync_due = 0.0
        self.policy = FirmwarePolicy(config.node, config.fault_recovery)
        self.held_periods = 0       # periods with no plan sent: the firmware in ESTOP (or FAULT, held)
        self.learning_from = 0.0    # monotonic instant the first still move went out to learn the latency
        self.learnt_at = 0.0        # monotonic instant the latency estimate was learnt
        self.loop_ended: float | None = None  # monotonic instant the control loop ended
        # standing still is a plan of zero moves as long as the law's (two at least, so that
        # the drive learns the plan step from it): a jittery next plan does not trip the watchdog
        self.still_plan = [(0.0, 0.0)] * max(2, min(params.rhc.horizon, MAX_PLAN_MOVES))

    def attach(self, bus: ReconnectingBus) -> None:
        """The bus, once opened."""
        self.bus = bus
        self.link = CommandLink(bus, self.encoder, self.clock, self.send_clock, self.params.rhc.plan_moves)

    def active_config(self) -> dict:
        """The active parameters, for the rhc/<robot>/controller/config queryable."""
        from rhc_hil.params import params_as_dict

        return {"params": params_as_dict(self.params), "mode": self.controller.mode, "solver": self.config.solver,
                "delay_s": self.controller.delay, "d": self.controller.d, "gamma_s": self.controller.gamma,
                "trajectory": self.trajectory.name, "node": self.config.node,
                "offset_m": list(self.config.offset), "path_m": self.reference_path()}

    def reference_path(self, step_s: float = 0.1, beyond_s: float = 2.0) -> list[list[float]]:
        """The reference's (x, y) in the world, m, every `step_s` over the run (60 s when it
        runs until stopped) and `beyond_s` more, as far as its last plans, acting D later,
        still drive the robot: the path it is asked to follow, for viewers."""
        import numpy as np

        end_s = (self.config.duration or 60.0) + beyond_s
        reference = self.trajectory.sample(np.arange(0.0, end_s + step_s / 2, step_s))
        return [[round(float(x), 4), round(float(y), 4)] for x, y in zip(reference.x, reference.y, strict=True)]

    def rx_loop(self) -> None:
        """Hand every accepted feedback frame to the listener."""
        on_frame = self.feedback.on_frame
        housekeeping = self.security.housekeeping if self.security else None
        for frame, now in accepted_frames(self.bus, self.decoder, self.stop_event, housekeeping=housekeeping):
            on_frame(frame, now)

    def _check_peer_security(self, waited_s: float) -> None:
        """Before driving: the firmware's key setting must match ours, and no burst of
        authentication failures may have come. A mismatch is a one-line error."""
        node, rejected = self.config.node, self.decoder.rejected
        if self.security is None:
            if rejected["auth_without_key"]:
                raise BusError(f"firmware node {node} authenticates its frames, but this controller has no --key: "
                               "give both sides the same key")
            return
        verifier = self.security.verifier
        if verifier.intrusion_at is not None:
            raise BusError(f"authentication failures on the frames of firmware node {node}: it has a different "
                           "key, or an intruder is on the bus")
        for role, count in verifier.stale_epochs.items():
            if count >= STALE_EPOCH_HINT_AFTER:
                raise BusError(f"firmware node {node}: {stale_epoch_hint(role, verifier.role_epochs[role])}")
        if (waited_s > 2 * SYNC_PERIOD_S and rejected["unauthenticated"] >= UNAUTHENTICATED_PEER_AFTER
                and not verifier.verified and not verifier.unpaired_tags):
            raise BusError(f"firmware node {node} sends frames without authenticators: start it with the same --key")

    def _watch_intrusion(self, now: float) -> bool:
        """React to each intrusion on the feedback by the policy, and say once if the drive's
        frames come with old freshness; whether to stop the run."""
        if self.security is None:
            return False
        verifier = self.security.verifier
        if not self._said_stale_epoch and verifier.stale_epochs["Firmware"] >= STALE_EPOCH_HINT_AFTER:
            self._said_stale_epoch = True
            print(f"rhc-hil controller: firmware node {self.config.node}: "
                  f"{stale_epoch_hint('Firmware', verifier.role_epochs['Firmware'])}", flush=True)
        for detected in verifier.intrusions[len(self.intrusions):]:
            self.intrusions.append({"detected_monotonic_s": detected, "policy": self.config.on_intrusion,
                                    "failures": verifier.failures_total})
            if self.config.on_intrusion == "stop":
                # the drive stops at once and latches it; the operator clears it
                self.link.send("Estop", Reason=ESTOP_REASON_INTRUSION)
                print(f"rhc-hil controller: INTRUSION: a burst of authentication failures on the feedback of node "
                      f"{self.config.node}: the drive is stopped, and this run ends", flush=True)
                return True
            verifier.rearm(detected + verifier.threshold[1])
            if len(self.intrusions) == 1:
                print("rhc-hil controller: INTRUSION: a burst of authentication failures on the feedback; "
                      "--on-intrusion count: driving on the authenticated frames", flush=True)
        return False

    def _sync_clock(self, now: float) -> None:
        """With separate clocks, a ClockSync request now and then."""
        if not self.clock.shared and now >= self._clock_sync_due:
            self.link.send("ClockSync", ReqTime=wrapped_time(now))
            self._clock_sync_due = now + (CLOCK_SYNC_EVERY_S if self.clock.known else 0.2)

    def _hold_for(self, state: str | None, now: float) -> bool:
        """Carry out the safety policy for the firmware's state; whether to hold this period."""
        action = self.policy.decide(state, now)
        if action.say:
            print(f"rhc-hil controller: {action.say}", flush=True)
        if action.clear_errors:
            self.link.send("ClearErrors", Latch=self.feedback.snapshot().latch)
        return action.hold

    def _fold_reports(self, now: float) -> None:
        """Clock answers into the offset; move reports into the latency estimate and the
        timeline's actual instants; move D when the estimate drifted past the threshold. All at `now`."""
        timings, echoes = self.feedback.take_reports()
        for req_time, fw_received, fw_sent, received in echoes:
            self.clock.add_exchange(unwrap_time(req_time, received), fw_received, fw_sent, received)
        history, start = self.controller.history, self.start_monotonic
        for act_at, plan, avail, applied, received in timings:
            report = self.link.report(act_at, plan, avail, applied, received)
            if report is None:
                continue
            self.latency.add(report.latency_s)
            self.stats["latency"].add(report.latency_s)
            self.stats["report_delay"].add(report.report_delay_s)
            self.stats["act_late"].add(report.acted_at - report.planned_at)
            if history.retime(report.planned_at - start, report.acted_at - start):
                self.retimed += 1
            elif start and report.planned_at >= start - 1e-3:  # not one of the still moves before the loop
                # a move the timeline had superseded acted: the timeline is wrong around it
                self.moves_not_on_timeline += 1
                history.doubt(report.acted_at - start + DOUBT_AFTER_S)
        if not timings:
            return  # no new sample: the estimate and D stand
        new_latency = self.latency.update(self.controller.delay - self.config.plan_lead)
        if not self.learnt_at and self.latency.learnt:
            self.learnt_at = now
        measured = self.latency.measured_s
        if measured is not None and (not self.estimate_log or abs(
                measured - self.estimate_log[-1]["measured_s"]) > ESTIMATE_LOG_RESOLUTION_S):
            self.estimate_log.append({"monotonic_s": now, "measured_s": measured})
        if new_latency is not None:
            before = self.controller.delay
            self.controller.set_delay(new_latency + self.config.plan_lead)
            if start and abs(self.controller.delay - before) > DOUBT_STEP_S:
                # the latency stepped: moves sent before it reached the drive late, out of plan
                # order; until plans sent at the new D act, what acted is not known for sure
                history.doubt(now - start + self.controller.delay + DOUBT_AFTER_S)
            self.delay_updates += 1
            self.delay_log.append({"monotonic_s": now, "delay_s": self.controller.delay,
                                   "latency_s": new_latency})

    # ----- the loop core: step(now) -> when it is next due ---------------------------------
    def step(self, now: float) -> float | None:
        """One call of the loop core at `now` (CLOCK_MONOTONIC, s): what the phase asks for
        at that instant (waiting for the drive, learning the latency, waiting for the go,
        driving one period); returns the instant it is next due, or None once the loop has
        ended. No sleep and no clock: the process waits and calls (see `serve`)."""
        if self.phase is Phase.FIRMWARE:
            return self._await_firmware(now)
        if self.phase is Phase.LEARNING:
            return self._learn(now)
        if self.phase is Phase.GO:
            return self._await_go(now)
        if self.phase is Phase.DRIVING:
            return self._drive(now)
        return None

    def _await_firmware(self, now: float) -> float:
        """Until a heartbeat shows the firmware ready (and the clock offset is known). While it
        is in ESTOP (or a held FAULT) this waits for as long as it takes. A drive first seen
        stopped or driven (ESTOP, HELD, FAULT, RUNNING) has its robot somewhere on the path,
        not at its start: it rejoins the path where it passes nearest."""
        if self._waiting_since is None:
            self._waiting_since = now
        waited = now - self._waiting_since
        if waited >= self.config.heartbeat_timeout and not self.policy.waiting_for_operator:
            node, timeout = self.config.node, self.config.heartbeat_timeout
            if self._first_state is not None and self.clock.known:
                raise BusError(f"firmware node {node} stayed {self.feedback.snapshot().state} for {timeout:.0f} s, "
                               f"not READY: it took no ClearErrors of ours{LOST_STATE_HINT if self.security else ''}")
            what = "heartbeat" if self.clock.known else "heartbeat and clock answer"
            raise BusError(f"no {what} from firmware node {node} within {timeout:.0f} s: is `rhc-hil firmware` "
                           "running on this bus?")
        self._check_peer_security(waited)
        self._sync_clock(now)
        self._fold_reports(now)
        state = self.feedback.snapshot().state
        if self._first_state is None and state is not None:
            self._first_state = state
            self.found_stopped = state in FOUND_AWAY_FROM_START
        if not self._hold_for(state, now) and state in ("READY", "RUNNING") and self.clock.known:
            self.phase = Phase.LEARNING
            return now
        return now + FIRMWARE_POLL_S

    def _learn(self, now: float) -> float:
        """Hold the robot still until the latency is learnt: a still plan every Ts, to act at
        once; each one the drive reports is a latency sample. Until then nothing is known of
        when a move would act, so nothing is driven, and the reference has not started."""
        patience = self.config.heartbeat_timeout + 2 * MAX_LATENCY_S
        if not self.learning_from:
            self.learning_from, self._learning_deadline = now, now + patience
            self._learning_moves_from = self.link.moves_sent
        if not self.latency.samples and self.link.moves_sent - self._learning_moves_from > SENT_KEPT:
            # a report is matched to its move by what the link remembers: none can be now
            raise BusError(f"no move report from firmware node {self.config.node} came back within the "
                           f"{SENT_KEPT} moves the controller remembers ({now - self.learning_from:.1f} s at "
                           f"Ts = {self.config.ts:g} s): the latency is longer; lower rhc.plan_moves or raise --ts")
        if self.latency.learnt:
            if not self.config.progress:
                learnt_after = self.learnt_at - self.learning_from
                print(f"rhc-hil controller: latency learnt: {self.latency.measured_s * 1e3:.1f} ms "
                      f"(spread {self.latency.spread_s * 1e3:.1f} ms) after {learnt_after:.2f} s", flush=True)
            freeze_start_up_heap()  # no full collection walks the start-up's objects inside a period
            self.phase = Phase.GO if self.config.begin_on_signal else Phase.DRIVING
            return now
        if now > self._learning_deadline:
            raise BusError(f"no move reports from firmware node {self.config.node} within {patience:.0f} s: its "
                           f"actuation latency cannot be measured{LOST_STATE_HINT if self.security else ''}")
        if self._hold_still(now) and self.policy.waiting_for_operator:
            self._learning_deadline = now + patience  # ESTOP, HELD, a held FAULT: the wait starts again after it
        return now + self.config.ts

    def _await_go(self, now: float) -> float:
        """With --begin-on-signal: say "ready", then hold the robot still until SIGUSR1, so that
        the robots of a fleet start their references together, each process's start-up over."""
        if not self._said_ready:
            self._said_ready = True
            print(json.dumps({"ready": True}) if self.config.progress else
                  "rhc-hil controller: ready: holding still until SIGUSR1", flush=True)
        if self.go_event.is_set():
            self.phase = Phase.DRIVING
            return now
        self._hold_still(now)
        return now + self.config.ts

    def _hold_still(self, now: float) -> bool:
        """One period of holding the robot still: the clock and the reports taken in, the
        safety policy carried out, and a still plan to act at once (each one the drive reports
        is a latency sample) unless the policy holds. Returns whether it held."""
        self._sync_clock(now)
        self._fold_reports(now)
        held = self._hold_for(self.feedback.snapshot().state, now)
        if not held:
            self.link.send_plan(now, self.still_plan, self.config.ts)
        return held

    def _begin_driving(self, now: float) -> None:
        """The reference starts (t = 0) when the first move can act, D after the first
        period: until then it stands at its start, and the robot is not asked to be where it
        cannot be. Deadlines from here: now + k Ts."""
        self.driving_began = now
        self.start_monotonic = now + self.controller.delay
        self._end_at = self.start_monotonic + self.config.duration if self.config.duration else None
        if self.config.progress:
            print(json.dumps({"started_monotonic_s": self.start_monotonic,
                              "latency_measured_s": self.latency.measured_s,
                              "latency_learnt_after_s": self.learnt_at - self.learning_from}), flush=True)
        if self.found_stopped:
            self._held_since = now  # a drive found stopped: its robot rejoins the path from wherever it stands

    def _drive(self, now: float) -> float | None:
        """One period of the control loop, due at driving_began + k Ts. Called a whole period
        or more after its deadline, the deadlines passed are skipped (each an overrun) and the
        latest runs now."""
        if self.driving_began is None:
            self._begin_driving(now)
        ts = self.config.ts
        k = self._k
        behind = math.floor((now - self.driving_began) / ts + 1e-9) - k
        if behind > 0:
            self.overruns += behind
            k = self._k = k + behind
        deadline = self.driving_began + k * ts
        if self._end_at is not None and deadline > self._end_at + 1e-9:
            return self._end(now)
        if self._period(now, deadline):
            return self._end(now)
        self.periods += 1
        self._k = k + 1
        return self.driving_began + self._k * ts

    def _period(self, tick: float, deadline: float) -> bool:
        """Period k at `tick`: feedback, hold or rejoin, the law, the plan out, the log and
        the telemetry. Whether the run ends here (an intrusion, by the policy)."""
        ts, k = self.config.ts, self._k
        controller, link, clock, robot = self.controller, self.link, self.clock, self.params.robot
        start = self.start_monotonic
        lateness = tick - deadline
        self.stats["lateness"].add(lateness)
        previous_tick, self._previous_tick = self._previous_tick, tick
        if previous_tick is not None:
            self.stats["period"].add(tick - previous_tick)
        period = ts if previous_tick is None else tick - previous_tick
        self._sync_clock(tick)
        self._fold_reports(tick)
        fb = self.feedback.snapshot()
        if fb.resyncs != self.resyncs_handled:  # the firmware dropped its plan: forget it too
            self.resyncs_handled = fb.resyncs
            controller.reset()
            link.forget()
        if self._watch_intrusion(tick):
            return True
        if self._hold_for(fb.state, tick):
            held_since = self._held_since = tick if self._held_since is None else self._held_since
            self.held_periods += 1
            controller.reset()
            self.log.write({"t": held_since - start, "stale": 1, "lateness_s": lateness})
            return False
        stale = fb.pose is None or tick - fb.pose_received > self.config.stale_periods * ts
        if self._held_since is not None:
            stood = self._held_since - start
            rejoin = stood if stale else self._rejoin_time(stood, fb.pose, anywhere=self.found_stopped)
            self.found_stopped = False
            self.reference_paused_s += (tick - self._held_since) - (rejoin - stood)
            start = self.start_monotonic = tick - rejoin
            self._held_since = None
        t = self.reference_t = tick - start
        result = None
        if stale:
            self.stale_periods += 1
            controller.reset()
            # a stop, timed as every plan is (from now + D): plans' instants grow with their numbers
            plan, first_at = self.still_plan, tick + controller.delay
            row = {"t": t, "stale": 1, "lateness_s": lateness}
        else:
            sampled = unwrap_time(clock.from_firmware(fb.pose_sampled), fb.pose_received)
            pose_age = tick - sampled
            self.stats["pose_age"].add(pose_age)
            self.stats["feedback_one_way"].add(fb.pose_received - sampled)
            result = timed_step(controller, t, fb.pose, pose_age, self.stopwatch)
            controller.record_later_moves(t, result)
            self.stats["step_time"].add(result.step_time_s)
            plan, first_at = result.plan(), start + t + controller.delay
            ref = result.ref_pose  # ref_pose and error are at the instant the pose was measured
            row = {"t": t, "stale": 0, "x": fb.pose[0], "y": fb.pose[1], "theta": fb.pose[2],
                   "x_ref": ref[0], "y_ref": ref[1], "theta_ref": ref[2], "pose_age_s": pose_age,
                   "lateness_s": lateness, "e1": result.error[0], "e2": result.error[1],
                   "e3": result.error[2], "qp_iterations": result.iterations,
                   "solve_time_us": result.solve_time_s * 1e6, "step_time_us": result.step_time_s * 1e6,
                   "fallback": result.fallback,
                   "hidden_delay_s": controller.hidden_delay.delta_s if controller.hidden_delay else ""}
        wheels = [wheel_speeds(v, w, robot.track_width_m, robot.wheel_radius_m) for v, w in plan]
        link.send_plan(first_at, wheels, ts)
        if not stale:
            self.stats["pose_to_cmd"].add(link.last_sent_at - fb.pose_received)
            scoring = self.stopwatch()
            controller.identify()  # the hidden-delay estimate, now that the plan is out
            self.stats["identify_time"].add(self.stopwatch() - scoring)
        v, w = plan[0]
        row.update({"v": v, "w": w, "wheel_left": wheels[0][0], "wheel_right": wheels[0][1],
                    "plan_moves": len(plan), "delay_s": controller.delay,
                    "torque_left": 0.0, "torque_right": 0.0})
        self.log.write(row)
        published_k, self._published_k = self._published_k, k
        if came_due(published_k, k, self.telemetry_every):
            self._publish_state(row, stale, result, tick, period)
        if came_due(published_k, k, self.health_every):
            self._publish_health(tick)
            if self.config.progress:
                print(json.dumps({"t": round(t, 2), "delay_s": round(controller.delay, 4)}), flush=True)
        return False

    def _end(self, now: float) -> None:
        """The loop is over: leave the wheels still, with a still plan timed as every plan is."""
        self.loop_ended = now
        self.phase = Phase.ENDED
        for _ in range(2):
            self.link.send_plan(now + self.controller.delay, self.still_plan, self.config.ts)

    def _publish_health(self, tick: float) -> None:
        self.telemetry.publish("health", {
            "t": tick, "offset_m": list(self.config.offset), "authenticated": self.security is not None,
            "frames_rejected": dict(self.decoder.rejected),
            "refusals_by_cause": refusals_by_cause(self.decoder.rejected), "intrusion": bool(self.intrusions),
            "intrusions": len(self.intrusions),
            "evictions": self.security.verifier.evictions if self.security else 0,
            "frames_seen": self.decoder.seen, "frames_other_node": self.decoder.other_node,
            "frames_received": dict(self.decoder.received), "frames_sent": dict(self.encoder.sent),
            "solver_failures": self.controller.solver_failures, "overruns": self.overruns,
            "stale_periods": self.stale_periods})

    def _rejoin_time(self, stood: float, pose: tuple[float, float, float], anywhere: bool = False) -> float:
        """The reference's instant now, as a hold ends that began at its instant `stood`, the
        robot at the fresh `pose`: it rejoins its path from where it stopped, without a sprint to
        catch up. The reference is where the path passes nearest the robot when the first move
        acts (D from now), so neither the braking nor the lag of noticing the stop is made up at
        speed. A controller that found its drive stopped (`anywhere`) searches the path's first
        REJOIN_SPAN_S, not around `stood`. (With no fresh pose the reference goes on from
        `stood`.)"""
        x, y, _ = pose
        around, window = (REJOIN_SPAN_S / 2, REJOIN_SPAN_S / 2) if anywhere else (stood, REJOIN_WINDOW_S)
        return self.trajectory.nearest_time(x, y, around, window) - self.controller.delay

    def _publish_state(self, row: dict, stale: bool, result, tick: float, period: float) -> None:
        """Queue one controller/state sample: raw values only; the worker builds the payload."""
        c = self.controller
        measured = None if result is None else (
            row["x_ref"], row["y_ref"], row["theta_ref"], row["x"], row["y"], row["theta"], result.error,
            result.status, result.iterations, result.solve_time_s, result.step_time_s)
        self.telemetry.publish("state", controller_state_payload, tick, stale, self.overruns, period, row["v"],
                               row["w"], row["wheel_left"], row["wheel_right"], c.delay, c.d, c.gamma, measured,
                               row["lateness_s"], self.latency.measured_s)

    def summary(self) -> dict:
        """Latency, timing and frame counts, for the run summary."""
        st = self.stats

        def us(name: str, q: float) -> float | None:
            value = st[name].percentile(q)
            return None if value is None else value * 1e6

        period_jitter = [abs(p - self.config.ts) for p in st["period"].values()]
        one_way = list(self.feedback.heartbeat_one_way)
        return {
            "mode": self.controller.mode, "solver": self.config.solver, "trajectory": self.trajectory.name,
            "sample_time_s": self.config.ts,
            "node": self.config.node, "offset_m": list(self.config.offset), "robot": self.telemetry.robot,
            "start_monotonic_s": self.start_monotonic, "loop_ended_monotonic_s": self.loop_ended,
            "clock": self.config.clock,
            "delay_s": self.controller.delay, "latency_measured_s": self.latency.measured_s,
            "latency_spread_s": self.latency.spread_s,
            "latency_learnt_after_s": self.learnt_at - self.learning_from if self.learnt_at else None,
            "plan_lead_s": self.config.plan_lead, "horizon": self.params.rhc.horizon,
            "latency_s_p50": st["latency"].percentile(50), "latency_s_p99": st["latency"].percentile(99),
            "latency_samples": st["latency"].count, "delay_updates": self.delay_updates,
            "periods": self.periods, "overruns": self.overruns, "stale_periods": self.stale_periods,
            "lateness_s_p50": st["lateness"].percentile(50), "lateness_s_p99": st["lateness"].percentile(99),
            "period_jitter_us_p50": statistics.median(period_jitter) * 1e6 if period_jitter else None,
            "period_jitter_us_p99": float(sorted(period_jitter)[int(0.99 * (len(period_jitter) - 1))]) * 1e6
            if period_jitter else None,
            "step_time_us_p50": us("step_time", 50), "step_time_us_p99": us("step_time", 99),
            "identify_time_us_p50": us("identify_time", 50), "identify_time_us_p99": us("identify_time", 99),
            "pose_age_s_p50": st["pose_age"].percentile(50), "pose_age_s_p99": st["pose_age"].percentile(99),
            "pose_to_command_us_p50": us("pose_to_cmd", 50), "pose_to_command_us_p99": us("pose_to_cmd", 99),
            "report_delay_us_p50": us("report_delay", 50), "report_delay_us_p99": us("report_delay", 99),
            "acted_late_us_p50": us("act_late", 50), "acted_late_us_p99": us("act_late", 99),
            "moves_retimed": self.retimed, "moves_not_on_timeline": self.moves_not_on_timeline,
            "unmatched_reports": self.link.unmatched_reports if self.link else 0,
            "unpaired_poses": self.feedback.unpaired_poses,
            "send_failures": self.link.send_failures if self.link else 0,
            "firmware_rejected_reported": self.feedback.firmware_rejected,
            "solver_failures": self.controller.solver_failures, "capped_solves": self.controller.capped_solves,
            "capped_last_t_s": self.controller.capped_last_t_s,
            **self.controller.hidden_delay_summary(),
            "frames_sent": dict(self.encoder.sent), "frames_received": dict(self.decoder.received),
            "frames_rejected": dict(self.decoder.rejected), "frames_refused": dict(self.encoder.refused),
            "refusals_by_cause": refusals_by_cause(self.decoder.rejected),
            "authentication": self.security.summary() if self.security else None,
            "intrusion": self.intrusions[0] if self.intrusions else None, "intrusions": self.intrusions,
            "reference_paused_s": self.reference_paused_s,
            "frames_lost": self.decoder.lost, "frames_late": self.decoder.late,
            "frames_seen": self.decoder.seen, "frames_other_node": self.decoder.other_node,
            "feedback_latency_s": st["feedback_one_way"].percentile(50),
            "heartbeat_one_way_s": statistics.median(one_way) if one_way else None,
            "clock_offset_s": self.clock.offset_s, "clock_round_trip_s": self.clock.round_trip_s,
            "delay_log": self.delay_log, "estimate_log": self.estimate_log,
            "realtime": self.realtime.summary(), "firmware_plan_drops": self.resyncs_handled,
            "fault_recovery": self.config.fault_recovery, "fault_clears": self.policy.fault_clears,
            "held_periods": self.held_periods,
            "bus_outages": self.bus.outages if self.bus else 0,
            "frames_dropped_by_kernel": getattr(self.bus, "kernel_drops", None),
            "read_lag_s_max": self.decoder.read_lag_max_s,
            "bus_reconnects": self.bus.reconnects if self.bus else 0, "telemetry_published": self.telemetry.published,
            "telemetry_dropped": self.telemetry.dropped,
        }


def serve(proc: ControllerProcess) -> None:
    """The shell around the loop core: wait until it is due, call it with the time. The
    loop thread enters real time as driving begins (locking the memory takes tens of ms, so
    before the first deadline); a driving period that ended past the next deadline counts
    towards the runaway guard."""
    due = time.monotonic()
    while due is not None and not proc.stop_event.is_set():
        pause = due - time.monotonic()
        if pause > 0 and proc.phase is Phase.GO:
            proc.go_event.wait(pause)  # SIGUSR1 starts it at once, with the fleet's other robots
        elif pause > 0:
            time.sleep(pause)
        driving = proc.phase is Phase.DRIVING
        if driving and proc.driving_began is None:
            proc.realtime.enter()  # the receiver and the telemetry run already, at normal priority
        called = time.monotonic()
        due = proc.step(called)
        if not driving or due is None:
            continue
        spin_after = proc.config.spin_after
        if spin_after and proc.reference_t >= spin_after:
            while time.monotonic() < called + 1.2 * proc.config.ts:  # a test's runaway: every period overruns
                pass
        ended = time.monotonic()
        proc.realtime.note(ended, ended > due)


def main(config: ControllerConfig) -> int:
    """Run the controller until its duration, SIGTERM or SIGINT. The command line checked
    every value before this starts."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    if not named_bus_can_be_there(config, "controller"):  # before anything starts: no Zenoh session to end
        return 2
    # Set up first, then open the bus: frames arriving at an open socket that nobody reads
    # pile up until the kernel drops the newest, and the first poses read would be stale.
    # (The solver set-up takes 1 s here, and 20 s under emulation.)
    proc = ControllerProcess(config)
    bus = open_bus_or_report(config, "controller", can_filters=node_filters(config.node, leave_out=OBSERVER_FEEDBACK),
                              fd=config.fd)
    if bus is None:
        proc.telemetry.close()
        proc.log.close()
        return 2
    proc.attach(bus)
    if proc.security is None:
        # on stderr: with --progress, stdout carries JSON lines only
        print("rhc-hil controller: unauthenticated (no --key): E2E only, any node on the bus can drive the robot",
              file=sys.stderr, flush=True)
    rx = start_receiver(proc.stop_event, proc.rx_loop)
    if config.begin_on_signal:
        signal.signal(signal.SIGUSR1, lambda *_: proc.go_event.set())
    code = 0
    try:
        serve(proc)
        if proc.intrusions and proc.config.on_intrusion == "stop":
            code = 1
    except BusError as exc:
        print(f"rhc-hil controller: error: {exc}", flush=True)
        code = 2
    finally:
        proc.stop_event.set()
        proc.telemetry.close()
        rx.join(timeout=1.0)
        proc.bus.shutdown()
        proc.log.close()
        if proc.security is not None:
            proc.security.housekeeping(time.monotonic(), final=True)
        if config.out:
            out = Path(config.out)
            out.mkdir(parents=True, exist_ok=True)
            (out / "controller.json").write_text(json.dumps(proc.summary(), indent=2) + "\n")
    return code
