"""A fleet on one bus: robots side by side, each process taking only its own node's frames,
and `rhc-hil run --robots N` over the bit-timed fallback bus."""

from __future__ import annotations

import json
import subprocess
import sys

import can
import numpy as np
import pytest
from rhc_hil.bus.protocol import frame_id, node_filters
from rhc_hil.bus.wire import frame_bits
from rhc_hil.controller.trajectory import FigureEight, Shifted

from bench.spread import SCENARIOS
from rhc_hil.fleet import offsets
from tests.bounds import scenario_bound
from tests.hil_helpers import tracking_from_log


def test_every_robot_has_an_offset_of_its_own_and_robot_1_follows_the_path_as_given():
    shifts = offsets(16)
    assert shifts[0] == (0.0, 0.0) and len(set(shifts)) == 16
    eight = FigureEight()
    t = np.linspace(0.0, 30.0, 301)
    x, y = eight.derivatives(t)[:2]
    width, height = np.ptp(x), np.ptp(y)
    for i, (ax, ay) in enumerate(shifts):  # no two paths come within 0.5 m of each other
        for bx, by in shifts[i + 1:]:
            assert abs(ax - bx) >= width + 0.5 or abs(ay - by) >= height + 0.5


def test_a_shifted_trajectory_is_the_original_moved_with_the_same_inputs():
    eight, moved = FigureEight(), Shifted(FigureEight(), 2.5, -3.0)
    t = np.linspace(-1.0, 30.0, 200)
    a, b = eight.sample(t), moved.sample(t)
    assert np.allclose(b.x, a.x + 2.5) and np.allclose(b.y, a.y - 3.0)
    assert np.allclose(b.theta, a.theta) and np.allclose(b.v, a.v) and np.allclose(b.w, a.w)
    assert moved.start_pose == (eight.start_pose[0] + 2.5, eight.start_pose[1] - 3.0, eight.start_pose[2])


def test_a_node_on_a_shared_wire_is_handed_only_its_own_frames():
    channel = "test-filters"
    listener = can.Bus(interface="rhc-wire", channel=channel, bitrate=500_000, can_filters=node_filters(2))
    sender = can.Bus(interface="rhc-wire", channel=channel, bitrate=500_000)
    try:
        ids = [frame_id("Pose", node) for node in (1, 2, 3, 2)] + [frame_id("Pose", 2) | 1 << 28]
        for ident in ids:
            sender.send(can.Message(arbitration_id=ident, data=bytes(8), is_extended_id=ident > 0x7FF))
        got = []
        while (msg := listener.recv(timeout=0.5)) is not None:
            got.append(msg.arbitration_id)
        assert got == [frame_id("Pose", 2)] * 2  # not node 1's, 3's, nor an extended id's
        assert listener.rx.empty()  # dropped at the wire, not after crossing to the node
    finally:
        listener.shutdown()
        sender.shutdown()


@pytest.mark.parametrize("argv,needle", [
    (["--robots", "17"], "a robot count must be in 1..16"),
    (["--robots", "2", "--gateway", "--fwd-delay 0.1"], "does not take --gateway"),
    (["--robots", "2", "--node", "3"], "does not take --node"),
    (["--fd", "--data-bitrate", "2M"], "need --bitrate"),
    (["--data-bitrate", "2M", "--bitrate", "500k"], "give --fd too"),
    (["--fd", "--bitrate", "500k"], "needs --data-bitrate"),
    (["--fd", "--bitrate", "500k", "--data-bitrate", "250k"], "is below --bitrate"),
    (["--bitrate", "fast"], "a bit rate"),
])
def test_bad_fleet_and_wire_options_are_one_line_errors(argv, needle):
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", *argv], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and needle in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.slow
def test_three_robots_on_a_bit_timed_fd_bus_each_track_their_own_path(tmp_path):
    """Three robots (six processes), `--fd`, on a 500 kbit/s / 2 Mbit/s bit-timed fallback bus
    (bench.spread's fleet3_fd): each tracks its own moved eight within the scenario's bounds,
    each process saw its own node's frames only, the pose goes as one PoseSample FD frame,
    and the bus's load is the exact bit count of what it carried, most of it at the data rate."""
    out = tmp_path / "fleet"
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", *SCENARIOS["fleet3_fd"][1], "--no-telemetry",
                           "--out", str(out)], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:] + proc.stdout[-2000:]
    fleet = json.loads((out / "fleet.json").read_text())
    assert [r["robot"] for r in fleet["robots"]] == [1, 2, 3]
    # the robots started together, once every process was up: their references' starts lie
    # within 1 s (the runner signals all in one poll, Ts / 3 apart; the rest is slack for host
    # stalls), where one after another they would be each process's start-up apart (seconds)
    starts = [json.loads((out / f"robot{k}" / "controller.json").read_text())["start_monotonic_s"] for k in (1, 2, 3)]
    assert max(starts) - min(starts) <= 1.0, starts
    bus = fleet["bus"]
    for robot in fleet["robots"]:
        folder = out / f"robot{robot['robot']}"
        tracking = tracking_from_log(folder, offset=tuple(robot["offset_m"]))  # against its own moved eight
        assert tracking["rms_last10s_m"] <= scenario_bound("fleet3_fd", "rms_last10s_mm")
        assert tracking["max_last10s_m"] <= scenario_bound("fleet3_fd", "max_last10s_mm")
        assert robot["watchdog_trips_mid_run"] == 0
        for name in ("controller.json", "firmware.json"):
            figures = json.loads((folder / name).read_text())
            assert figures["frames_seen"] > 0 and figures["frames_other_node"] == 0  # filtered before it
        sent = json.loads((folder / "firmware.json").read_text())["frames_sent"]
        received = json.loads((folder / "controller.json").read_text())["frames_received"]
        assert sent.get("PoseSample", 0) > 1000 and "Pose" not in sent and "PoseTime" not in sent
        assert received["PoseSample"] > 1000
        pose_id = f"0x{frame_id('PoseSample', robot['node']):03X}"
        # the wire carried what the drive sent, but for what was still in flight when it stopped
        assert 0.99 * sent["PoseSample"] <= bus["per_id"][pose_id]["frames"] <= sent["PoseSample"]
    nodes = {int(ident, 16) >> 5 for ident in bus["per_id"]}
    assert nodes == {1, 2, 3}
    # the load is the frames' exact bits over the bit rates: the busy time the wire counted
    assert bus["data_bitrate"] == 2_000_000 and bus["bits_data"] > bus["bits_nominal"]
    assert bus["busy_s"] == pytest.approx(bus["bits_nominal"] / 500_000 + bus["bits_data"] / 2_000_000, rel=1e-9)
    assert 0 < bus["load_pct"] < 70.0 and bus["dropped"] == 0
    # at least an empty FD frame's bits in each phase, for the id that stuffs least
    nominal, data = (min(getattr(frame_bits(can.Message(arbitration_id=i, data=b"", is_extended_id=False, is_fd=True,
                                                        bitrate_switch=True)), phase) for i in range(0x800))
                     for phase in ("nominal", "data"))
    assert bus["bits_nominal"] >= nominal * bus["frames"] and bus["bits_data"] >= data * bus["frames"]


@pytest.mark.slow
def test_an_overloaded_bus_starves_the_lower_priority_node_and_says_so(tmp_path):
    """Two robots need about 77 kbit/s; at 50 kbit/s the bus is overloaded. Node 1's ids win
    every arbitration, so robot 1 still drives, while node 2's frames wait until its queues
    overflow: the drops are counted, and the run fails naming robot 2. Nothing is silent."""
    out = tmp_path / "overload"
    # robot 1 waits for robot 2, which never learns its latency, then drives for the duration
    proc = subprocess.run([sys.executable, "-m", "rhc_hil.cli", "run", "--robots", "2", "--duration", "8",
                           "--bitrate", "50k", "--delay", "0.1", "--no-telemetry", "--out", str(out)],
                          capture_output=True, text=True, timeout=180)
    assert (out / "fleet.json").exists(), proc.stderr[-2000:]
    fleet = json.loads((out / "fleet.json").read_text())
    bus = fleet["bus"]
    assert bus["load_pct_window_p50"] > 95.0  # saturated
    assert bus["dropped"] > 0 and "frames dropped by the bus" in proc.stdout
    node1, node2 = ({ident: v for ident, v in bus["per_id"].items() if int(ident, 16) >> 5 == k} for k in (1, 2))
    assert sum(v["dropped"] for v in node2.values()) > sum(v["dropped"] for v in node1.values())
    robots = {r["robot"]: r for r in fleet["robots"]}
    assert robots[1]["latency_measured_s"] > 0.1 and not robots[1]["failures"]  # it still drives
    assert robots[2]["failures"] and proc.returncode == 1 and "robot 2:" in proc.stderr
