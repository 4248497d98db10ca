"""Planted regressions: each mutant is one deliberate defect, applied to a scratch copy of
the repository, and judged by the whole lane of the suite it belongs to.

    python -m bench.mutants [--only NAME,...] [--list] [--timeout S] [--named-only] [--results FILE]

The lanes are the suite's two: the unit lane (`-m "not slow"`, run in parallel as the README
runs it) and the HIL lane (`-m slow`, serial). A mutant belongs to the lanes of the tests it
names; those run first, as a hint, and the rest of the lane after them, up to the first
failure. Verdicts:
- caught: a test of the lane failed;
- broken: the lane did not pass, but no test failed (a timeout, a collection or import error,
  a fixture error): the defect stopped the suite, and says nothing of what the tests guard;
- survived: the lane passed;
- stale: the mutant's text no longer matches the code (this script's error: update the mutant).
Prints the table and writes bench/results/mutants.json with the commit and the date; exits 1
if any mutant survived, was broken or stale.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from rich.console import Console
from rich.table import Table

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).with_name("results") / "mutants.json"
# the folders the wheel installs under rhc_hil (pyproject's package-dir)
PACKAGE_DIRS = {"controller": "controller", "firmware_sim": "firmware_sim", "bus": "bus"}


RESUME_TEST = ("tests/test_safety.py::"
               "test_after_an_authenticated_estop_and_reset_a_resume_rejoins_the_path_within_the_limits")
CAP_TEST = ("tests/test_remote_hub.py::"
            "test_a_client_that_does_not_read_is_capped_and_counted_and_costs_the_others_nothing")
C_RESUME_TEST = "tests/test_codegen.py::test_after_an_estop_and_reset_a_resume_rejoins_the_c_controller_to_its_path"
OFF_GRID_TEST = "tests/test_codegen.py::test_poses_off_the_moves_grid_give_the_same_commands_in_c"
MIRROR_TEST = "tests/test_codegen.py::test_the_mirrored_history_keeps_its_c_copy_move_for_move"
RESETS = "tests/test_resets.py"  # one rig through every episode of stops and resets (about 2 minutes)
DEFAULTS_TEST = "tests/test_documented_defaults.py"
HIL_TEST = "tests/test_hil.py::test_hil_run_tracks_and_measures_latency"
INJECTION_TEST = "tests/test_injection.py::test_estimate_and_tracking_under_injected_delay"
STOP_TEST = "tests/test_hil.py::test_wheels_stop_on_a_dead_controller_or_an_estop"
EVICT_TEST = "tests/test_attacks.py::test_a_move_pushed_out_of_its_pairing_is_counted_and_on_fd_none_can_be"


@dataclass(frozen=True)
class Mutant:
    """One defect: in `path`, `old` (exactly once) becomes `new`; `tests` should catch it (they
    run first, and name the lanes that judge it)."""

    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]


# The plan buffer as it was before plans were numbered: a move supersedes every move timed at
# or after its own instant, and the plan's end is set by the move that arrived last.
LANDED_SCHEDULE_ADD = '''    def add(self, move: Move) -> bool:
        """Splice `move` in: it supersedes every move timed at or after its instant."""
        plans = self._plans
        if not plans:
            plans.append(_Plan(move.plan))
        plan = plans[-1]
        moves = plan.moves
        while moves and moves[-1].act_at >= move.act_at:
            moves.pop()
        moves.append(move)
        plan.first_at = min(plan.first_at, move.act_at)
        if self._last_act_at is not None and 0.0 < move.act_at - self._last_act_at <= MAX_STEP_S:
            self.step_s = move.act_at - self._last_act_at
        self._last_act_at = move.act_at
        plan.known = [(move.act_at, 0, max(move.act_at, move.available))]
        return True

    def _unused_add(self, move: Move) -> bool:'''

MUTANTS = (
    Mutant("codegen tunes for x86-64-v3 without checking the CPU has AVX2", "rhc_hil/codegen.py",
           '    return X86_64_V3_FLAGS if X86_64_V3_FEATURES <= set(cpu_flags.split()) else ""',
           '    return X86_64_V3_FLAGS if "avx" in cpu_flags.split() else ""',
           ("tests/test_codegen.py",)),
    Mutant("codegen keeps x86-64-v3 where the compiler refuses it", "rhc_hil/codegen.py",
           '    return flags if taken.returncode == 0 else ""', "    return flags",
           ("tests/test_codegen.py",)),
    Mutant("a build's name leaves out its target flags", "rhc_hil/codegen.py",
           '{**frozen_part(params), "target_flags": flags}', "frozen_part(params)",
           ("tests/test_codegen.py",)),
    Mutant("the C tree drops its target flags", "controller/c/CMakeLists.txt",
           "add_compile_options(${TARGET_FLAGS})", "",
           ("tests/test_codegen.py",)),
    Mutant("OSQP set up with its own default scaling and termination test", "controller/qp.py",
           '                "scaling": self.settings.scaling, "check_termination": self.settings.check_termination}',
           "                }",
           ("tests/test_qp.py",)),
    Mutant("a build's name forgets OSQP's settings but the tolerance", "rhc_hil/codegen.py",
           '            "track_width_m": params.robot.track_width_m, **dataclasses.asdict(params.osqp)}',
           '            "track_width_m": params.robot.track_width_m, "eps_abs": params.osqp.eps_abs}',
           ("tests/test_codegen.py",)),
    Mutant("a solve at its iteration budget counts as failed", "controller/qp.py",
           '        self._usable = (SOLVED, *AT_MAX_ITER) if settings.on_max_iter == "iterate" else (SOLVED,)',
           "        self._usable = (SOLVED,)",
           ("tests/test_qp.py",)),
    Mutant("C step ignores its iteration-budget setting", "controller/c/rhc_step.c",
           "               (RHC_USE_CAPPED_ITERATE && (status_val",
           "               (0 && RHC_USE_CAPPED_ITERATE && (status_val",
           ("tests/test_codegen.py",)),
    Mutant("reference sampled in floats loses the reversed heading", "controller/trajectory.py",
           "        flip, sign = (math.pi, -1.0) if self.reverse else (0.0, 1.0)",
           "        flip, sign = (0.0, -1.0) if self.reverse else (0.0, 1.0)",
           ("tests/test_trajectory.py",)),
    Mutant("model in floats with Phi's sine flipped", "controller/error_model.py",
           "        rows += (cos_x, sin_x, v_ts * (x * f2), -sin_x, cos_x, v_ts * f1,",
           "        rows += (cos_x, -sin_x, v_ts * (x * f2), -sin_x, cos_x, v_ts * f1,",
           ("tests/test_error_model.py",)),
    Mutant("a command that is not finite is replaced but not counted as guarded", "controller/limits.py",
           "    first_changed = bool(not first_finite or abs(out_v - first_v)",
           "    first_changed = bool(abs(out_v - first_v)",
           ("tests/test_limits.py",)),
    Mutant("the first equality rows' bounds lose Phi_0's sine", "controller/qp.py",
           "(c * e1 + s * e2 + p02 * e3, ms * e1 + c1 * e2 + p12 * e3, e3)",
           "(c * e1 + p02 * e3, ms * e1 + c1 * e2 + p12 * e3, e3)", ("tests/test_qp.py",)),
    Mutant("the previous command enters the acceleration rows with the wrong sign", "controller/qp.py",
           "                combination[r + 4][prev_at] = -1.0", "                combination[r + 4][prev_at] = 1.0",
           ("tests/test_codegen.py", "tests/test_qp.py")),
    Mutant("C step leaves its later moves unguarded", "controller/c/rhc_step.c",
           "    guard_command(&later_v, &later_w, out->plan[i - 1][0], out->plan[i - 1][1]);\n", "",
           ("tests/test_codegen.py",)),
    Mutant("C step skips the last plan on a failed solve", "controller/c/rhc_step.c",
           "  } else if (plan_known && plan_next < RHC_NU) {", "  } else if (0) {",
           ("tests/test_codegen.py",)),
    Mutant("C step without the robustness filter", "controller/c/rhc_step.c",
           "  if (tau == 0.0) {\n", "  if (1) {\n",
           ("tests/test_codegen.py",)),
    Mutant("C controller's E2E CRC takes the id's bytes swapped", "controller/c/rhc_protocol.c",
           "  uint8_t crc = crc8_update(0x00, (uint8_t)(id & 0xFF));\n  crc = crc8_update(crc, (uint8_t)(id >> 8));",
           "  uint8_t crc = crc8_update(0x00, (uint8_t)(id >> 8));\n  crc = crc8_update(crc, (uint8_t)(id & 0xFF));",
           ("tests/test_codegen.py",)),
    Mutant("C controller times the latency to the move's act instead of its arrival", "controller/c/rhc_controller.c",
           "    const double sample = rhc_clock_difference(avail, s->sent_s);",
           "    const double sample = rhc_clock_difference(apply, s->sent_s) + 0.0 * avail;",
           ("tests/test_codegen.py",)),
    Mutant("the compiled step's C timeline forgets the moves kept for the estimate", "controller/c/timeline_step.c",
           "    timeline_forget_before(tl, reach_from - tl->retain_s);", "    timeline_forget_before(tl, reach_from);",
           (OFF_GRID_TEST,)),
    Mutant("the firmware's health samples never carry its intrusion", "firmware_sim/process.py",
           '"intrusion": bool(self.intrusions), "intrusions"', '"intrusion": False, "intrusions"',
           ("tests/test_attacks.py::test_the_monitor_shows_the_rogue_s_refused_frames_as_an_intrusion_at_the_firmware",)),
    Mutant("a doubt reaches the Python timeline only", "controller/compiled.py",
           "        self._timeline.known_from_s = self.known_from\n", "", (MIRROR_TEST,)),
    Mutant("a report retimes the Python timeline only", "controller/compiled.py",
           "        self._lib.timeline_retime(self._timeline, planned, actual)\n", "", (MIRROR_TEST,)),
    Mutant("the C timeline takes a plan's last move off", "controller/compiled.py",
           "plan, len(later_moves) + 1)", "plan, len(later_moves))", (MIRROR_TEST, OFF_GRID_TEST)),
    Mutant("the C timeline's instants are fused multiply-adds", "controller/c/CMakeLists.txt",
           'set_source_files_properties(timeline.c PROPERTIES COMPILE_OPTIONS "-ffp-contract=off")', "",
           (OFF_GRID_TEST,)),
    Mutant("the estimate's replay lets a retimed move overlap the one before it", "controller/predictor.py",
           "        np.maximum.accumulate(knots, out=knots)\n", "",
           ("tests/test_robust.py::test_the_vectorised_replay_is_the_sequential_one_on_a_dense_timeline_with_retimed_moves",)),
    Mutant("the estimate's replay turns the motion the wrong way onto the pose", "controller/predictor.py",
           "        rotate = pose[2] - theta_a", "        rotate = theta_a - pose[2]",
           ("tests/test_robust.py::test_integration_helpers_agree",)),
    Mutant("a sliver before a move the stalled drive applied late acts until then", "controller/predictor.py",
           "if dropped[3] or (dropped[4] < planned - SLIVER_S and dropped[4] < actual - DROPPED_WITHIN_S):",
           "if dropped[3] or dropped[4] < actual - DROPPED_WITHIN_S:",
           ("tests/test_predictor.py::test_a_sliver_before_a_move_a_stalled_drive_applied_late_acts_for_no_time",)),
    Mutant("a move the drive dropped acts in the replay from its planned instant", "controller/predictor.py",
           "            dropped[0] = max(dropped[0], actual)", "            dropped[0] = dropped[0]",
           ("tests/test_predictor.py::test_the_timeline_replays_what_the_drive_applied_when_plans_overlap_on_its_ticks",)),
    Mutant("a move dropped after a late period is taken for a lost report", "controller/predictor.py",
           "DROPPED_WITHIN_S = 5e-3", "DROPPED_WITHIN_S = 0.0",
           ("tests/test_predictor.py::test_the_timeline_replays_what_the_drive_applied_when_plans_overlap_on_its_ticks",)),
    Mutant("a move the drive dropped waits for a report it never gets", "controller/predictor.py",
           " & ~dropped", "",
           ("tests/test_predictor.py::test_the_timeline_replays_what_the_drive_applied_when_plans_overlap_on_its_ticks",)),
    Mutant("a resume goes on from where the reference stood when the hold began", "controller/process.py",
           "        return self.trajectory.nearest_time(x, y, around, window) - self.controller.delay",
           "        return stood",
           (RESUME_TEST,)),
    Mutant("a resume rejoins the path now and not when its first move acts", "controller/process.py",
           "nearest_time(x, y, around, window) - self.controller.delay", "nearest_time(x, y, around, window)",
           (RESUME_TEST,)),
    Mutant("the search for where to rejoin the path finds the farthest point", "controller/trajectory.py",
           "np.argmin(np.hypot(px - x, py - y))", "np.argmax(np.hypot(px - x, py - y))",
           ("tests/test_trajectory.py",)),
    Mutant("the C controller's search for where to rejoin the path stops at its first point", "controller/c/rhc_step.c",
           "    if (distance < shortest) {", "    if (distance < shortest && i == 0) {",
           ("tests/test_codegen.py::test_the_c_step_finds_where_a_held_robot_rejoins_its_path_as_python_does",)),
    Mutant("the C controller's reference clock runs on while the robot is held", "controller/c/rhc_controller.c",
           "        start_s = tick - rejoin;", "        (void)rejoin;",
           (C_RESUME_TEST,)),
    Mutant("the C controller resumes its reference where it stood and not where the robot is",
           "controller/c/rhc_controller.c",
           "rhc_nearest_time(pose[0], pose[1], around, window) - delay_s", "stood + 0.0 * (around + window)",
           (C_RESUME_TEST,)),
    Mutant("the C timeline takes a move the drive dropped 5 ms before as acting", "controller/c/timeline.c",
           "#define DROPPED_WITHIN_S 5e-3", "#define DROPPED_WITHIN_S 1e-3",
           ("tests/test_codegen.py::test_the_c_timeline_takes_a_dropped_move_as_acting_for_no_time",)),
    Mutant("the C timeline drops reported moves too", "controller/c/timeline.c",
           "j >= 0 && !tl->reported[j]", "j >= 0",
           ("tests/test_codegen.py::test_the_c_timeline_keeps_the_moves_that_python_keeps",)),
    Mutant("the hidden-delay estimate scores every pose at 100 Hz", "controller/delay_id.py",
           "SCORE_INTERVAL_S = 0.05", "SCORE_INTERVAL_S = 0.01",
           ("tests/test_robust.py::test_at_100_hz_the_estimate_scores_a_pose_every_50_ms_and_still_finds_the_hidden_delay",)),
    Mutant("the guard passes a move within the speed limits past one acceleration limit", "controller/limits.py",
           "        if -dv_max <= dv <= dv_max and -dw_max <= dw <= dw_max:",
           "        if -dv_max <= dv <= dv_max or -dw_max <= dw <= dw_max:",
           ("tests/test_limits.py",)),
    Mutant("robust filter off", "controller/predictor.py",
           "        if self.tau_s == 0.0:\n            return tuple(pose)",
           "        if True:\n            return tuple(pose)",
           ("tests/test_robust.py",)),
    Mutant("firmware ignores --delay", "firmware_sim/driver.py",
           "        self.delay_s = config.delay_s\n", "        self.delay_s = 0.0\n",
           ("tests/test_driver.py",)),
    Mutant("brake twice as slow", "firmware_sim/dynamics.py",
           "    torque_max: float = 0.5     # N m per wheel", "    torque_max: float = 0.25    # N m per wheel",
           ("tests/test_dynamics.py",)),
    Mutant("decoder refuses every frame", "bus/protocol.py",
           "        if not e2e_p01_check(data, arbitration_id):",
           "        if True or not e2e_p01_check(data, arbitration_id):",
           ("tests/test_protocol.py",)),
    Mutant("decoder skips the CRC", "bus/protocol.py",
           "        if not e2e_p01_check(data, arbitration_id):",
           "        if False and not e2e_p01_check(data, arbitration_id):",
           ("tests/test_protocol.py", "tests/test_fuzz_decoder.py")),
    Mutant("a float option takes NaN", "rhc_hil/argtypes.py",
           "    if not math.isfinite(value) or value < low", "    if value < low",
           ("tests/test_cli_fuzz.py",)),
    Mutant("D learnt 20 % high", "controller/latency.py",
           "        self.measured_s = robust_latency(self.samples, self.threshold_s, self.change_run)",
           "        self.measured_s = 1.2 * robust_latency(self.samples, self.threshold_s, self.change_run)",
           ("tests/test_latency_estimate.py",)),
    Mutant("the plan buffer before numbered plans", "firmware_sim/schedule.py",
           "    def add(self, move: Move) -> bool:", LANDED_SCHEDULE_ADD,
           ("tests/test_plan_buffer.py",)),
    Mutant("late plan moves refused again", "bus/protocol.py",
           "LATE_WINDOW = 8 ", "LATE_WINDOW = 0 ",
           ("tests/test_protocol.py",)),
    Mutant("the watchdog never trips", "firmware_sim/driver.py",
           "        if now - plan_end > self.config.watchdog_s:", "        if False:",
           ("tests/test_driver.py",)),
    Mutant("ClearErrors resets an e-stop", "firmware_sim/driver.py",
           '_reset_taken("ClearErrors", latch, ("FAULT",))', '_reset_taken("ClearErrors", latch, ("FAULT", "ESTOP"))',
           ("tests/test_driver.py",)),
    Mutant("a missed --expect bound passes", "rhc_hil/verdict.py",
           "        elif not _OPS[bound.op](figure, bound.value):", "        elif False:",
           ("tests/test_verdict.py",)),
    Mutant("lost heartbeats taken for a firmware restart", "controller/feedback.py",
           "    if state == \"READY\" and previous == \"RUNNING\":",
           "    if previous != state or state == \"RUNNING\":",
           ("tests/test_feedback.py",)),
    Mutant("a frame refused for its content moves the counter", "bus/protocol.py",
           "message.decode(bytes(data)), now))\n        signals = self._content(message, data, msg.arbitration_id)\n",
           "message.decode(bytes(data)), now))\n"
           "        self._states.setdefault(name, _CounterState()).last = data[1] & 0x0F\n"
           "        signals = self._content(message, data, msg.arbitration_id)\n",
           ("tests/test_protocol.py",)),
    Mutant("any MAC verifies", "bus/secoc.py",
           "    return hmac.compare_digest(a.to_bytes(n, \"big\"), b.to_bytes(n, \"big\"))", "    return True",
           ("tests/test_secoc.py",)),
    Mutant("a sender reuses its freshness epoch after a restart", "bus/keys.py",
           '            state["epoch"] = int(state.get("epoch", -1)) + 1', '            state["epoch"] = 0',
           ("tests/test_keys.py", "tests/test_restart_keyed.py")),
    Mutant("a late freshness value is taken twice", "bus/secoc.py",
           "        if behind < LATE_WINDOW and candidate > stream.fresh_above and candidate not in stream.seen:",
           "        if behind < LATE_WINDOW and candidate > stream.fresh_above:",
           ("tests/test_secoc.py",)),
    Mutant("an old authenticator pairs with a newer frame", "bus/secoc.py",
           "PAIR_WINDOW_S = 0.1", "PAIR_WINDOW_S = 10.0", ("tests/test_secoc.py",)),
    Mutant("an e-stop reset restarts the drive", "firmware_sim/driver.py",
           "        self.state = \"HELD\"\n", "        self.state = \"READY\"\n", ("tests/test_driver.py",)),
    Mutant("the reference clock runs on while the robot is held", "controller/process.py",
           "rejoin = stood if stale else self._rejoin_time(stood, fb.pose,",
           "rejoin = tick - start if stale else self._rejoin_time(tick - start, fb.pose,",
           (RESUME_TEST,)),
    Mutant("the counter drops its late-frame rule for every message", "bus/protocol.py",
           "                if name in SELF_ORDERED:", "                if True:",
           ("tests/test_protocol.py",)),
    Mutant("stuff bits left out of a frame's length", "bus/wire.py",
           "        return FrameBits(len(unstuffed) + stuff_bits(unstuffed)[0] + TRAILER_BITS)",
           "        return FrameBits(len(unstuffed) + TRAILER_BITS)", ("tests/test_wire.py",)),
    Mutant("the highest id wins arbitration", "bus/arbiter.py",
           "            winner = min((q for q in heads if q.queued_at <= start), key=lambda q: (q.key, q.seq))",
           "            winner = max((q for q in heads if q.queued_at <= start), key=lambda q: (q.key, -q.seq))",
           ("tests/test_wire.py",)),
    Mutant("a full transmit queue drops its newest frame", "bus/arbiter.py",
           "            lost = node.queue.popleft()", "            lost = node.queue.pop()", ("tests/test_wire.py",)),
    Mutant("the node filter passes every node", "bus/protocol.py",
           '        filters.append({"can_id": node << 5 | cmd, "can_mask": 0x7FF & ~(size - 1), "extended": False})',
           '        filters.append({"can_id": node << 5 | cmd, "can_mask": 0x000, "extended": False})',
           ("tests/test_fleet.py", "tests/test_protocol.py")),
    Mutant("a stalled drive sends the periods it missed in a burst", "firmware_sim/process.py",
           "            tick = max(tick, int((first.clock() - start) / period))", "            pass",
           ("tests/test_firmware_loop.py",)),
    Mutant("feedback frames at the pose rate instead of their DBC cycles", "firmware_sim/process.py",
           "max(self._pose_every, round(rate * cycle_time_s(name))) for name in PERIODIC_FEEDBACK}",
           "self._pose_every for name in PERIODIC_FEEDBACK}", ("tests/test_firmware_loop.py",)),
    Mutant("a late drive loop sends a frame only when it lands on the tick", "controller/periods.py",
           "    return tick // every > previous_tick // every", "    return tick % every == 0",
           ("tests/test_firmware_loop.py", "tests/test_periods.py")),
    Mutant("a run killed outright leaves its drive running", "bus/lifetime.py",
           "    libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)", "    pass",
           ("tests/test_lifetime.py",)),
    Mutant("an automatically cleared FAULT keeps the controller waiting for ever", "controller/firmware_policy.py",
           'return self._episode in ("ESTOP", "HELD") or (self._episode == "FAULT" and self.fault_recovery == "hold")',
           "return self._episode is not None", ("tests/test_firmware_policy.py",)),
    Mutant("an FD drive sends its pose in classic frames", "firmware_sim/process.py",
           "        if self.config.fd:\n            self._send(\"PoseSample\"",
           "        if False:\n            self._send(\"PoseSample\"",
           ("tests/test_fleet.py::test_three_robots_on_a_bit_timed_fd_bus_each_track_their_own_path",)),
    Mutant("a fleet's controller ignores its offset", "controller/process.py",
           "        if config.offset != (0.0, 0.0):", "        if False:",
           ("tests/test_fleet.py::test_three_robots_on_a_bit_timed_fd_bus_each_track_their_own_path",)),
    Mutant("--netns runs every process in this host's namespace", "bus/connect.py",
           '    return ["ip", "netns", "exec", netns] if netns else []', "    return []", ("tests/test_netns.py",)),
    Mutant("the kernel's drops go uncounted", "bus/receive_buffer.py",
           "    return _SK_MEMINFO.unpack(raw)[_SK_MEMINFO_DROPS]", "    return 0", ("tests/test_receive_buffer.py",)),
    Mutant("the verifier pairs by read time instead of arrival", "bus/protocol.py",
           "        frame = decoder.decode(msg, arrival_time(msg.timestamp, received, wall))",
           "        frame = decoder.decode(msg, received)", ("tests/test_stalled_reader.py",)),
    Mutant("the sweep expires a frame whose authenticator is still unread", "bus/keys.py",
           "self.verifier.sweep(now if final else now - READ_LAG_MAX_S,", "self.verifier.sweep(now,",
           ("tests/test_stalled_reader.py",)),
    Mutant("two rogue frames between a move and its authenticator push it out", "bus/secoc.py",
           "TRIES_PER_ARRIVAL = PENDING_KEPT", "TRIES_PER_ARRIVAL = 2", ("tests/test_secoc.py",)),
    Mutant("wheel limit not enforced by the guard", "controller/limits.py",
           "        return self.wheel_radius * self.wheel_speed_max",
           "        return self.wheel_radius * self.wheel_speed_max * 1.5",
           ("tests/test_tracking.py::test_every_command_is_within_limits_and_finite",)),
    Mutant("the controller drives on through forged feedback", "controller/process.py",
           '            if self.config.on_intrusion == "stop":\n                # the drive stops',
           '            if False:\n                # the drive stops',
           ("tests/test_attacks.py::test_forged_feedback_stops_the_run_at_the_controller_and_none_of_it_is_believed",)),
    Mutant("the bus server queues a frame when it reads it and not at its sender's stamp", "bus/remote_hub.py",
           "        queued_at = stamped if 0.0 <= now - stamped <= BACKDATE_MAX_S else now",
           "        queued_at = now", ("tests/test_remote_hub.py",)),
    Mutant("the bus server keeps everything for a client that does not read", "bus/remote_hub.py",
           "            if len(client.outbox) > OUT_BUFFER_MAX:",
           "            if len(client.outbox) > 1000 * OUT_BUFFER_MAX:",
           (CAP_TEST,)),
    Mutant("the bus server lets the kernel grow a client's send buffer", "bus/remote_hub.py",
           "        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)\n", "",
           (CAP_TEST,)),
    Mutant("the bus server counts a slow reader's drops under the wrong client", "bus/remote_hub.py",
           "self.dropped_by_client[client.address] += 1", "self.dropped_by_client['?'] += 1",
           (CAP_TEST,)),
    Mutant("the bus server hands on only the last frame the wire finished", "bus/remote_hub.py",
           "        for sent in finished:\n            sent.msg.timestamp",
           "        for sent in finished[-1:]:\n            sent.msg.timestamp",
           ("tests/test_remote_hub.py",)),
    Mutant("the gateway counts every corrupted frame under one id", "bus/gateway.py",
           '                ident = f"0x{msg.arbitration_id:03X}"', '                ident = "0x000"',
           ("tests/test_faults.py::test_lost_frames_are_lost_and_corrupted_ones_never_applied",)),
    Mutant("the guard's change flag is numpy's bool for a plan of numpy floats", "controller/limits.py",
           "    first_changed = bool(not first_finite or abs(out_v - first_v) > 1e-12 or abs(out_w - first_w) > 1e-12)",
           "    first_changed = not first_finite or abs(out_v - first_v) > 1e-12 or abs(out_w - first_w) > 1e-12",
           ("tests/test_limits.py",)),
    Mutant("a run draws its figures whatever RHC_HIL_FIGURES says", "rhc_hil/argtypes.py",
           'return os.environ.get("RHC_HIL_FIGURES", "1")', 'return "1" or os.environ.get("RHC_HIL_FIGURES", "1")',
           ("tests/test_hil.py::test_a_missed_expectation_exits_1_naming_the_bound",)),
    Mutant("--figures is ignored where RHC_HIL_FIGURES=0", "rhc_hil/argtypes.py",
           "return figures_by_default() if chosen is None else bool(chosen)", "return figures_by_default()",
           ("tests/test_params_cli.py::test_simulate_writes_log_summary_and_figures",)),
    Mutant("an expected failure's class is missing from the one-line errors", "rhc_hil/cli.py",
           ', ("rhc_hil.controller.params", "ConfigError"),', ",",
           ("tests/test_params_cli.py", "tests/test_cli_fuzz.py")),
    Mutant("a reset is taken whatever latch it names", "firmware_sim/driver.py",
           "        if int(latch) != self.latch_wire:", "        if False:", ("tests/test_driver.py",)),
    Mutant("an e-stop while stopped keeps the latch it had", "firmware_sim/driver.py",
           '        self._new_latch("intrusion" if intrusion else "estop")',
           '        self.latch or self._new_latch("intrusion" if intrusion else "estop")', ("tests/test_driver.py",)),
    Mutant("freshness is ordered per stream only and not per sender", "bus/secoc.py",
           "        if epoch_of(fv) > self.role_epochs.get(role, -1):\n"
           "            self.role_epochs[role] = epoch_of(fv)\n", "", ("tests/test_secoc.py",)),
    Mutant("the forward window abuts the late window", "bus/secoc.py",
           "    return (1 << fv_bits) - LATE_WINDOW - GUARD_WINDOW", "    return (1 << fv_bits) - LATE_WINDOW",
           ("tests/test_secoc.py",)),
    Mutant("a MAC failure on a stream out of sync is never evidence", "bus/secoc.py",
           "            due = [t for t in times if judged_at - t > SUSPECT_HOLD_S]", "            due = []",
           ("tests/test_secoc.py",)),
    Mutant("a frame pushed out of its pairing is forgotten", "bus/secoc.py",
           "        for waiting in (self._frames.get(name), self._pushed.get(name)):",
           "        for waiting in (self._frames.get(name),):", ("tests/test_secoc.py", EVICT_TEST)),
    Mutant("a frame pushed out of its pairing is no evidence", "bus/secoc.py",
           "            if now - pushed.arrived <= TAG_FOLLOWS_S and self._message_in_sync(name, now):",
           "            if False:", ("tests/test_secoc.py", EVICT_TEST)),
    Mutant("on CAN FD a secured message still goes with an authenticator frame", "bus/protocol.py",
           "[self._secured(msg, name, fv)] if self.fd else [msg, self._authenticator_frame(msg, name, fv)]",
           "[msg, self._authenticator_frame(msg, name, fv)]", ("tests/test_secoc.py",)),
    Mutant("the verifier never re-arms after an intrusion", "bus/secoc.py",
           "        self._armed_from = at\n", "        self._armed_from = self._armed_from\n",
           ("tests/test_secoc.py",)),
    Mutant("the operator's reset does not re-arm the drive's intrusion stop", "firmware_sim/process.py",
           "                    self.security.verifier.rearm(read_at)", "                    pass", (RESETS,)),
    Mutant("--intrusion-threshold is ignored", "bus/keys.py",
           "threshold or (INTRUSION_FAILURES, INTRUSION_WINDOW_S))", "(INTRUSION_FAILURES, INTRUSION_WINDOW_S))",
           (RESETS,)),
    Mutant("a process whose state is gone starts afresh", "bus/keys.py",
           "                    if entry in stores and not path.exists() and not new_state:",
           "                    if False:", ("tests/test_keys.py",)),
    Mutant("a key file is read through a link", "bus/keys.py",
           "os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK", "os.O_RDONLY | os.O_NONBLOCK", ("tests/test_keys.py",)),
    Mutant("another user's key is taken", "bus/keys.py",
           "        if info.st_uid != os.geteuid():", "        if False:", ("tests/test_keys.py",)),
    Mutant("every child inherits the key", "bus/lifetime.py",
           "                 if k not in KEY_ENVIRONMENT}", "                 if True}",
           ("tests/test_keys.py::test_no_child_of_a_run_holds_a_key_but_in_a_file_of_its_own_role",)),
    Mutant("a role's key file holds every role's streams", "bus/protocol.py",
           "for m in secured if role in m.receivers for sender", "for m in secured for sender",
           ("tests/test_keys.py", "tests/test_secoc.py")),
    Mutant("a keyed reset tool sends its request three times", "rhc_hil/estop.py",
           "        for _ in range(1 if security else REPEATS):", "        for _ in range(REPEATS):", (RESETS,)),
    Mutant("a reset tool sends before it has seen the drive", "rhc_hil/estop.py",
           "                return _fail(program, node, name, timeout, security, decoder, None, sent=False)",
           "                heartbeats.state, heartbeats.latch = RESETS[name][0], 0", (RESETS,)),
    Mutant("a controller that found its drive stopped starts from the path's start", "controller/process.py",
           "                self.found_stopped = state in FOUND_AWAY_FROM_START",
           "                self.found_stopped = False", (RESETS,)),
    Mutant("the C controller that found its drive stopped starts from the path's start",
           "controller/c/rhc_controller.c",
           "    if (found_stopped > 0 && k == 0) held_since = tick;", "    if (0) held_since = tick;",
           (C_RESUME_TEST + "[restarted-while-stopped]",)),
    Mutant("the controller's ClearErrors names no latch", "controller/process.py",
           'self.link.send("ClearErrors", Latch=self.feedback.snapshot().latch)',
           'self.link.send("ClearErrors", Latch=0)', ("tests/test_faults.py::test_bus_disappears_and_comes_back",)),
    # aimed at the HIL bounds themselves: each is judged by the HIL tests that hold the bound
    Mutant("the drive acts 10 ms later than its injected delay", "firmware_sim/driver.py",
           "available = max(self._last_available, now + max(0.0, self.delay_s + jitter))",
           "available = max(self._last_available, now + max(0.0, self.delay_s + 0.010 + jitter))",
           (INJECTION_TEST + "[0.0-firmware]", HIL_TEST)),
    Mutant("the drive's brake is 30 % weaker", "firmware_sim/dynamics.py",
           "    torque_max: float = 0.5     # N m per wheel", "    torque_max: float = 0.35    # N m per wheel",
           (STOP_TEST, "tests/test_dynamics.py")),
    Mutant("the controller's reference clock runs 1 % fast", "controller/process.py",
           "            t = tick - start\n", "            t = (tick - start) * 1.01\n", (HIL_TEST,)),
    Mutant("the controller takes each pose 20 ms older than its stamp", "controller/feedback.py",
           '                    self._pose_sampled = float(s["SampleTime"])\n'
           '                    self._pending_pose = None',
           '                    self._pose_sampled = float(s["SampleTime"]) - 0.020\n'
           '                    self._pending_pose = None', (HIL_TEST,)),
    Mutant("the drive's speed loop winds up while its torque saturates", "firmware_sim/dynamics.py",
           "        else:\n            integral += error * dt  # integrate only when not saturated (anti-windup)",
           "        integral += error * dt", ("tests/test_dynamics.py",)),
    Mutant("the C encoder stamps each move 0.1 ms late", "controller/c/rhc_moves.c",
           "  msg.act_at = rhc_stamp(act_at_s);", "  msg.act_at = rhc_stamp(act_at_s + 1e-4);",
           ("tests/test_codegen.py::test_codegen_sizes_the_step_and_its_replay_agrees_with_python",
            "tests/test_codegen.py::test_the_c_tree_builds_alone_with_werror_and_replays")),
    Mutant("the C side's E2E CRC takes the id's high byte first", "controller/c/rhc_protocol.c",
           "  uint8_t crc = crc8_update(0x00, (uint8_t)(id & 0xFF));\n  crc = crc8_update(crc, (uint8_t)(id >> 8));",
           "  uint8_t crc = crc8_update(0x00, (uint8_t)(id >> 8));\n  crc = crc8_update(crc, (uint8_t)(id & 0xFF));",
           ("tests/test_codegen.py::test_codegen_sizes_the_step_and_its_replay_agrees_with_python",)),
    Mutant("the E2E data id leaves out the frame id's high byte", "bus/protocol.py",
           "        e2e_p01_protect(data, arbitration_id, increment_counter=False)",
           "        e2e_p01_protect(data, arbitration_id & 0xFF, increment_counter=False)",
           ("tests/test_protocol.py::test_e2e_profile_1_gives_its_example_s_crcs",)),
    Mutant("a run goes on unrecorded when its recorder ended before it recorded", "rhc_hil/run.py",
           "            raise BusError(f\"--record-bus: the recorder ended before it recorded:",
           "            return\n            raise BusError(f\"--record-bus: the recorder ended before it recorded:",
           ("tests/test_faults.py::test_a_run_whose_recorder_cannot_record_stops_before_anything_drives",)),
    Mutant("record-bus gives a traceback for an --out it cannot write", "bus/record.py",
           "    except OSError as exc:\n        raise BusError(f\"--out {out}",
           "    except ZeroDivisionError as exc:\n        raise BusError(f\"--out {out}",
           ("tests/test_faults.py::test_bad_cli_values_are_one_line",)),
    Mutant("the drive refuses a reordered plan after the wrapped end of the plan in force", "firmware_sim/schedule.py",
           "                    if plans[0].moves or move.act_at < self._end(plans[0]) - 1e-4:",
           "                    if True:",
           ("tests/test_plan_buffer.py::test_the_newest_plan_received_is_in_force_and_the_watchdog_waits_for_it",)),
    Mutant("the firmware moves the controller's robot and not its plant file's", "firmware_sim/process.py",
           "        plant = load_plant(params, config.plant)", "        plant = params",
           ("tests/test_plant.py::test_a_plant_5_percent_off_the_controller_s_model_shows_as_a_mismatch",)),
    Mutant("rhc-hil run's default delay is not the documented 0.56 s", "rhc_hil/commands/run.py",
           'run.add_argument("--delay", type=nonnegative_seconds, default=0.56,',
           'run.add_argument("--delay", type=nonnegative_seconds, default=0.5,', (DEFAULTS_TEST,)),
    Mutant("the controller's default fault recovery is hold and not the documented clear",
           "rhc_hil/commands/controller.py",
           'parser.add_argument("--fault-recovery", choices=("clear", "hold"), default="clear",',
           'parser.add_argument("--fault-recovery", choices=("clear", "hold"), default="hold",', (DEFAULTS_TEST,)),
    Mutant("the firmware's default loop rate is not its config's", "rhc_hil/commands/firmware.py",
           'parser.add_argument("--rate", type=positive_hz, default=500.0,',
           'parser.add_argument("--rate", type=positive_hz, default=250.0,', (DEFAULTS_TEST,)),
    Mutant("a state write that fails mid-run ends the receive thread", "bus/keys.py",
           "        except StateError as exc:\n            self.state_errors += 1",
           "        except ZeroDivisionError as exc:\n            self.state_errors += 1",
           ("tests/test_keys.py::test_a_drive_whose_state_cannot_be_written_mid_run_takes_every_move_and_says_so",)),
    Mutant("bench.spread sets the FD fleet's bounds at 4x its worst run", "bench/spread.py",
           '**{("fleet3_fd", f): (3.0, "test_fleet") for f in _TRACKING},',
           '**{("fleet3_fd", f): (4.0, "test_fleet") for f in _TRACKING},', ("tests/test_bounds_table.py",)),
    Mutant("an FD frame's data phase is timed at the nominal rate", "bus/wire.py",
           "(self.data / (data_bitrate or bitrate) if self.data else 0.0)",
           "(self.data / bitrate if self.data else 0.0)",
           ("tests/test_fleet.py::test_three_robots_on_a_bit_timed_fd_bus_each_track_their_own_path",)),
)


def scratch_copy(into: Path) -> Path:
    """The repository's tracked files (with uncommitted edits) copied under `into`, with the
    package folders linked where the installed rhc_hil namespace expects them."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                           text=True, check=True).stdout.split()
    for name in files:
        source = ROOT / name
        if source.is_file():
            target = into / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    for link, folder in PACKAGE_DIRS.items():
        (into / "rhc_hil" / link).symlink_to(into / folder, target_is_directory=True)
    return into


def apply(mutant: Mutant, tree: Path) -> None:
    """Plant the defect; ValueError if its text is not in the code exactly once."""
    path = tree / mutant.path
    text = path.read_text()
    count = text.count(mutant.old)
    if count != 1:
        raise ValueError(f"{mutant.name}: the text to mutate occurs {count} times in {mutant.path}")
    path.write_text(text.replace(mutant.old, mutant.new, 1))


LANES = {"unit": ["-m", "not slow", "-n", "2"], "hil": ["-m", "slow"]}


@dataclass(frozen=True)
class Verdict:
    """What a lane's run says of a mutant."""

    verdict: str          # caught | broken | survived
    detail: str           # the failing tests, or why it broke
    seconds: float


def lanes_of(tests: tuple[str, ...], slow_ids: frozenset[str], unit_ids: frozenset[str]) -> list[str]:
    """The lanes that hold any of `tests` (node ids or their prefixes: a file, a test)."""
    def holds(ids: frozenset[str]) -> bool:
        return any(i == t or i.startswith(t + "::") or i.startswith(t + "[") for t in tests for i in ids)
    return [lane for lane, ids in (("unit", unit_ids), ("hil", slow_ids)) if holds(ids)]


def collected(tree: Path, marker: str) -> frozenset[str]:
    """The node ids of the suite's tests under `-m marker`, collected in `tree`."""
    proc = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider",
                           "-m", marker], cwd=tree, env=tree_environment(tree), capture_output=True, text=True)
    return frozenset(line for line in proc.stdout.splitlines() if "::" in line)


def tree_environment(tree: Path, first: tuple[str, ...] = ()) -> dict[str, str]:
    """The environment that runs `tree`'s own code; `first`: the tests tests/conftest.py runs first."""
    return {**os.environ, "PYTHONPATH": str(tree), "PYTHONDONTWRITEBYTECODE": "1",
            "RHC_HIL_TESTS_FIRST": ",".join(first)}


def run_lane(tree: Path, lane: str | None, tests: tuple[str, ...], timeout_s: float) -> Verdict:
    """Run `lane` of the suite in `tree` (its `tests` first), or with `lane` None only `tests`,
    up to the first failure; the verdict."""
    target = ["tests"] if lane else list(tests)
    argv = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "--no-header", "-rfE",
            *(LANES[lane] if lane else []), *target]
    began = time.monotonic()
    try:
        proc = subprocess.run(argv, cwd=tree, env=tree_environment(tree, tests), capture_output=True, text=True,
                              timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return Verdict("broken", f"timed out after {timeout_s:g} s", time.monotonic() - began)
    seconds = time.monotonic() - began
    lines = proc.stdout.splitlines()
    failed = [line.split(" ", 2)[1] for line in lines if line.startswith("FAILED ")]
    errors = [line.split(" ", 2)[1] for line in lines if line.startswith("ERROR ")]
    if failed:
        return Verdict("caught", ", ".join(failed), seconds)
    if proc.returncode == 0:
        return Verdict("survived", "", seconds)
    last_words = (lines or proc.stderr.strip().splitlines() or ["no output"])[-1]
    return Verdict("broken", f"exit {proc.returncode}: {', '.join(errors) or last_words}", seconds)


def judge(tree: Path, mutant: Mutant, lanes: list[str], timeout_s: float) -> Verdict:
    """The mutant's verdict over its lanes: caught by the first lane that catches it."""
    total, last = 0.0, Verdict("survived", "", 0.0)
    for lane in lanes or [None]:
        last = run_lane(tree, lane, mutant.tests, timeout_s)
        total += last.seconds
        if last.verdict != "survived":
            return Verdict(last.verdict, f"{lane or 'named'}: {last.detail}", total)
    return Verdict(last.verdict, last.detail, total)


def provenance() -> dict:
    """The commit the mutants were planted in (with + if the tree had edits) and the date."""
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    return {"commit": git("rev-parse", "HEAD") + ("+" if dirty else ""),
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def table_problem(mutants: list[Mutant]) -> str | None:
    """What makes the table unusable by --only, or None: a name twice, or a name with a comma."""
    seen: set[str] = set()
    for mutant in mutants:
        if "," in mutant.name:
            return f"mutant {mutant.name!r}: a name must not hold a comma (--only splits on commas)"
        if mutant.name in seen:
            return f"mutant {mutant.name!r} is named twice"
        seen.add(mutant.name)
    return None


def preflight(console: Console, mutants: list[Mutant], named_only: bool,
              timeout_s: float) -> tuple[str | None, dict[str, list[str]]]:
    """(why the mutants cannot be judged, or None; each mutant's lanes). A scratch copy must
    import its own code (not the installed rhc_hil), and the lanes the mutants belong to must
    pass on it before any defect is planted."""
    with tempfile.TemporaryDirectory(prefix="rhc-mutant-") as tmp:
        tree = scratch_copy(Path(tmp))
        where = subprocess.run([sys.executable, "-c", "import rhc_hil.bus.protocol as p; print(p.__file__)"],
                               cwd=tree, env=tree_environment(tree), capture_output=True, text=True).stdout.strip()
        if not where.startswith(str(tree)):
            return f"the scratch copy imports rhc_hil from {where or 'nowhere'}, not from itself", {}
        slow_ids, unit_ids = collected(tree, "slow"), collected(tree, "not slow")
        lanes = {m.name: [] if named_only else lanes_of(m.tests, slow_ids, unit_ids) for m in mutants}
        orphans = [name for name, held in lanes.items() if not named_only and not held]
        if orphans:
            return f"mutant {orphans[0]!r} names no test the suite collects", lanes
        tests = tuple(sorted({t for m in mutants for t in m.tests}))
        needed = [None] if named_only else [lane for lane in LANES if any(lane in held for held in lanes.values())]
        for lane in needed:
            console.print(f"control: the unmutated copy, {lane or 'the named tests'}{' lane' if lane else ''}")
            verdict = run_lane(tree, lane, tests, timeout_s)
            if verdict.verdict != "survived":
                return f"the unmutated copy fails its {lane or 'named'} tests: {verdict.detail}", lanes
        return None, lanes


def main(argv: list[str] | None = None) -> int:
    """Plant each mutant in its own scratch copy, run its tests, tabulate."""
    parser = argparse.ArgumentParser(prog="python -m bench.mutants", description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="", help="comma-separated mutant names to run")
    parser.add_argument("--timeout", type=float, default=900.0, help="s per mutant's tests")
    parser.add_argument("--results", default=str(RESULTS))
    parser.add_argument("--list", action="store_true", help="print the mutants' names and stop")
    parser.add_argument("--named-only", action="store_true",
                        help="judge each mutant by its named tests alone (quick; not the lanes' verdict)")
    args = parser.parse_args(argv)
    problem = table_problem(MUTANTS)
    if problem:
        parser.error(problem)
    wanted = [name.strip() for name in args.only.split(",") if name.strip()]
    unknown = [name for name in wanted if name not in {m.name for m in MUTANTS}]
    if unknown:
        parser.error(f"no mutant named {unknown[0]!r} (python -m bench.mutants --list names them)")
    if args.list:
        print("\n".join(m.name for m in MUTANTS))
        return 0
    chosen = [m for m in MUTANTS if not wanted or m.name in wanted]
    console = Console(width=max(150, Console().width))
    began = time.monotonic()
    problem, lanes_by_name = preflight(console, chosen, args.named_only, max(args.timeout, 1800.0))
    if problem:
        console.print(f"bench.mutants: error: {problem}")
        return 2
    control_s = time.monotonic() - began
    rows = []
    try:
        for i, mutant in enumerate(chosen, 1):
            with tempfile.TemporaryDirectory(prefix="rhc-mutant-") as tmp:
                tree = scratch_copy(Path(tmp))
                lanes = lanes_by_name[mutant.name]
                console.print(f"[{i}/{len(chosen)}] {mutant.name}: {'+'.join(lanes) or 'named'} lane, "
                              f"first {', '.join(mutant.tests)}")
                try:
                    apply(mutant, tree)
                except ValueError as exc:
                    rows.append({"mutant": mutant.name, "verdict": "stale", "detail": str(exc), "tests": mutant.tests})
                    continue
                verdict = judge(tree, mutant, lanes, args.timeout)
            rows.append({"mutant": mutant.name, "file": mutant.path, "tests": mutant.tests, "lanes": lanes,
                         "judged_by": "named tests" if args.named_only else "lanes", "verdict": verdict.verdict,
                         "detail": verdict.detail, "seconds": round(verdict.seconds, 1)})
    except KeyboardInterrupt:
        console.print(f"interrupted after {len(rows)} mutants")
    colour = {"caught": "yes", "survived": "[red]SURVIVED[/red]", "broken": "[yellow]broken[/yellow]",
              "stale": "[red]stale[/red]"}
    table = Table(title="planted regressions")
    for heading in ("mutant", "file", "lanes", "verdict", "by", "s"):
        table.add_column(heading)
    for row in rows:
        table.add_row(row["mutant"], row.get("file", ""), "+".join(row.get("lanes", [])), colour[row["verdict"]],
                      row["detail"], str(row.get("seconds", "")))
    console.print(table)
    Path(args.results).parent.mkdir(parents=True, exist_ok=True)
    saved = rows
    if args.only and Path(args.results).exists():  # a partial run replaces only its own rows
        ran = {r["mutant"] for r in rows}
        order = [m.name for m in MUTANTS]
        earlier = [r for r in json.loads(Path(args.results).read_text()).get("mutants", []) if r["mutant"] not in ran]
        saved = sorted(earlier + rows, key=lambda r: order.index(r["mutant"]) if r["mutant"] in order else len(order))
    # rows of an earlier format (no verdict: judged by named tests, a timeout counted as caught)
    # are kept, and counted apart
    counts = {v: sum(r.get("verdict") == v for r in saved) for v in colour}
    counts["unjudged"] = sum("verdict" not in r for r in saved)
    Path(args.results).write_text(json.dumps({
        **provenance(), "control_s": round(control_s),
        "mutants_s": round(sum(r.get("seconds", 0) for r in rows)), "counts": counts, "mutants": saved},
        indent=2) + "\n")
    bad = {v: [r["mutant"] for r in rows if r["verdict"] == v] for v in ("survived", "broken", "stale")}
    console.print(f"wrote {args.results}: " + ", ".join(f"{n} {v}" for v, n in counts.items()))
    for verdict, names in bad.items():
        if names:
            console.print(f"{verdict}: {names}")
    return 1 if any(bad.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
