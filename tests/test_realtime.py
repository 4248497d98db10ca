"""Real-time scheduling of a loop thread (rhc_hil.runtime.realtime): the option, the runaway
guard, the thread alone at SCHED_FIFO, and the processes without the privilege (run under
setpriv with CAP_SYS_NICE dropped: one line, and on at normal priority, or exit 2 with
require)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading

import pytest
from rhc_hil.bus.connect import free_port, start_fallback_server

from rhc_hil.runtime.realtime import (
    RUNAWAY_S,
    RealtimeLoop,
    RealtimeRequest,
    RunawayGuard,
    enter_realtime,
    leave_realtime,
    parse_realtime,
)

ROOT = os.geteuid() == 0
UNPRIVILEGED = ["setpriv", "--bounding-set=-sys_nice", "--inh-caps=-sys_nice"]  # no CAP_SYS_NICE, rtprio limit 0
needs_root = pytest.mark.skipif(not ROOT or shutil.which("setpriv") is None, reason="needs root and setpriv")


def test_the_option_reads_a_priority_or_require():
    assert parse_realtime("50") == (50, False)
    assert parse_realtime("require") == (50, True)
    assert parse_realtime("require:80") == (80, True)
    for bad in ("0", "100", "fifo", "require:x"):
        with pytest.raises(ValueError):
            parse_realtime(bad)


def test_a_loop_behind_its_deadlines_for_half_a_second_in_a_row_is_a_runaway_once():
    guard = RunawayGuard(armed=True)
    assert not guard.note(0.0, True) and not guard.note(RUNAWAY_S - 0.1, True)
    assert not guard.note(RUNAWAY_S - 0.05, False)  # one period on time: the count starts again
    assert not guard.note(1.0, True) and not guard.note(1.0 + RUNAWAY_S - 0.01, True)
    assert guard.note(1.0 + RUNAWAY_S, True) and guard.demoted_at == 1.0 + RUNAWAY_S
    assert not guard.note(3.0, True)  # once
    assert not RunawayGuard(armed=False).note(9.0, True) and not RunawayGuard(armed=False).note(10.0, True)


@pytest.mark.skipif(not ROOT, reason="SCHED_FIFO needs root here")
def test_only_the_calling_thread_goes_to_sched_fifo_and_it_comes_back():
    seen = {}

    def loop():
        seen["line"] = enter_realtime(RealtimeRequest(priority=10, cpu=0))
        seen["policy"], seen["priority"] = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
        seen["cpus"] = os.sched_getaffinity(0)
        leave_realtime()
        seen["after"] = os.sched_getscheduler(0)

    thread = threading.Thread(target=loop)
    thread.start()
    thread.join()
    assert (seen["policy"], seen["priority"], seen["cpus"]) == (os.SCHED_FIFO, 10, {0}), seen
    assert seen["after"] == os.SCHED_OTHER and "SCHED_FIFO 10 on CPU 0" in seen["line"]
    assert os.sched_getscheduler(0) == os.SCHED_OTHER and len(os.sched_getaffinity(0)) >= 1  # this thread untouched


def test_a_runaway_real_time_loop_goes_back_to_normal_priority_and_says_so():
    said = []
    loop = RealtimeLoop(RealtimeRequest(priority=10), said.append)
    done = threading.Event()

    def body():
        loop.enter()
        for i in range(60):  # behind every period, 10 ms apart
            loop.note(i * 0.01, True)
        said.append(os.sched_getscheduler(0))
        done.set()

    thread = threading.Thread(target=body)
    thread.start()
    thread.join()
    if not ROOT:
        pytest.skip("SCHED_FIFO needs root here")
    assert loop.summary()["granted"] and loop.summary()["demoted_at_monotonic_s"] == pytest.approx(RUNAWAY_S)
    assert any("back to normal priority" in line for line in said[:-1]) and said[-1] == os.SCHED_OTHER


def _cli(*argv: str, prefix: tuple[str, ...] = (), timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([*prefix, sys.executable, "-m", "rhc_hil.cli", *argv], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("argv", [["controller", "--realtime", "0"], ["controller", "--cpu", "4096"],
                                  ["firmware", "--realtime", "fifo"], ["run", "--realtime", "100"]])
def test_a_bad_realtime_option_is_one_line_and_exit_2(argv):
    done = _cli(*argv)
    errors = [line for line in done.stderr.splitlines() if "error" in line]
    assert done.returncode == 2 and len(errors) == 1 and ("--realtime" in errors[0] or "CPU" in errors[0]), done.stderr


@needs_root
@pytest.mark.parametrize("argv", [["controller", "--realtime=require"], ["firmware", "--realtime=require"],
                                  ["run", "--realtime=require", "--duration", "1"]])
def test_without_the_privilege_require_is_one_line_and_exit_2_before_anything_starts(argv, tmp_path):
    done = _cli(*argv, "--out", str(tmp_path / "out"), prefix=tuple(UNPRIVILEGED))
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "not privileged" in done.stderr, done.stderr
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


@needs_root
def test_without_the_privilege_a_drive_says_so_in_one_line_and_runs_at_normal_priority(tmp_path):
    port = free_port()
    server = start_fallback_server(port)
    try:
        bus = ["--interface", "remote", "--channel", f"127.0.0.1:{port}", "--duration", "1.5", "--no-telemetry"]
        plain = _cli("firmware", *bus, "--realtime", "--out", str(tmp_path / "plain"), prefix=tuple(UNPRIVILEGED))
        granted = _cli("firmware", *bus, "--realtime", "10", "--cpu", "0", "--out", str(tmp_path / "granted"))
    finally:
        server.terminate()
        server.wait(timeout=10)
    assert plain.returncode == 0, plain.stderr
    said = [line for line in plain.stderr.splitlines() if "realtime" in line]
    assert len(said) == 1 and "not privileged" in said[0] and "normal priority" in said[0], plain.stderr
    assert json.loads((tmp_path / "plain" / "firmware.json").read_text())["realtime"]["granted"] is False
    assert granted.returncode == 0, granted.stderr
    summary = json.loads((tmp_path / "granted" / "firmware.json").read_text())["realtime"]
    assert summary["granted"] and summary["cpu"] == 0 and summary["demoted_at_monotonic_s"] is None
    assert "SCHED_FIFO 10 on CPU 0, memory locked" in granted.stderr, granted.stderr
