"""The embedded step: OSQP's generated C and our step around it, built by cmake, against the
Python step (the same law, compiled). Real builds, real cffi calls, real replay processes."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest
from rhc_hil.bus.connect import free_port, start_fallback_server
from rhc_hil.bus.protocol import frame_id
from rhc_hil.controller.compiled import MOVES_MAX, TIMELINE_CDEF, CompiledRhc, StepLibrary
from rhc_hil.controller.rhc import RecedingHorizonController
from rhc_hil.controller.trajectory import Circle, FigureEight, Line, Shifted

from bench.spread import EIGHT_START_ON_PATH, SCENARIOS
from rhc_hil.codegen import X86_64_V3_FEATURES, build_key, cpu_target_flags, host_target_flags
from rhc_hil.params import load_params
from rhc_hil.runtime.periods import overrun_fraction
from rhc_hil.simulate import KinematicPlant, position_errors, simulate, tracking_stats
from tests.bounds import scenario_bound
from tests.hil_helpers import rhc_hil, tracking_from_bus, tracking_from_log, wait_for_line
from tests.resume_checks import Listener, assert_rejoined_after_the_resume, estop_reset_and_resume, shut_down
from tests.test_realtime import UNPRIVILEGED

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(shutil.which("cmake") is None or shutil.which("cc") is None,
                                reason="needs cmake and a C compiler")
DELAY_S = 0.56


def cli(*argv: str, env: dict | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rhc_hil.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, env=env)


BUILDS: dict[Path, subprocess.CompletedProcess] = {}


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    """`rhc-hil codegen` at the defaults (h = 4), its 1000 recorded steps replayed once. Its
    exit is judged by the first test below: a build that failed (its own checks included)
    fails the tests that use it, rather than erring in their set-up."""
    out = tmp_path_factory.mktemp("codegen") / "h4"
    BUILDS[out] = cli("codegen", "--out", str(out), "--passes", "1")
    return out


def library(generated: Path) -> StepLibrary:
    return StepLibrary(generated / "build" / "librhc_step.so", 4)


def test_codegen_sizes_the_step_and_its_replay_agrees_with_python(generated):
    done = BUILDS[generated]
    assert done.returncode == 0, done.stderr + done.stdout  # its C frames' known answers included
    report = json.loads((generated / "codegen.json").read_text())
    assert report["code_bytes"] > 10_000 and report["static_bytes"] > 0
    assert 0 < report["workspace_static_bytes"] < report["static_bytes"]
    assert report["target_flags"] == host_target_flags()
    compiled_with = (generated / "build" / "CMakeFiles" / "rhc_step.dir" / "flags.make").read_text()
    assert all(flag in compiled_with for flag in report["target_flags"].split())
    check = report["replay_check"]
    assert check["steps"] == 1000
    assert check["max_abs_diff"] <= 1e-6 and check["status_mismatches"] == 0 and check["agree"]


def test_the_c_tree_builds_alone_with_werror_and_replays(generated, tmp_path):
    """DIR/c with nothing of Python: a fresh cmake build, no Python on the PATH, then replay."""
    tree = tmp_path / "c"
    shutil.copytree(generated / "c", tree)
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    assert not any(Path(p, "python3").exists() and "venv" in p for p in env["PATH"].split(":"))
    for argv in (["cmake", "-S", str(tree), "-B", str(tmp_path / "build")],
                 ["cmake", "--build", str(tmp_path / "build")]):
        done = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=300)
        assert done.returncode == 0, done.stdout + done.stderr
    assert "-Werror" in (tree / "CMakeLists.txt").read_text()
    # C's own tests: its frames against E2E Profile 1's example and a frozen frame of Python's;
    # its loop core on a simulated clock, through two stalls, a stop and the end
    done = subprocess.run(["ctest", "--test-dir", str(tmp_path / "build"), "--output-on-failure"],
                          capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0 and "100% tests passed, 0 tests failed out of 2" in done.stdout, \
        done.stdout + done.stderr
    assert "protocol_check" in done.stdout and "loop_core_check" in done.stdout
    done = subprocess.run([str(tmp_path / "build" / "replay"), str(tree / "recording.bin")], capture_output=True,
                          text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    check = json.loads(done.stdout)
    assert check["steps"] == 1000 and check["max_abs_diff"] <= 1e-6 and check["status_mismatches"] == 0


def test_replay_fails_on_a_recording_that_python_did_not_give(generated, tmp_path):
    """The check can fail: one recorded command moved by 1e-5 is found, and named."""
    data = bytearray((generated / "c" / "recording.bin").read_bytes())
    header = 8 + 16 + 14 * 8
    horizon, steps, moves = np.frombuffer(bytes(data[8:20]), "<i4")
    record = 15 + 3 * int(moves) + 3 + 2 * int(horizon)
    at = header + (500 * record + 15 + 3 * int(moves) + 3) * 8  # step 500's v
    value = np.frombuffer(bytes(data[at:at + 8]), "<f8")[0] + 1e-5
    data[at:at + 8] = np.float64(value).tobytes()
    bad = tmp_path / "bad.bin"
    bad.write_bytes(bytes(data))
    done = subprocess.run([str(generated / "build" / "replay"), str(bad)], capture_output=True, text=True)
    assert done.returncode == 1
    check = json.loads(done.stdout)
    assert check["first_disagreeing_step"] == 500 and check["max_abs_diff"] >= 9e-6
    garbage = tmp_path / "garbage.bin"
    garbage.write_bytes(b"not a recording")
    done = subprocess.run([str(generated / "build" / "replay"), str(garbage)], capture_output=True, text=True)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize("trajectory", [FigureEight(), Circle(), Shifted(Line(speed=0.2, heading=0.3), 0.5, -0.2),
                                        FigureEight(reverse=True)], ids=["eight", "circle", "line", "reverse"])
def test_a_closed_loop_with_each_solver_gives_the_same_run(generated, trajectory):
    """Each solver in its own closed loop: the same RMS to 1 %, and the same commands to within
    OSQP's own tolerance once the start is over. Two loops that each feed back their own
    commands can differ by the last bit, and so stop ADMM one termination check apart: up to
    about eps_abs = 1e-5 (the recorded check above holds the inputs equal, and asks 1e-6).
    In the first seconds, solves that reach the 100-iteration budget give ADMM's last iterate,
    which is not within eps of the optimum: last-bit differences there reached 1.4e-3 (w, the
    reversed eight), so the start is held to 1e-2."""
    params = load_params().replace("rhc", delay_s=DELAY_S)
    runs = {}
    for name in ("osqp", "codegen"):
        if name == "osqp":
            controller = RecedingHorizonController(params, trajectory, "robust")
        else:
            controller = CompiledRhc(params, trajectory, library(generated))
        result = simulate(controller, trajectory.start_pose, 40.0, DELAY_S)
        t, err = position_errors(result)
        runs[name] = (result, tracking_stats(t, err, 10.0)[0])
    (py, rms_py), (c, rms_c) = runs["osqp"], runs["codegen"]
    assert len(py.rows) == len(c.rows) == 401
    settled = py.column("t") >= 5.0
    for column in ("v", "w"):
        difference = np.abs(py.column(column) - c.column(column))
        assert np.max(difference[settled]) <= 1e-4 and np.max(difference) <= 1e-2
    assert [row["fallback"] for row in py.rows] == [row["fallback"] for row in c.rows]
    assert rms_c == pytest.approx(rms_py, rel=0.01, abs=1e-6)  # abs: the line is tracked to nanometres


def _loop_with_aged_poses(controller, trajectory, steps: int, seed: int) -> tuple[np.ndarray, float]:
    """A closed loop as over CAN: each pose measured a random 0-40 ms before its step (not on
    the moves' grid), each step's whole plan put on the timeline, and the controller reset at
    step 150 (as a stale pose resets it). A compiled controller's C timeline is checked
    against its Python copy after every step. (commands, RMS t >= 10 s)."""
    rng = np.random.default_rng(seed)
    plant = KinematicPlant(trajectory.start_pose)
    commands, errors, times = [], [], []
    for k in range(steps):
        t = k * controller.ts
        age = float(rng.uniform(0.0, 0.04))
        plant.advance(t - age)
        if k == 150:
            controller.reset()
        result = controller.step(t, (plant.x, plant.y, plant.theta), pose_age=age)
        controller.record_later_moves(t, result)
        if isinstance(controller, CompiledRhc):
            timeline = controller.history._timeline
            assert ([(m.at_s, m.v, m.w) for m in timeline.moves[0:timeline.n]]
                    == [(at, v, w) for at, v, w, _, _ in controller.history.entries()]), f"step {k}"
        plant.schedule(t + DELAY_S, result.v, result.w)
        controller.identify()
        commands.append((result.v, result.w))
        ref = trajectory.sample(t - age)
        errors.append(math.hypot(plant.x - ref.x[0], plant.y - ref.y[0]))
        times.append(t)
    times, errors = np.array(times), np.array(errors)
    return np.array(commands), float(np.sqrt(np.mean(errors[times >= 10.0] ** 2)))


def test_poses_off_the_moves_grid_give_the_same_commands_in_c(generated):
    """Over CAN a pose is measured between two moves, and the filter replays every move since
    the last pose: the C step must be handed each of them (a move lost there moves the
    prediction by millimetres, not by solver tolerance)."""
    params = load_params().replace("rhc", delay_s=DELAY_S)
    trajectory = FigureEight()
    py, rms_py = _loop_with_aged_poses(RecedingHorizonController(params, trajectory, "robust"), trajectory, 400, 7)
    c, rms_c = _loop_with_aged_poses(CompiledRhc(params, trajectory, library(generated)), trajectory, 400, 7)
    assert np.max(np.abs(py - c)) <= 1e-4
    assert rms_c == pytest.approx(rms_py, rel=0.01)


@pytest.mark.parametrize("trajectory", [FigureEight(), Circle(), Shifted(FigureEight(), 0.5, -0.2)],
                         ids=["eight", "circle", "shifted"])
def test_the_c_step_finds_where_a_held_robot_rejoins_its_path_as_python_does(generated, trajectory):
    """The C controller's resume takes its reference instant from the C step's search: the same
    instant as the Python controller's, for points on, beside and off the path."""
    compiled = CompiledRhc(load_params(), trajectory, library(generated))
    rng = np.random.default_rng(11)
    for around in (-2.5, *rng.uniform(0.0, 30.0, 25)):  # -2.5: held before the path began
        x, y = (float(value[0]) + offset for value, offset in
                zip(trajectory.derivatives(np.array([around + rng.uniform(-1.5, 1.5)]))[:2],
                    rng.uniform(-0.05, 0.05, 2), strict=True))
        assert compiled._lib.rhc_nearest_time(x, y, around, 1.0) == pytest.approx(
            trajectory.nearest_time(x, y, around, 1.0), abs=1e-9)


@pytest.fixture(scope="module")
def c_timeline(generated, tmp_path_factory):
    """The C timeline of the C controller and the compiled step (DIR/c/timeline.c), built alone
    with -Werror, through cffi."""
    from cffi import FFI

    built = tmp_path_factory.mktemp("timeline") / "libtimeline.so"
    done = subprocess.run(["cc", "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-shared", "-fPIC",
                           "-I", str(generated / "c"), str(generated / "c" / "timeline.c"), "-o", str(built), "-lm"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    ffi = FFI()
    ffi.cdef(TIMELINE_CDEF % {"moves": MOVES_MAX})
    lib = ffi.dlopen(str(built))
    timeline = ffi.new("timeline *")
    lib.timeline_init(timeline)
    assert timeline.n == 0 and timeline.known_from_s == -math.inf  # the struct's layout is C's
    return lib, timeline, ffi


def _c_moves(timeline) -> list[tuple[float, float, float]]:
    return [(m.at_s, m.v, m.w) for m in timeline.moves[0:timeline.n]]


def test_the_c_timeline_takes_a_dropped_move_as_acting_for_no_time(c_timeline):
    """A drive that starts a newer plan drops the older plan's move due just before it: that
    move, never reported, acts from the newer move's reported instant, in C as in Python. A
    move the newer one acted long after (more than 5 ms, and not a sliver) keeps its instant."""
    lib, timeline, _ = c_timeline
    for planned_next, acted in ((1.1005, 1.102), (1.103, 1.104), (1.110, 1.111)):
        lib.timeline_init(timeline)
        for at_s, v in ((1.0, 0.1), (1.1, 0.2)):  # the older plan's move now, and its next one
            lib.timeline_record(timeline, at_s, v, 0.0)
        lib.timeline_record(timeline, planned_next, 0.3, 0.0)  # the newer plan
        assert lib.timeline_retime(timeline, 1.0, 1.001) and lib.timeline_retime(timeline, planned_next, acted)
        dropped = acted - 1.1 <= 5e-3 or planned_next - 1.1 < 1e-3
        assert _c_moves(timeline)[1] == (acted if dropped else 1.1, 0.2, 0.0)


def test_the_c_timeline_keeps_the_moves_that_python_keeps(c_timeline):
    """At 100 Hz, plans of four moves recorded with the loop's jitter, most moves reported by
    a drive on 2 ms ticks (some reports lost, some moves dropped), the old moves forgotten:
    after every call the C timeline holds Python's moves, and gives Python's answers."""
    from rhc_hil.controller.predictor import CommandHistory

    lib, timeline, _ = c_timeline
    lib.timeline_init(timeline)
    history = CommandHistory()
    history.reports_expected = True
    rng = np.random.default_rng(5)
    ts, delay, dropped = 0.01, 0.3, 0
    for k in range(3000):
        t = k * ts + rng.uniform(0.0, 2e-3)
        for j in range(4):
            v, w = rng.uniform(-0.4, 0.4, 2)
            history.record(t + delay + j * ts, v, w)
            lib.timeline_record(timeline, t + delay + j * ts, v, w)
        for planned in (t + delay - ts, t + delay - 2 * ts, t + delay - 3 * ts + 1e-3):  # the last: not here
            if rng.uniform() < 0.1:
                continue  # the report was lost
            acted = planned + rng.choice([rng.uniform(0.0, 2e-3), rng.uniform(2e-3, 8e-3)])
            assert bool(lib.timeline_retime(timeline, planned, acted)) == history.retime(planned, acted)
        if k % 7 == 0:
            history.forget_before(t - 0.5)
            lib.timeline_forget_before(timeline, t - 0.5)
        python = [(at, v, w) for at, v, w, _, _ in history.entries()]
        assert _c_moves(timeline) == python, f"step {k}"
        assert (timeline.before_v, timeline.before_w) == history.before
        dropped += sum(not reported and at != planned for (at, _, _, reported, planned) in history.entries())
    assert dropped > 100  # the rule did act: moves never reported that now act for no time


def test_the_mirrored_history_keeps_its_c_copy_move_for_move(c_timeline):
    """The compiled controller's timeline (MirroredHistory) over a HIL-like run at 100 Hz:
    plans recorded as the loop records them (the first move, then the rest in one C call),
    reports retiming them, a doubt, a clear and a restart. After every call the C copy holds
    the Python copy's moves, flags and known-from instant."""
    from rhc_hil.controller.compiled import MirroredHistory

    lib, timeline, ffi = c_timeline
    history = MirroredHistory(lib, timeline)
    history.reports_expected = True
    assert timeline.reports_expected == 1 and timeline.n == 0
    c_plan = ffi.new("double[4][2]")  # as the C step's output holds a plan: (v, w) per move
    rng = np.random.default_rng(11)
    ts, delay = 0.01, 0.3
    t_last: float | None = None

    def assert_same(label: str) -> None:
        python = [(at, v, w) for at, v, w, _, _ in history.entries()]
        assert _c_moves(timeline) == python, label
        assert [bool(r) for r in timeline.reported[0:timeline.n]] == [e[3] for e in history.entries()], label
        assert (timeline.before_v, timeline.before_w) == history.before, label
        assert timeline.known_from_s == history.known_from, label

    for k in range(1500):
        t = k * ts + rng.uniform(0.0, 2e-3)
        plan = rng.uniform(-0.4, 0.4, (4, 2))
        for j in range(4):
            c_plan[j][0], c_plan[j][1] = plan[j]
        history.record(t + delay, *plan[0])
        history.record_plan(t + delay, ts, plan[1:].tolist(), c_plan)
        if t_last is not None and rng.uniform() < 0.9:  # the last plan's first move, reported, or its report lost
            planned = t_last + delay
            assert history.retime(planned, planned + rng.uniform(0.0, 8e-3))
        assert not history.retime(t + delay + 0.5 * ts, t + delay + ts)  # a move never planned
        t_last = t
        if k % 7 == 0:
            history.forget_before(t - 0.5)
            lib.timeline_forget_before(timeline, t - 0.5)
        if k == 700:
            history.doubt(t + delay + 0.05)
        if k == 1000:
            history.clear((0.1, -0.2))
            assert_same("cleared")
            t_last = None
        assert_same(f"step {k}")


def test_a_failed_solve_takes_the_same_fallback_in_c(tmp_path):
    """OSQP at its budget of 100 iterations, with a capped solve counted as failed, and with
    OSQP's own scaling and termination test (under which solves take longer), fails about half
    the solves: the C step must take the same fallback (the last plan, then the feed-forward)
    as Python, with OSQP's own status."""
    config = tmp_path / "capped.toml"
    config.write_text('[osqp]\nmax_iter = 100\non_max_iter = "fallback"\nscaling = 10\ncheck_termination = 25\n')
    out = tmp_path / "capped"
    done = cli("codegen", "--out", str(out), "--config", str(config), "--record-steps", "300", "--passes", "1")
    assert done.returncode == 0, done.stderr + done.stdout
    params = load_params(config).replace("rhc", delay_s=DELAY_S)
    trajectory = FigureEight()
    results = {}
    for name in ("osqp", "codegen"):
        controller = (RecedingHorizonController(params, trajectory, "robust") if name == "osqp"
                      else CompiledRhc(params, trajectory, StepLibrary(out / "build" / "librhc_step.so", 4)))
        results[name] = simulate(controller, trajectory.start_pose, 20.0, DELAY_S)
    fallbacks = [row["fallback"] for row in results["osqp"].rows]
    assert min(fallbacks.count(kind) for kind in ("", "plan", "feedforward")) >= 10  # the cap does bite
    assert fallbacks == [row["fallback"] for row in results["codegen"].rows]
    assert np.max(np.abs(results["osqp"].column("v") - results["codegen"].column("v"))) <= 1e-6


def test_every_osqp_setting_names_its_own_build():
    """The generated code freezes OSQP's settings, so a build made for other settings must not
    serve: changing any one of them changes the cached build's name."""
    params = load_params()
    changed = {"eps_abs": 1e-4, "eps_rel": 1e-4, "max_iter": 50, "on_max_iter": "fallback", "scaling": 10,
               "check_termination": 25}
    assert set(changed) == {f.name for f in dataclasses.fields(params.osqp)}
    for name, value in changed.items():
        assert build_key(params.replace("osqp", **{name: value})) != build_key(params), name


def test_the_target_flags_follow_the_cpu_and_name_their_own_build():
    """x86-64-v3 only where the CPU has every one of its features; none off x86-64; and a build
    for other flags does not serve."""
    every = X86_64_V3_FEATURES | {"sse4_2", "avx512f"}
    assert cpu_target_flags("x86_64", " ".join(sorted(every))) == "-march=x86-64-v3"
    for missing in sorted(X86_64_V3_FEATURES):
        assert cpu_target_flags("x86_64", " ".join(sorted(every - {missing}))) == "", missing
    assert cpu_target_flags("aarch64", " ".join(sorted(every))) == ""
    params = load_params()
    assert build_key(params, "") != build_key(params, "-march=x86-64-v3")
    assert build_key(params) == build_key(params, host_target_flags())


def test_a_compiler_without_x86_64_v3_builds_for_the_baseline(tmp_path):
    """Where this CPU has x86-64-v3 but the C compiler does not take the flag (GCC before 11),
    the host's flags are none, not a build that fails."""
    if not host_target_flags():
        pytest.skip("this CPU or compiler has no x86-64-v3")
    old_cc = tmp_path / "cc"
    old_cc.write_text("#!/bin/sh\necho \"cc1: error: bad value for -march= switch\" >&2\nexit 1\n")
    old_cc.chmod(0o755)
    env = {**os.environ, "PATH": f"{tmp_path}:{os.environ['PATH']}"}
    probe = "from rhc_hil.codegen import host_target_flags; print(repr(host_target_flags()))"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "''", done.stderr


def test_bad_requests_are_one_line_errors(tmp_path):
    done = cli("simulate", "--solver", "codegen", "--mode", "paper", "--out", str(tmp_path / "x"))
    assert done.returncode == 2 and "robust and predictor" in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
    bin_only = tmp_path / "bin"
    bin_only.mkdir()
    os.symlink(sys.executable, bin_only / "python3")
    done = cli("codegen", "--out", str(tmp_path / "nocmake"), env={"PATH": str(bin_only), "HOME": str(tmp_path)})
    assert done.returncode == 2
    assert done.stderr.strip() == "rhc-hil: error: cmake not found: install it with `apt-get install cmake`"
    done = cli("codegen", "--out", str(tmp_path / "badflags"), "--target-flags=-mno-such-cpu-option")
    errors = [line for line in done.stderr.splitlines() if line.startswith("rhc-hil: error")]  # after progress
    assert done.returncode == 2 and len(errors) == 1 and "no-such-cpu-option" in errors[0]


@pytest.fixture(scope="module")
def run_cache(tmp_path_factory) -> dict:
    """The environment of the module's `rhc-hil run`s: a codegen cache of their own, empty
    until the first of them builds the C tree there (the step and rhc-controller)."""
    return {**os.environ, "RHC_HIL_CODEGEN_CACHE": str(tmp_path_factory.mktemp("run-cache"))}


@pytest.mark.slow
def test_hil_run_with_the_compiled_step(generated, run_cache, tmp_path):
    """`rhc-hil run --solver codegen` (bench.spread's codegen_step): the C step in the real
    loop, over the real bus."""
    out = tmp_path / "run"
    built_before = any(Path(run_cache["RHC_HIL_CODEGEN_CACHE"]).glob("*/build/librhc_step.so"))
    done = cli("run", *SCENARIOS["codegen_step"][1], "--out", str(out), env=run_cache, timeout=240)
    assert done.returncode == 0, done.stderr + done.stdout
    # built once, by run, before any process started; not again where it was built already
    assert ("building it in" in done.stderr) != built_before
    summary = json.loads((out / "summary.json").read_text())
    controller = json.loads((out / "controller.json").read_text())
    assert controller["solver"] == "codegen" and summary["solver_failures"] == 0
    tracking = tracking_from_log(out)
    assert tracking["rms_last10s_m"] <= scenario_bound("codegen_step", "rms_last10s_mm")
    assert tracking["max_last10s_m"] <= scenario_bound("codegen_step", "max_last10s_mm")


@pytest.mark.slow
def test_the_c_controller_drives_the_python_firmware_over_the_fallback_bus(run_cache, tmp_path):
    """rhc-controller in the loop (the law, the protocol and the loop in C, at SCHED_FIFO) against
    the Python firmware, D = 0.3 s (bench.spread's c_controller): it tracks and learns the latency
    within its scenario's bounds, and neither side refuses a frame (E2E, counters, ranges)."""
    out = tmp_path / "run"
    done = cli("run", *SCENARIOS["c_controller"][1], "--out", str(out), env=run_cache, timeout=240)
    assert done.returncode == 0, done.stderr + done.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["solver"] == "c-controller" and summary["solver_failures"] == 0
    assert 0.0 <= summary["latency_measured_s"] - 0.3 <= scenario_bound("c_controller", "latency_error_ms")
    assert sum(summary["frames_rejected"].values()) == 0
    assert sum(summary["firmware"]["frames_rejected"].values()) == 0
    assert not any(summary["firmware"].get("plan_moves_refused", {}).values())
    tracking = tracking_from_log(out)  # against the closed-form eight, not the logged reference
    assert tracking["rms_last10s_m"] <= scenario_bound("c_controller", "rms_last10s_mm")
    assert tracking["max_last10s_m"] <= scenario_bound("c_controller", "max_last10s_mm")
    assert summary["watchdog_trips_mid_run"] == 0
    realtime = json.loads((out / "controller.json").read_text())["realtime"]  # --realtime, handed on
    assert realtime["asked_priority"] == 50 and realtime["granted"] == (os.geteuid() == 0)
    assert realtime["demoted_at_monotonic_s"] is None


@pytest.mark.slow
def test_the_c_controller_at_1_khz_holds_its_period_beside_a_fifo_sentinel_and_tracks_within_the_100_hz_bound(
        run_cache, tmp_path):
    """rhc-controller at Ts = 1 ms (examples/params/1khz.toml: h = 40, two moves a plan), the
    drive's loop at 1 kHz, both at SCHED_FIFO, D = 0.3 s, from on the path, over the fallback
    bus: its overruns within 0.1 % of the FIFO sentinel's (the issue's figure, as bench.fleet's
    OVERRUN_EXCESS), tracking judged from the drive's side within the 100 Hz C controller's
    bounds (bench.spread's c_controller), the latency within that scenario's, and no plan on
    the bus longer than plan_moves."""
    out = tmp_path / "run"
    capture = out / "capture.log"
    wall_minus_monotonic_s = time.time() - time.monotonic()
    done = cli("run", "--controller", "c", "--config", str(ROOT / "examples" / "params" / "1khz.toml"),
               "--ts", "0.001", "--firmware-rate", "1000", "--realtime", "--delay", "0.3", "--duration", "12",
               f"--start={EIGHT_START_ON_PATH}", "--no-telemetry", "--record-bus", str(capture), "--out", str(out),
               env=run_cache, timeout=300)
    assert done.returncode == 0, done.stderr + done.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sample_time_s"] == 0.001 and summary["horizon"] == 40
    granted = os.geteuid() == 0
    assert summary["realtime"]["granted"] == granted and summary["realtime"]["demoted_at_monotonic_s"] is None
    host = summary["host"]
    assert host["sample_time_s"] == 0.001
    excess = overrun_fraction(summary["periods"], summary["overruns"]) - host["overrun_fraction"]
    assert summary["periods"] >= 11_000 and excess <= 0.001, (summary["overruns"], host["overruns"])
    assert 0.0 <= summary["latency_measured_s"] - 0.3 <= scenario_bound("c_controller", "latency_error_ms")
    assert summary["stale_periods"] == 0 and summary["watchdog_trips_mid_run"] == 0
    assert sum(summary["frames_rejected"].values()) == 0 and sum(summary["firmware"]["frames_rejected"].values()) == 0
    # the last move acts the injected delay after the controller's duration: the poses after it
    # are the stop's, as the recorder goes on hearing the drive while the run shuts down
    drive = tracking_from_bus(capture, summary["start_monotonic_s"], wall_minus_monotonic_s, until_s=12.0 + 0.3)
    assert drive["poses"] > 0.95 * 100 * 12  # the drive's 100 Hz poses
    assert drive["rms_last10s_m"] <= scenario_bound("c_controller", "rms_last10s_mm")
    assert drive["max_last10s_m"] <= scenario_bound("c_controller", "max_last10s_mm")
    # plan_moves = 2: each plan a move and the one after it
    assert {m["Remaining"] for m in _wheel_cmds_on_the_bus(capture)} == {0, 1}


@pytest.mark.slow
def test_a_c_controller_whose_latency_outlasts_the_moves_it_remembers_stops_in_one_line_before_it_drives(
        run_cache, tmp_path):
    """At 1 kHz with two moves a plan, 4.5 s of latency puts 9000 moves in flight, more than the
    8192 rhc-controller keeps to match the drive's reports: once it has forgotten its first
    move with no report back, one line and a failed run, and the wheels never driven."""
    out = tmp_path / "run"
    done = cli("run", "--controller", "c", "--config", str(ROOT / "examples" / "params" / "1khz.toml"),
               "--ts", "0.001", "--firmware-rate", "1000", "--delay", "4.5", "--duration", "12", "--no-telemetry",
               "--no-figures", "--record-bus", str(out / "capture.log"), "--out", str(out), env=run_cache, timeout=300)
    assert done.returncode == 1, done.stderr + done.stdout
    assert "came back within the 8192 moves the controller remembers" in done.stderr
    moves = _wheel_cmds_on_the_bus(out / "capture.log")
    assert len(moves) > 8192 and all(m["LeftSpeed"] == m["RightSpeed"] == 0.0 for m in moves)  # only still plans


def _wheel_cmds_on_the_bus(capture: Path) -> list[dict]:
    """The signals of every WheelCmd frame in a python-can log, decoded by cantools."""
    from rhc_hil.bus.protocol import database

    message = database().get_message_by_name("WheelCmd")
    wheel_cmd = frame_id("WheelCmd", 1)
    return [message.decode(m.data, decode_choices=False) for m in can.LogReader(str(capture))
            if m.arbitration_id == wheel_cmd]


@pytest.mark.slow
@pytest.mark.parametrize("restarted", [False, True], ids=["held", "restarted-while-stopped"])
def test_after_an_estop_and_reset_a_resume_rejoins_the_c_controller_to_its_path(generated, tmp_path, restarted):
    """rhc-controller through an e-stop, a reset and `rhc-hil resume` (unkeyed: the C
    controller has no key): held still until the resume, then within its limits, on its path
    again, neither behind nor ahead, as the Python controller is held to. Restarted while the
    drive is stopped, the new controller finds it stopped, and its robot rejoins the path
    where it stands, not at the path's start."""
    port = free_port()
    server = start_fallback_server(port)
    channel = f"127.0.0.1:{port}"
    bus_args = ["--interface", "remote", "--channel", channel]
    start = ",".join(f"{v:g}" for v in FigureEight().start_pose)
    firmware = rhc_hil("firmware", *bus_args, "--delay", "0.1", f"--start={start}", "--no-telemetry")

    def controller(out: Path) -> subprocess.Popen:
        return subprocess.Popen([str(generated / "build" / "rhc-controller"), "--remote", channel,
                                 "--initial-delay", "0.1", "--out", str(out)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    controllers = [controller(tmp_path / "ctrl")]

    def restart() -> None:
        controllers[0].kill()
        controllers[0].wait(timeout=10)
        controllers.append(controller(tmp_path / "ctrl2"))
        wait_for_line(controllers[-1], "rhc-controller: firmware node 1 is ESTOP")  # it finds the drive stopped

    listener = Listener(channel)
    try:
        watched = estop_reset_and_resume(listener, bus_args, restart if restarted else None)
        controllers[-1].send_signal(signal.SIGTERM)
        _, said = controllers[-1].communicate(timeout=30)
        assert controllers[-1].returncode == 0, said
    finally:
        shut_down(listener, *controllers, firmware, server)
    assert_rejoined_after_the_resume(tmp_path / ("ctrl2" if restarted else "ctrl") / "log.csv", watched)


def test_the_c_controller_refuses_bad_input_in_one_line(generated):
    binary = generated / "build" / "rhc-controller"
    for argv, says in ((["--remote", "127.0.0.1:1", "--ts", "0.5"], "--ts"),
                       (["--channel", "vcan0", "--remote", "127.0.0.1:1"], "give one bus"),
                       (["--remote", "127.0.0.1:1", "--node", "nan"], "--node"),
                       (["--remote", "127.0.0.1:1", "--trajectory", "spiral"], "--trajectory"),
                       (["--remote", "127.0.0.1:1", "--realtime", "0"], "--realtime"),
                       (["--remote", "127.0.0.1:1", "--realtime", "require:fast"], "--realtime"),
                       (["--remote", "127.0.0.1:1", "--cpu", "4096"], "--cpu"),
                       (["--remote", "127.0.0.1:1"], "no bus server")):
        done = subprocess.run([str(binary), *argv], capture_output=True, text=True, timeout=30)
        assert done.returncode == 2, (argv, done.stderr)
        assert len(done.stderr.strip().splitlines()) == 1 and says in done.stderr, (argv, done.stderr)
    done = cli("run", "--controller", "c", "--key", str(generated / "codegen.json"))
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1
    if os.geteuid() == 0 and shutil.which("setpriv"):  # without CAP_SYS_NICE, before it opens a bus
        done = subprocess.run([*UNPRIVILEGED, str(binary), "--remote", "127.0.0.1:1", "--realtime", "require"],
                              capture_output=True, text=True, timeout=30)
        assert done.returncode == 2 and done.stderr.strip().splitlines() == [
            "rhc-controller: error: --realtime=require: not privileged for SCHED_FIFO (CAP_SYS_NICE or an rtprio "
            "limit)"], done.stderr
