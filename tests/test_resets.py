"""Only the operator lifts a stop, over a real bus with separate OS processes: a keyed drive
and controller, the operator's tools, and the attacker (`rhc-hil attack replay`), each its
own process. One rig goes through the episodes in turn, and each test reads one of them:

0. the operator's reset tools run while no drive answers: they send nothing;
1. the controller starts the robot from its start pose (the normal start);
2. the operator stops, clears and resumes the drive: genuine resets, recorded off the bus;
3. stopped again, the operator's reset goes through a node that withholds it (a gateway that
   drops every frame towards the drive), where it is recorded too; then a genuine reset;
4. stopped again: the recorded resets are replayed; the drive stays stopped and still, and a
   genuine reset then works;
5. the drive restarts with what it had verified deleted: refused; with --new-state it starts,
   forged frames stop it (an intrusion), and the replay is refused again, by the latch alone;
   reset, a second burst stops it again;
6. stopped, its controller is killed and a new one started, which finds the drive stopped;
   reset and resumed, the robot rejoins its path without a sprint.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from rhc_hil.bus.connect import free_port, start_fallback_server
from rhc_hil.bus.protocol import database, frame_id
from rhc_hil.bus.record import READY as RECORDING
from rhc_hil.bus.secoc import key_id
from rhc_hil.controller.trajectory_file import make_trajectory
from rhc_hil.firmware_sim.dynamics import STOPPED_BELOW_RAD_S

from tests.bounds import STOP_TIME_BOUND_S
from tests.hil_helpers import rhc_hil, wait_for_line
from tests.resume_checks import Listener

pytestmark = pytest.mark.slow

SPRINT_RAD_S = 15.0    # the wheels' speed a sprint exceeds: tracking the eight stays below 13.3 rad/s
RESET_MESSAGES = ("EstopClear", "Resume", "FvSync", "AuthOperator")  # what the attacker replays
REPLAY_GAP_S = 0.01    # the attacker replays its recording at its own pace, a frame every 10 ms


def time_above(samples: list, speed: float) -> float:
    """How long a wheel went faster than `speed` (WheelState comes every 20 ms)."""
    return 0.02 * sum(1 for _, _, fastest, _ in samples if fastest > speed)


def states_and_fastest(samples: list) -> tuple[set[str], float]:
    """The states seen over `samples`, and the fastest wheel speed."""
    return set().union(*(s[3] for s in samples), {s[1] for s in samples}) - {None}, max(s[2] for s in samples)


class Rig:
    """The processes of one keyed rig on a fallback bus of its own."""

    def __init__(self, base: Path) -> None:
        self.base = base
        self.key = base / "key"
        subprocess.run([sys.executable, "-m", "rhc_hil.cli", "keygen", "--out", str(self.key)], check=True,
                       capture_output=True, timeout=60)
        self.state = base / "state" / f"key-{key_id(bytes.fromhex(self.key.read_text()))}"
        self.port = free_port()
        self.channel = f"127.0.0.1:{self.port}"
        self.procs: list[subprocess.Popen] = [start_fallback_server(self.port)]
        self.firmware: subprocess.Popen | None = None
        self.controller: subprocess.Popen | None = None
        self.start = ",".join(f"{v:g}" for v in make_trajectory("eight").start_pose)

    def bus(self, channel: str | None = None) -> list[str]:
        return ["--interface", "remote", "--channel", channel or self.channel]

    def spawn(self, *argv: str, **kwargs) -> subprocess.Popen:
        proc = rhc_hil(*argv, **{"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True, **kwargs})
        self.procs.append(proc)
        return proc

    def start_firmware(self, *extra: str) -> subprocess.Popen:
        self.firmware = self.spawn("firmware", *self.bus(), "--key", str(self.key), "--delay", "0.1",
                                   f"--start={self.start}", "--no-telemetry", "--intrusion-threshold", "16/1s",
                                   "--out", str(self.base / "firmware"), *extra)
        return self.firmware

    def start_controller(self, name: str) -> subprocess.Popen:
        self.controller = self.spawn("controller", *self.bus(), "--key", str(self.key), "--initial-delay", "0.1",
                                     "--no-telemetry", "--out", str(self.base / name))
        return self.controller

    def operator(self, command: str, *extra: str, channel: str | None = None,
                 timeout: float = 3.0) -> subprocess.CompletedProcess:
        argv = ["estop", "--clear"] if command == "clear" else [command]
        return subprocess.run([sys.executable, "-m", "rhc_hil.cli", *argv, *self.bus(channel), "--key",
                               str(self.key), "--timeout", str(timeout), *extra], capture_output=True, text=True,
                              timeout=60)

    def stop_everything(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=10)


def compressed(recordings: list[Path], out: Path) -> int:
    """The reset frames of the recordings, in order, re-timed REPLAY_GAP_S apart: what the
    attacker plays back. Returns how many EstopClear and Resume frames it holds."""
    db = database()
    cmds = {db.get_message_by_name(n).frame_id & 0x1F: n for n in RESET_MESSAGES}
    resets = {db.get_message_by_name(n).frame_id & 0x1F for n in ("EstopClear", "Resume")}
    auth = db.get_message_by_name("AuthOperator")
    sync = db.get_message_by_name("FvSync")

    def wanted(msg: can.Message) -> bool:  # the resets, their authenticators, and the syncs of their streams
        name = cmds.get(msg.arbitration_id & 0x1F)
        return name is not None and (name != "FvSync" or int(sync.decode(bytes(msg.data))["Msg"]) in resets)

    def identities(msgs: list[can.Message]) -> list[tuple]:
        """A frame is named by its bytes and those of the authenticator after it. Two resets of
        one latch can match byte for byte (a tool draws its E2E counter at random, 1 in 15);
        their authenticators never do (each carries its own freshness value)."""
        named = []
        for i, msg in enumerate(msgs):
            own = (msg.arbitration_id, bytes(msg.data))
            if msg.arbitration_id & 0x1F != auth.frame_id & 0x1F:
                cmd = msg.arbitration_id & 0x1F
                after = next((bytes(m.data) for m in msgs[i + 1:] if m.arbitration_id & 0x1F == auth.frame_id & 0x1F
                              and int(auth.decode(bytes(m.data))["Msg"]) == cmd), None)
                own += (after,)
            named.append(own)
        return named

    frames, kept = [], set()
    for path in recordings:  # a frame both recorders heard (the gateway passes the drive's side back) once
        msgs = [m for m in can.LogReader(str(path)) if wanted(m)]
        for msg, identity in zip(msgs, identities(msgs), strict=True):
            if identity not in kept:
                kept.add(identity)
                frames.append(msg)
    with can.Logger(str(out)) as logger:
        for i, msg in enumerate(frames):
            msg.timestamp = 1000.0 + i * REPLAY_GAP_S
            logger(msg)
    return sum(cmds[m.arbitration_id & 0x1F] in ("EstopClear", "Resume") for m in frames)


def replay(rig: Rig, log: Path) -> dict:
    """`rhc-hil attack replay` of `log` on the rig's bus, as a process of its own."""
    report = rig.base / f"{log.stem}-replay.json"
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "attack", "replay", *rig.bus(), "--log", str(log),
                           "--duration", "0", "--report", str(report)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(report.read_text())


def stop_and_watch(rig: Rig, watcher: Listener) -> None:
    """The operator's e-stop; the drive brakes to a stop."""
    stopped = rig.operator("estop")
    assert stopped.returncode == 0 and "ESTOP" in stopped.stdout, stopped.stderr
    watcher.samples(STOP_TIME_BOUND_S + 0.3)


def reset_and_resume(rig: Rig, seen: dict, episode: str) -> None:
    """The operator's genuine reset and resume; what each tool said, for the tests."""
    seen.setdefault("resets", {})[episode] = (rig.operator("clear"), rig.operator("resume"))


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    """The rig through episodes 0-7; what each showed."""
    base = tmp_path_factory.mktemp("resets")
    patch = pytest.MonkeyPatch()
    patch.setenv("RHC_HIL_STATE_DIR", str(base / "state"))  # the rig's one freshness state, for every process
    rig = Rig(base)
    seen: dict = {}
    recorders = [rig.spawn("record-bus", *rig.bus(), "--out", str(base / "bus.log"))]
    watcher = None
    try:
        wait_for_line(recorders[0], RECORDING)  # it hears the bus from here on
        # 0: no drive answers; the reset tools send nothing
        seen["no_drive"] = [rig.operator(c, timeout=1.0) for c in ("clear", "resume")]
        seen["no_drive_until"], seen["bus_log"] = time.time(), base / "bus.log"
        # 1: the normal start
        rig.start_firmware()
        rig.start_controller("ctrl0")
        watcher = Listener(rig.channel)
        seen["normal_start"] = watcher.samples(40.0, until=lambda state, speed: state == "RUNNING" and speed > 1.0)
        seen["normal_start"] += watcher.samples(4.5)  # from the paper's start it is on its path by t ~ 4 s
        # 2: genuine resets, recorded
        stop_and_watch(rig, watcher)
        reset_and_resume(rig, seen, "2: recorded")
        watcher.samples(3.0)
        # 3: a reset withheld by a node between the operator and the drive, recorded there
        withheld_port = free_port()
        rig.procs.append(start_fallback_server(withheld_port))
        withheld = f"127.0.0.1:{withheld_port}"
        rig.spawn("inject", "--from", f"remote:{withheld}", "--to", f"remote:{rig.channel}", "--fwd-drop", "100")
        recorders.append(rig.spawn("record-bus", *rig.bus(withheld), "--out", str(base / "withheld.log")))
        wait_for_line(recorders[-1], RECORDING)
        stop_and_watch(rig, watcher)
        beyond = Listener(withheld)  # the gateway and its recorder are up once heartbeats pass it
        beyond.samples(30.0, until=lambda state, speed: state == "ESTOP")
        beyond.bus.shutdown()
        seen["withheld_clear"] = rig.operator("clear", channel=withheld, timeout=3.0)
        reset_and_resume(rig, seen, "3: after the withheld one")
        watcher.samples(3.0)
        for recorder in recorders:
            recorder.terminate()
            recorder.wait(timeout=15)
        seen["recorded_resets"] = compressed([base / "bus.log", base / "withheld.log"], base / "resets.log")
        # 4: stopped again, the recordings replayed
        stop_and_watch(rig, watcher)
        seen["latch_before_replay"] = watcher.latch
        seen["replay"] = replay(rig, base / "resets.log")
        seen["after_replay"] = watcher.samples(2.0)
        reset_and_resume(rig, seen, "4: after the replay")
        seen["resumed"] = watcher.samples(6.0, until=lambda state, speed: state == "RUNNING" and speed > 1.0)
        # 5: the drive restarts without what it had verified
        rig.firmware.terminate()
        rig.firmware.wait(timeout=20)
        seen["firmware_summary_4"] = json.loads((base / "firmware" / "firmware.json").read_text())
        (rig.state / "node1-firmware.receive.json").unlink()
        refused = rig.start_firmware()
        seen["refused_start"] = (refused.wait(timeout=60), refused.stderr.read())
        rig.start_firmware("--new-state")
        watcher.samples(30.0, until=lambda state, speed: state in ("READY", "RUNNING"))
        time.sleep(2.0)
        # 5, 7: forged frames stop it (an intrusion: the operator's frames are not what stopped
        # it, so the drive knows no freshness of the operator's), the recorded resets are
        # replayed, then the operator resets it, and a second burst stops it again
        seen["bursts"] = []
        for burst in range(2):
            forge = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "attack", "forge", *rig.bus(),
                                    "--duration", "0.5", "--rate", "1000"], capture_output=True, text=True,
                                   timeout=60)
            assert forge.returncode == 0, forge.stderr
            samples = watcher.samples(2.0)
            seen["bursts"].append(samples[-1][1] if samples else None)
            if burst == 0:
                seen["replay_new_state"] = replay(rig, base / "resets.log")
                seen["after_replay_new_state"] = watcher.samples(2.0)
            reset_and_resume(rig, seen, f"5: after burst {burst + 1}")
            watcher.samples(20.0, until=lambda state, speed: state == "RUNNING" and speed > 1.0)
        watcher.samples(4.0)  # well on its way round the eight
        # 6: a controller restarted while its drive is stopped
        stop_and_watch(rig, watcher)
        rig.controller.kill()
        rig.controller.wait(timeout=10)
        rig.start_controller("ctrl1")
        wait_for_line(rig.controller, "rhc-hil controller: firmware node 1 is in ESTOP")  # it finds the drive stopped
        reset_and_resume(rig, seen, "6: for the new controller")
        watcher.drain()
        seen["rejoin"] = watcher.samples(8.0)
        rig.controller.terminate()
        rig.controller.wait(timeout=30)
        rig.firmware.terminate()
        rig.firmware.wait(timeout=30)
        seen["firmware_summary"] = json.loads((base / "firmware" / "firmware.json").read_text())
    finally:
        if watcher is not None:
            watcher.bus.shutdown()
        rig.stop_everything()
        patch.undo()
    yield seen
    shutil.rmtree(base, ignore_errors=True)


def test_the_operator_s_genuine_reset_and_resume_work_after_every_stop(episodes):
    for episode, (cleared, resumed) in episodes["resets"].items():
        assert cleared.returncode == 0 and "HELD" in cleared.stdout, (episode, cleared.stdout, cleared.stderr)
        assert resumed.returncode == 0 and "resumed" in resumed.stdout, (episode, resumed.stdout, resumed.stderr)


def test_a_reset_tool_that_sees_no_drive_sends_nothing(episodes):
    for proc in episodes["no_drive"]:
        assert proc.returncode == 1 and "nothing sent" in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr
    # what the recorder caught of them: no frame at all of the operator's before the drive ran
    operator = {frame_id(n, 1) for n in ("EstopClear", "Resume", "AuthOperator")}
    early = [m for m in can.LogReader(str(episodes["bus_log"]))
             if m.timestamp < episodes["no_drive_until"] and m.arbitration_id in operator]
    assert early == []


def test_recorded_and_withheld_resets_restart_nothing(episodes):
    """The genuine resets of episode 2, and the one a node withheld in episode 3, replayed by
    an attacker while the drive is stopped: it stays ESTOP and still; the drive counts each
    refusal; and the operator's own reset then works."""
    withheld = episodes["withheld_clear"]
    assert withheld.returncode == 1 and "did not confirm" in withheld.stderr, withheld.stderr
    assert "nothing sent" not in withheld.stderr  # it saw the drive, and sent its reset
    assert episodes["recorded_resets"] == 5  # 2 resets of episode 2, 2 of episode 3, the withheld one: each once
    assert episodes["replay"]["frames_sent"] >= 4 * episodes["recorded_resets"]
    states, fastest = states_and_fastest(episodes["after_replay"])
    assert states == {"ESTOP"} and fastest < STOPPED_BELOW_RAD_S
    # each refused for its freshness, older than what the drive took from the operator since:
    # none even reached the drive's latch check
    summary = episodes["firmware_summary_4"]
    assert summary["refusals_by_cause"].get("freshness", 0) >= episodes["recorded_resets"]
    assert summary["resets_refused"] == {}
    resumed = episodes["resumed"]
    assert resumed and resumed[-1][1] == "RUNNING" and resumed[-1][2] > 1.0


def test_a_drive_without_its_verified_state_refuses_to_start_and_after_new_state_the_latch_still_holds(episodes):
    code, err = episodes["refused_start"]
    assert code == 2 and "is gone" in err and "--new-state" in err and err.count("\n") == 1, err
    states, fastest = states_and_fastest(episodes["after_replay_new_state"])
    assert states == {"ESTOP"} and fastest < STOPPED_BELOW_RAD_S
    summary = episodes["firmware_summary"]
    assert summary["authentication"]["new_state"]
    # the drive had forgotten every freshness value: the recorded resets verified, and only
    # their latch refused them
    assert summary["resets_refused"].get("EstopClear: another latch", 0) >= 1, summary["resets_refused"]


def test_a_controller_started_while_its_drive_is_stopped_rejoins_without_a_sprint(episodes):
    normal = time_above(episodes["normal_start"], SPRINT_RAD_S)
    rejoin = time_above(episodes["rejoin"], SPRINT_RAD_S)
    print(f"a wheel above {SPRINT_RAD_S:g} rad/s: {normal:.2f} s in the normal start, {rejoin:.2f} s after the "
          f"rejoin; fastest {states_and_fastest(episodes['normal_start'])[1]:.1f} / "
          f"{states_and_fastest(episodes['rejoin'])[1]:.1f} rad/s")
    assert states_and_fastest(episodes["rejoin"])[1] > 1.0  # it drives again
    assert rejoin <= normal, (rejoin, normal)


def test_the_intrusion_stop_fires_again_after_a_reset(episodes):
    assert episodes["bursts"] == ["ESTOP", "ESTOP"]
    summary = episodes["firmware_summary"]
    assert len(summary["intrusions"]) == 2 and all(i["policy"] == "stop" for i in summary["intrusions"])
    assert summary["authentication"]["intrusion_threshold"] == {"failures": 16, "window_s": 1.0}
