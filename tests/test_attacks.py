"""Attacks over a real bus: the attacker is `rhc-hil attack`, a separate OS process on the
run's fallback bus, knowing the DBC and the E2E profile but not the key. What each must show:
0 of its frames accepted, the failures counted, the genuine frames untouched and tracking
within the single-run bound."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from rhc_hil.bus.connect import free_port, port_open
from rhc_hil.bus.protocol import FAULT_INTRUSION, frame_id

from tests.bounds import ATTACKED_MAX_ERROR_M
from tests.hil_helpers import rhc_hil, tracking_from_log

pytestmark = pytest.mark.slow

RUN_S = 12.0       # the run; its controller's t = 0 comes 2-3 s after its launch
ATTACK_AFTER_S = 7.0   # from the attacker's launch, once the run's bus is up: t ~ 5 s
SETTLED_S = 6.0    # tracking is judged from here to the end: from the paper's start it is on its path by t ~ 4 s
STOP_RUN_S = 12.0  # a run that an intrusion stops: judged on the stop, not on tracking


def _state(tmp_path_factory) -> str:
    """One freshness state for the module, as one rig keeps it across its runs."""
    return str(tmp_path_factory.getbasetemp() / "attack-state")


@pytest.fixture(scope="module")
def key(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("key") / "key"
    made = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "keygen", "--out", str(path)], capture_output=True,
                          text=True, timeout=60, env={**os.environ, "RHC_HIL_STATE_DIR": _state(tmp_path_factory)})
    assert made.returncode == 0, made.stderr
    return str(path)


@pytest.fixture(scope="module", autouse=True)
def state_dir(tmp_path_factory):
    with pytest.MonkeyPatch.context() as patch:  # for the module's fixtures too
        patch.setenv("RHC_HIL_STATE_DIR", _state(tmp_path_factory))
        yield


def attacked_run(out, attackers: list[list[str]], *run_args: str, duration: float = RUN_S, telemetry: bool = False):
    """`rhc-hil run` on a fallback bus of its own, with each attacker (`rhc-hil attack` argv)
    launched beside it, and its telemetry off unless asked for. Returns (run's exit code,
    its stderr, summary, attackers' reports)."""
    port = free_port()
    channel = ["--interface", "remote", "--channel", f"127.0.0.1:{port}"]
    run = rhc_hil("run", "--port", str(port), "--duration", str(duration), *([] if telemetry else ["--no-telemetry"]),
                  "--out", str(out), *run_args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while not port_open("127.0.0.1", port) and time.monotonic() < deadline:  # the run starts its bus
        time.sleep(0.1)
    procs = []
    for i, argv in enumerate(attackers):
        report = out.parent / f"{out.name}-attack{i}.json"
        procs.append((rhc_hil("attack", *argv, *channel, "--report", str(report), stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True), report))
    try:
        _, err = run.communicate(timeout=duration + 120)
        for proc, _ in procs:
            proc.wait(timeout=60)
    finally:
        for proc in [run, *(p for p, _ in procs)]:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
    for proc, report in procs:
        assert report.exists(), f"the attacker failed: {proc.stderr.read()}"
    reports = [json.loads(report.read_text()) for _, report in procs]
    return run.returncode, err, json.loads((out / "summary.json").read_text()), reports


def assert_nothing_of_theirs_acted(summary: dict) -> None:
    """No frame but the controller's reached the plan: the drive verified no more moves than
    the controller sent, and every move it reported applying is one the controller sent."""
    firmware = summary["firmware"]
    sent = summary["frames_sent"]["WheelCmd"]
    verified = (firmware["authentication"] or {}).get("verified", {}).get("WheelCmd", firmware["frames_received"]
                                                                              .get("WheelCmd", 0))
    assert verified <= sent
    assert summary["unmatched_reports"] == 0


@pytest.fixture(scope="module")
def rogue_run(key, tmp_path_factory):
    """A keyed run with --on-intrusion count, a rogue sender spinning the robot from t ~ 5 s
    for 5 s, the controller's side of the bus recorded (for the replay below), and
    `rhc-hil monitor` watching the run's telemetry from before its start to its end."""
    base = tmp_path_factory.mktemp("rogue")
    record = base / "bus.log"
    monitor = rhc_hil("monitor", "--json", "--duration", str(RUN_S + 12), stdout=subprocess.PIPE,
                      stderr=subprocess.PIPE, text=True)
    try:
        result = attacked_run(base / "run", [["rogue", "--after", str(ATTACK_AFTER_S), "--duration", "5"]],
                              "--key", key, "--on-intrusion", "count", "--record-bus", str(record), telemetry=True)
        monitor.send_signal(signal.SIGINT)  # the run is over: the monitor prints what it saw, as on Ctrl-C
        watched, monitor_err = monitor.communicate(timeout=60)
    finally:
        if monitor.poll() is None:
            monitor.kill()
            monitor.wait(timeout=10)
    assert monitor.returncode == 0, monitor_err
    return (*result, base / "run", record, json.loads(watched))


def test_the_monitor_shows_the_rogue_s_refused_frames_as_an_intrusion_at_the_firmware(rogue_run):
    """The operator's view of the same attack: the monitor, a separate process on Zenoh, shows
    the firmware's refusals (mostly MAC failures) and its intrusion, and no intrusion at the
    controller."""
    from rhc_hil.telemetry.monitor import refused

    *_, run, _, watched = rogue_run
    robot = watched["robots"][json.loads((run / "summary.json").read_text())["robot"]]
    firmware, controller = robot["firmware"]["last_health"], robot["controller"]["last_health"]
    causes = firmware["refusals_by_cause"]
    assert firmware["intrusion"] and causes.get("mac", 0) >= 350  # half the rogue's 700 and more, as above
    assert max(causes, key=causes.get) in ("mac", "unauthenticated")
    assert not controller["intrusion"]  # the rogue attacks the drive, not the controller
    assert "intrusion" in refused(robot["firmware"]) and "intrusion" not in refused(robot["controller"])


def test_a_rogue_sender_with_a_key_drives_nothing_and_is_counted(rogue_run):
    code, err, summary, (rogue,), out, _, _ = rogue_run
    assert code == 0, err
    assert rogue["attacks"] >= 700  # it did send: ~158 moves a second for 5 s, each with a guessed MAC
    assert_nothing_of_theirs_acted(summary)
    refused = summary["firmware"]["refusals_by_cause"]
    # each guessed MAC refused: as a MAC failure, or as stale when it named a value already past
    assert refused.get("mac", 0) + refused.get("freshness", 0) >= 0.95 * rogue["attacks"]
    assert refused.get("unauthenticated", 0) >= 0.95 * rogue["attacks"]  # and each of its moves
    assert refused.get("mac", 0) >= 0.5 * rogue["attacks"]
    assert "INTRUSION seen by the firmware" in err and "it drove on" in err
    assert tracking_from_log(out, settle_s=SETTLED_S)["max_m"] <= ATTACKED_MAX_ERROR_M


def test_replayed_frames_and_forged_macs_at_1000_per_s_are_never_accepted(key, rogue_run, tmp_path):
    *_, record, _ = rogue_run
    code, err, summary, (forge, replay) = attacked_run(
        tmp_path / "run",
        [["forge", "--after", str(ATTACK_AFTER_S), "--duration", "5", "--rate", "1000"],
         ["replay", "--after", str(ATTACK_AFTER_S), "--duration", "5", "--log", str(record)]],
        "--key", key, "--on-intrusion", "count")
    assert code == 0, err
    assert forge["frames_sent"] >= 4400 and replay["frames_sent"] >= 1500  # 5 s of each
    assert_nothing_of_theirs_acted(summary)
    refused = summary["firmware"]["refusals_by_cause"]
    assert refused.get("mac", 0) >= 0.5 * forge["frames_sent"] * 2 / 3  # two in three of its frames are tags
    assert tracking_from_log(tmp_path / "run", settle_s=SETTLED_S)["max_m"] <= ATTACKED_MAX_ERROR_M


def test_with_the_default_policy_a_rogue_stops_the_drive_and_fails_the_run(key, tmp_path):
    code, err, summary, _ = attacked_run(tmp_path / "run", [["rogue", "--after", str(ATTACK_AFTER_S),
                                                               "--duration", "5"]], "--key", key, duration=STOP_RUN_S)
    assert code == 1 and "INTRUSION seen by the firmware" in err
    firmware = summary["firmware"]
    assert firmware["final_state"] == "ESTOP" and firmware["faults"] & FAULT_INTRUSION
    assert firmware["intrusion"]["policy"] == "stop"
    assert_nothing_of_theirs_acted(summary)


@pytest.mark.parametrize("keyed", [True, False], ids=["key", "no-key"])
def test_a_flood_costs_no_genuine_frame_and_no_tracking(keyed, key, tmp_path):
    code, err, summary, (flood,) = attacked_run(
        tmp_path / "run", [["flood", "--after", str(ATTACK_AFTER_S), "--duration", "5", "--rate", "1000"]],
        *(["--key", key, "--on-intrusion", "count"] if keyed else []))
    assert code == 0, err
    assert flood["frames_sent"] >= 4400  # 5 s of it
    firmware = summary["firmware"]
    sent = summary["frames_sent"]["WheelCmd"]
    # frames of the flood that pass E2E by chance (the attacker counts them): without a key
    # these are taken, and each may make one genuine frame look out of sequence
    lucky = 0 if keyed else flood["e2e_valid_frames"]
    taken = firmware["authentication"]["verified"]["WheelCmd"] if keyed else firmware["frames_received"]["WheelCmd"]
    assert sent <= taken <= sent + lucky  # every genuine move taken
    rejected = firmware["frames_rejected"]
    assert rejected.get("repeated", 0) + rejected.get("wrong_sequence", 0) <= lucky
    assert not any(firmware["plan_moves_refused"].values())  # and no plan move lost to it
    assert tracking_from_log(tmp_path / "run", settle_s=SETTLED_S)["max_m"] <= ATTACKED_MAX_ERROR_M


def test_forged_feedback_stops_the_run_at_the_controller_and_none_of_it_is_believed(key, tmp_path):
    # the forger poses as the drive: valid-CRC Pose frames and AuthFirmware tags with guessed MACs
    code, err, summary, (forge,) = attacked_run(
        tmp_path / "run", [["forge", "--message", "Pose", "--after", str(ATTACK_AFTER_S), "--duration", "5",
                            "--rate", "1000"]], "--key", key, duration=STOP_RUN_S)
    # the run ends at the intrusion, and the forger with its bus; by then it had sent a burst
    assert forge["message"] == "Pose" and forge["frames_sent"] >= 24
    assert code == 1 and "INTRUSION seen by the controller" in err, err
    assert summary["intrusion"]["policy"] == "stop"
    # the burst that made it an intrusion: its forged MACs, and, when a stalled host hands the
    # controller a bunch of forged poses at once, the genuine ones they push out of pairing
    refused = summary["refusals_by_cause"]
    assert refused.get("mac", 0) >= 1 and refused.get("mac", 0) + refused.get("evicted", 0) >= 8, refused
    # no forged pose believed: the controller verified no more poses than the drive sent
    assert summary["authentication"]["verified"].get("Pose", 0) <= summary["firmware"]["frames_sent"]["Pose"]
    # and the controller stopped the drive, which latched it
    firmware = summary["firmware"]
    assert firmware["final_state"] == "ESTOP", firmware["final_state"]
    assert summary["frames_sent"].get("Estop", 0) >= 1


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_a_move_pushed_out_of_its_pairing_is_counted_and_on_fd_none_can_be(fd, key, tmp_path):
    """On a bit-timed bus, where arbitration decides what goes out when, the attacker sends a
    burst of WheelCmd frames (one more than the drive keeps waiting for their authenticators)
    after each genuine one. Classic CAN: the authenticators win arbitration, so no genuine
    move is lost but to the bus's own queues, and every push the bursts make is counted as
    evidence (intrusions, under --on-intrusion count). CAN FD: one secured frame each, nothing
    to push out: every genuine move is taken."""
    wire = ["--bitrate", "500k", *(["--fd", "--data-bitrate", "2M"] if fd else [])]
    code, err, summary, (evict,) = attacked_run(
        tmp_path / "run", [["evict", "--after", str(ATTACK_AFTER_S), "--duration", "5", *(["--fd"] if fd else [])]],
        "--key", key, "--on-intrusion", "count", *wire)
    assert code == 0, err
    assert evict["attacks"] >= 100 and evict["frames_sent"] == evict["attacks"] * evict["burst"]
    firmware = summary["firmware"]
    auth = firmware["authentication"]
    sent, taken = summary["frames_sent"]["WheelCmd"], auth["verified"]["WheelCmd"]
    # moves the bus itself lost: frames of the WheelCmd id (the attacker's too) or of the
    # controller's authenticators that a full transmit queue dropped
    per_id = summary["bus"]["per_id"]
    lost_on_the_bus = sum(per_id.get(f"0x{frame_id(name, 1):03X}", {}).get("dropped", 0)
                          for name in ("WheelCmd", "AuthController"))
    assert_nothing_of_theirs_acted(summary)
    # a genuine move missing between two the drive took shows as a gap in its stream's
    # freshness values (lost); the last plans, sent as the run stops, may also be left in the
    # bus's queues when the drive ends
    final_plans = 2 * max(2, min(summary["horizon"], 16))
    assert auth["lost"] <= lost_on_the_bus and sent - taken <= lost_on_the_bus + final_plans, (sent, taken, auth)
    if fd:
        assert auth["evictions"] == 0
        assert firmware["refusals_by_cause"].get("unauthenticated", 0) >= 0.9 * evict["frames_sent"]
    else:
        # not one genuine move lost to the pushes (a pushed-out move is still verified by its
        # authenticator), and each push is evidence
        assert auth["evictions"] >= 0.5 * evict["attacks"] and firmware["intrusions"]
    assert tracking_from_log(tmp_path / "run", settle_s=SETTLED_S)["max_m"] <= ATTACKED_MAX_ERROR_M
